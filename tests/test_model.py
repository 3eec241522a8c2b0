"""The PyTorch model: every module's shapes and masks, parameter counts, ablation switches."""

import numpy as np
import pytest
import torch

from macformer.data import AV1, cut_window, read_scenario
from macformer.model.config import PAPER_PARAMETERS, MacFormerConfig, preset
from macformer.model.layers import MLP, Attention, BilateralQuery, MultiScaleNode, StackAttention, attend
from macformer.model.macformer import MacFormer, count_parameters
from macformer.runtime.packing import pack_batches
from macformer.runtime.reference_geometry import agent_centric_features, latest_observed_step

from conftest import NGSIM_VAL
from synthetic import transformed

torch.manual_seed(0)
TINY = MacFormerConfig(dim=16, heads=4, attention_dim=16, ffn_multiplier=2, num_segments=16)


def _inputs(window, targets=None):
    (batch,) = pack_batches(window, targets=targets)[:1]
    return batch, [torch.from_numpy(x)[None] for x in batch.scene_inputs().values()]


@pytest.fixture(scope="module")
def av1_window(av2_scenario):
    return cut_window(av2_scenario, AV1)


# --- layers -------------------------------------------------------------------------


def test_attention_ignores_masked_keys():
    attention = Attention(16, 4, 32)
    query, context = torch.randn(3, 5, 16), torch.randn(3, 7, 16)
    mask = torch.ones(3, 7, dtype=torch.bool)
    mask[:, 4:] = False
    out = attention(query, context, mask)
    changed = context.clone()
    changed[:, 4:] = 100.0
    assert out.shape == (3, 5, 16)
    torch.testing.assert_close(attention(query, changed, mask), out)
    mask[0] = False  # no valid key at all: finite output, not NaN
    assert torch.isfinite(attention(query, context, mask)).all()


def test_training_and_inference_attention_kernels_agree():
    """CPU training uses the plain softmax, inference the fused kernel: the same numbers."""
    query, key, value = torch.randn(3, 5, 16), torch.randn(3, 7, 16), torch.randn(3, 7, 8)  # v head size differs
    mask = torch.rand(3, 7) < 0.6
    mask[1] = False  # no valid key: all keys, as documented
    with torch.no_grad():
        fused = attend(query, key, value, 4, mask)
    plain = attend(query, key, value, 4, mask)
    assert fused.shape == (3, 5, 8)
    torch.testing.assert_close(plain, fused, atol=1e-5, rtol=1e-5)


def test_attention_over_the_unprojected_context_equals_the_projected_one():
    """few_queries reads the raw context and projects after reading: the same attention, same parameters."""
    projected = Attention(16, 4, 32).double()
    unprojected = Attention(16, 4, 32, few_queries=True).double()
    unprojected.load_state_dict(projected.state_dict())
    generator = torch.Generator().manual_seed(0)
    for parameter in projected.parameters():  # biases away from zero: the key bias must cancel, the value bias must not
        parameter.data.normal_(generator=generator)
    unprojected.load_state_dict(projected.state_dict())
    query, context = torch.randn(3, 6, 16, dtype=torch.float64), torch.randn(3, 9, 16, dtype=torch.float64)
    mask = torch.rand(3, 9) < 0.6
    mask[1] = False  # no valid key: all keys, as in attend
    for key_mask in (mask, None):
        torch.testing.assert_close(unprojected(query, context, key_mask), projected(query, context, key_mask))
        with torch.no_grad():  # the fused inference kernel too
            torch.testing.assert_close(unprojected(query, context, key_mask), projected(query, context, key_mask))


def test_multi_scale_node_shapes_and_mask():
    node = MultiScaleNode(16, (3, 5, 7))
    assert len(node.convs) == 3 and [c.kernel_size[0] for c in node.convs] == [3, 5, 7]
    x = torch.randn(4, 31, 16)
    mask = torch.ones(4, 31)
    mask[:, 20:] = 0
    out = node(x, mask)
    assert out.shape == (31, 4, 16)  # time-major, the LSTM's layout
    changed = x.clone()
    changed[:, 20:] = 50.0
    torch.testing.assert_close(node(changed, mask), out)  # masked points do not leak in
    # The one channels-last convolution equals the three Conv1d kernels side by side (then ReLU).
    channels = x.transpose(1, 2)  # [N, D, L]
    separate = torch.relu(torch.cat([conv(channels) for conv in node.convs], dim=1)).transpose(1, 2)
    torch.testing.assert_close(node.multi_scale(x), separate, atol=1e-5, rtol=1e-5)
    # And the whole node equals the paper's form: Conv1d x3, concat, fuse, batch-first LSTM.
    lstm = torch.nn.LSTM(16, 16, batch_first=True)
    lstm.load_state_dict(node.lstm.state_dict())
    reference, _ = lstm(
        node.fuse(torch.relu(torch.cat([conv((x * mask[..., None]).transpose(1, 2)) for conv in node.convs], 1)).transpose(1, 2))
    )
    torch.testing.assert_close(out.transpose(0, 1), reference, atol=1e-5, rtol=1e-5)


def test_mlp_of_a_concatenation_without_writing_it():
    mlp = MLP(16 + 8, 32, 5)
    per_segment = torch.randn(3, 1, 7, 16)  # repeated along the timestamp axis
    per_timestamp = torch.randn(3, 11, 7, 8)
    concatenated = torch.cat([per_segment.expand(-1, 11, -1, -1), per_timestamp], dim=-1)
    out = mlp.of_concat(per_segment, per_timestamp)
    assert out.shape == (3, 11, 7, 5)
    torch.testing.assert_close(out, mlp(concatenated), atol=1e-5, rtol=1e-5)


def test_bilateral_query_shares_one_affinity_and_respects_masks():
    bq = BilateralQuery(16, 4, 32, 64)
    agents, segments = torch.randn(2, 5, 16), torch.randn(2, 9, 16)
    agent_mask = torch.ones(2, 5, dtype=torch.bool)
    segment_mask = torch.ones(2, 9, dtype=torch.bool)
    segment_mask[:, 6:] = False
    agent_mask[:, 4:] = False
    calls = []
    bq.w_bq.register_forward_hook(lambda *_: calls.append(1))
    new_agents, new_segments = bq(agents, agent_mask, segments, segment_mask)
    assert new_agents.shape == agents.shape and new_segments.shape == segments.shape
    assert len(calls) == 2  # one shared projection, applied once per domain
    changed_segments = segments.clone()
    changed_segments[:, 6:] = 30.0
    changed_agents = agents.clone()
    changed_agents[:, 4:] = 30.0
    a2, s2 = bq(changed_agents, agent_mask, changed_segments, segment_mask)
    torch.testing.assert_close(a2[:, :4], new_agents[:, :4])  # masked segments/agents are not read
    torch.testing.assert_close(s2[:, :6], new_segments[:, :6])


def test_bilateral_query_equals_the_materialised_affinity():
    """The fused kernels compute the paper's formula: one M_aff, softmax over segments for the
    agents and over agents (M_aff^T) for the segments, each scaled by its domain's mean query."""
    torch.manual_seed(1)
    bq = BilateralQuery(16, 4, 32, 64)
    torch.nn.init.normal_(bq.q_agent.weight), torch.nn.init.normal_(bq.q_map.weight)  # scales that differ per head
    agents, segments = torch.randn(2, 5, 16), torch.randn(2, 9, 16)
    agent_mask, segment_mask = torch.rand(2, 5) < 0.7, torch.rand(2, 9) < 0.7
    agent_mask[:, 0] = segment_mask[:, 0] = True
    with torch.no_grad():
        new_agents, new_segments = bq(agents, agent_mask, segments, segment_mask)
        heads = lambda x: x.reshape(*x.shape[:2], 4, -1).transpose(1, 2)  # noqa: E731 - [N, L, E] -> [N, H, L, E/H]
        affinity = heads(bq.w_bq(agents)) @ heads(bq.w_bq(segments)).transpose(-1, -2) / 8**0.5  # [N, H, A, M], hz = 8
        scale_agent = torch.nn.functional.softplus(bq._mean(bq.q_agent(agents), agent_mask))[:, :, None, None]
        scale_map = torch.nn.functional.softplus(bq._mean(bq.q_map(segments), segment_mask))[:, :, None, None]
        to_agents = (scale_agent * affinity).masked_fill(~segment_mask[:, None, None], -torch.inf).softmax(-1) @ heads(
            bq.v_map(segments)
        )
        to_map = (scale_map * affinity.transpose(-1, -2)).masked_fill(~agent_mask[:, None, None], -torch.inf).softmax(-1) @ heads(
            bq.v_agent(agents)
        )
        h_agent = bq.norm_agent(to_agents.transpose(1, 2).reshape(2, 5, 16) + agents)
        h_map = bq.norm_map(to_map.transpose(1, 2).reshape(2, 9, 16) + segments)
    torch.testing.assert_close(new_agents, h_agent + bq.mlp_agent(h_agent), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(new_segments, h_map + bq.mlp_map(h_map), atol=1e-5, rtol=1e-5)


def test_stack_attention_has_two_cross_and_four_self_layers():
    stack = StackAttention(16, 4, 32, 64)
    layers = [stack.agent_from_map, stack.map_from_agents, *stack.agent_self, *stack.map_self]
    assert len(layers) == 6
    a, s = stack(
        torch.randn(2, 5, 16), torch.ones(2, 5, dtype=torch.bool), torch.randn(2, 9, 16), torch.ones(2, 9, dtype=torch.bool)
    )
    assert a.shape == (2, 5, 16) and s.shape == (2, 9, 16)


# --- geometry: torch port == numpy reference ---------------------------------------------


@pytest.mark.parametrize("source", ["av2", "ngsim"])
def test_torch_geometry_matches_the_numpy_reference(av2_scenario, source):
    scenario = av2_scenario if source == "av2" else read_scenario(sorted(NGSIM_VAL.iterdir())[3])
    batch = pack_batches(cut_window(scenario, AV1))[0]
    reference = agent_centric_features(**batch.scene_inputs())
    model = MacFormer(preset("S"))
    inputs = [torch.from_numpy(x)[None] for x in batch.scene_inputs().values()]
    geo = model.coupled_inputs(*inputs, target_slots=torch.arange(32)[None])
    torch.testing.assert_close(geo["motion"][0], torch.as_tensor(reference["motion"]), atol=1e-4, rtol=1e-5)
    np.testing.assert_array_equal(geo["context_agents"][0].numpy(), reference["context_agents"])
    # Segments tie in distance where lanes share end points, so TopK and a stable sort may
    # order them differently; the model is invariant to that order. Compare by pool slot.
    selected = reference["map_valid"].any(-1)  # [B, k]
    torch_selected = geo["map_valid"][0].any(-1).numpy()
    for b in range(32):
        ref_slots = reference["segment_index"][b][selected[b]]
        torch_slots = geo["segment_index"][0, b].numpy()[torch_selected[b]]
        assert sorted(ref_slots) == sorted(torch_slots)
        ref_order, torch_order = np.argsort(ref_slots), np.argsort(torch_slots)
        for key in ("map_points", "relative_motion"):
            ref_values = reference[key][b][selected[b]][ref_order]
            torch_values = geo[key][0, b].numpy()[torch_selected[b]][torch_order]
            np.testing.assert_allclose(torch_values, ref_values, atol=1e-4, err_msg=key)


# --- the whole model ----------------------------------------------------------------------


def test_forward_shapes_and_probabilities(av1_window):
    model = MacFormer(TINY).eval()
    batch, inputs = _inputs(av1_window)
    with torch.no_grad():
        out = model(*inputs)
    k, f, m = TINY.num_modes, AV1.future, TINY.num_segments
    assert out["trajectories"].shape == (1, 32, k, f, 2)
    assert out["probabilities"].shape == (1, 32, k)
    assert out["local_states"].shape == (1, 32, k, f, 5)
    assert out["coupled_motion"].shape == (1, 32, m, f, 3)
    assert out["motion_capture"].shape == (1, 32, f, 2)
    torch.testing.assert_close(out["probabilities"].sum(-1), torch.ones(1, 32))
    assert torch.isfinite(out["trajectories"]).all()


def test_av2_protocol_shapes(av2_scenario):
    from macformer.data import AV2

    config = TINY.with_(protocol="av2")
    batch, inputs = _inputs(cut_window(av2_scenario, AV2))
    with torch.no_grad():
        out = MacFormer(config).eval()(*inputs, target_slots=torch.tensor([[0]]))
    assert out["trajectories"].shape == (1, 1, 6, 60, 2)


def test_single_target_equals_its_row_of_joint_prediction(av1_window):
    model = MacFormer(TINY).eval()
    _, inputs = _inputs(av1_window)
    with torch.no_grad():
        joint = model(*inputs)
        single = model(*inputs, target_slots=torch.tensor([[3]]))
    torch.testing.assert_close(single["trajectories"][0, 0], joint["trajectories"][0, 3], atol=1e-5, rtol=1e-5)


def test_cutting_unused_segment_slots_and_empty_agent_slots_is_exact(av1_window, monkeypatch):
    """The graph computes only the segment slots some target uses and only occupied agent
    slots; the answers equal the full 32 x 128 computation, and empty slots are zeros."""
    import macformer.model.macformer as macformer_module
    from macformer.export.onnx_export import GraphModule

    model = MacFormer(TINY.with_(num_segments=128)).eval()
    batch, inputs = _inputs(av1_window)
    occupied = torch.from_numpy(batch.agent_valid.any(-1))
    with torch.no_grad():
        used = model.coupled_inputs(*inputs, torch.arange(32)[None])["map_valid"].shape[2]
        trajectories, probabilities = GraphModule(model)(*(x[0] for x in inputs), target_mask=occupied)  # every slot a target
        monkeypatch.setattr(macformer_module, "drop_unused_segments", lambda index, selected: (index, selected))
        full = model(*inputs)  # every agent slot, all 128 segment slots
    assert 1 <= used < 128 and 0 < occupied.sum() < 32  # the fixture exercises both cuts
    torch.testing.assert_close(trajectories[occupied], full["trajectories"][0][occupied], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(probabilities[occupied], full["probabilities"][0][occupied], atol=1e-5, rtol=1e-5)
    assert (trajectories[~occupied] == 0).all() and (probabilities[~occupied] == 0).all()


def test_padding_values_do_not_change_predictions(av1_window):
    model = MacFormer(TINY).eval()
    batch, inputs = _inputs(av1_window)
    with torch.no_grad():
        reference = model(*inputs)
        noisy = [x.clone() for x in inputs]
        noisy[0][~noisy[1]] = 1e3  # values at unobserved steps / empty agent slots
        noisy[2][~noisy[3]] = -1e3  # values at empty lane points / slots
        changed = model(*noisy)
    real = torch.from_numpy(batch.track_index >= 0)
    torch.testing.assert_close(changed["trajectories"][0, real], reference["trajectories"][0, real])


def test_agents_beyond_the_context_radius_do_not_change_a_prediction(av1_window):
    """A target attends only to agents within MAP_RADIUS_M of it (what training samples hold)."""
    model = MacFormer(TINY).eval()
    batch, inputs = _inputs(av1_window)
    origin = torch.from_numpy(agent_centric_features(**batch.scene_inputs())["origin"])  # [32, 2]
    far = torch.linalg.vector_norm(origin - origin[0], dim=-1) > 50.0  # [32]
    assert far.any() and not far.all()
    with torch.no_grad():
        reference = model(*inputs, target_slots=torch.tensor([[0]]))
        moved = [x.clone() for x in inputs]
        away = (origin[far] - origin[0]) / torch.linalg.vector_norm(origin[far] - origin[0], dim=-1, keepdim=True)
        moved[0][0, far, :, :2] += 7.0 * away[:, None].float()  # far agents move farther away: target 0 must not notice
        changed = model(*moved, target_slots=torch.tensor([[0]]))
    torch.testing.assert_close(changed["trajectories"], reference["trajectories"])


def test_predictions_move_with_the_scene(av1_window):
    """Agent-centric: moving the whole scene moves the predictions and nothing else."""
    model = MacFormer(TINY).eval()
    angle, shift = 0.8, np.array([120.0, -45.0])
    targets = [av1_window.focal_track_id]
    batch, inputs = _inputs(av1_window, targets)
    moved_batch, moved_inputs = _inputs(transformed(av1_window, angle, shift), targets)
    with torch.no_grad():
        out = model(*inputs, target_slots=torch.tensor([[0]]))
        moved = model(*moved_inputs, target_slots=torch.tensor([[0]]))
    torch.testing.assert_close(moved["local_states"], out["local_states"], atol=2e-4, rtol=1e-4)
    world = out["trajectories"][0, 0].double().numpy() + batch.origin
    moved_world = moved["trajectories"][0, 0].double().numpy() + moved_batch.origin
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    np.testing.assert_allclose(moved_world, world @ rotation.T + shift, atol=2e-3)


# --- sizes and ablations --------------------------------------------------------------------


@pytest.mark.parametrize("name", ["S", "L"])
def test_parameter_counts_near_the_paper(name):
    count = count_parameters(MacFormer(preset(name, "paper")))
    paper = PAPER_PARAMETERS[name]
    assert abs(count - paper) / paper <= 0.20, f"{name}: {count} vs paper {paper}"


def test_ablation_switches_change_the_architecture(av1_window):
    base = preset("S", "paper")
    full = count_parameters(MacFormer(base))
    stack = MacFormer(base.with_(context_fusion="stack"))
    assert isinstance(stack.fusion, StackAttention) and count_parameters(stack) > full
    no_relative = MacFormer(base.with_(relative_motions=False))
    assert not hasattr(no_relative, "motion_gate") and count_parameters(no_relative) < full
    no_reference = MacFormer(base.with_(reference_extractor=False))
    assert not hasattr(no_reference, "reference_cross") and hasattr(no_reference, "direct_modes")
    _, inputs = _inputs(av1_window)
    for variant in ("stack", "no_relative", "no_reference"):
        config = {
            "stack": TINY.with_(context_fusion="stack"),
            "no_relative": TINY.with_(relative_motions=False),
            "no_reference": TINY.with_(reference_extractor=False),
        }[variant]
        with torch.no_grad():
            out = MacFormer(config).eval()(*inputs, target_slots=torch.tensor([[0, 1]]))
        assert out["trajectories"].shape == (1, 2, 6, 30, 2) and torch.isfinite(out["trajectories"]).all(), variant


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="context_fusion"):
        MacFormerConfig(context_fusion="sideways")
    with pytest.raises(ValueError, match="divisible"):
        MacFormerConfig(dim=30, heads=4)
    with pytest.raises(ValueError, match="protocol"):
        MacFormerConfig(protocol="nuscenes")
    assert MacFormerConfig.from_dict(preset("L").to_dict()) == preset("L")


def test_encoder_stages_shapes(av1_window):
    model = MacFormer(TINY).eval()
    _, inputs = _inputs(av1_window)
    slots = torch.tensor([[0, 1, 2]])
    geo = model.coupled_inputs(*inputs, target_slots=slots)
    n, a, h, t, m, d = 3, 32, AV1.history, AV1.num_timesteps, TINY.num_segments, TINY.dim
    agent_mask = geo["context_agents"].reshape(n, a)
    with torch.no_grad():
        agents = model.encode_agents(geo["motion"].reshape(n, a, h, 5), inputs[1].expand(n, a, h), agent_mask)
        segments, segment_mask = model.encode_map(
            geo["map_points"].reshape(n, m, 31, 15),
            geo["map_valid"].reshape(n, m, 31),
            geo["relative_motion"].reshape(n, m, h, 3),
            geo["relative_valid"].reshape(n, m, h),
        )
        fused_agents, fused_segments = model.fuse(agents, agent_mask, segments, segment_mask)
        references = model.references(fused_segments, segment_mask, fused_agents[:, :, 0])
    assert agents.shape == (n, t, a, d) and segments.shape == (n, t, m, d) and segment_mask.shape == (n, m)
    assert fused_agents.shape == agents.shape and fused_segments.shape == segments.shape
    assert references.shape == (n, t, TINY.num_modes, d)
    assert segment_mask.sum() == geo["map_valid"].any(-1).sum()


def test_checkpoint_round_trip_and_eval_with_a_checkpoint(tmp_path):
    import subprocess
    import sys

    from macformer.model.checkpoint import load_checkpoint, save_checkpoint

    model = MacFormer(TINY)
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, model, note="untrained, for this test only")
    loaded, checkpoint = load_checkpoint(path)
    assert loaded.config == TINY and checkpoint["note"] == "untrained, for this test only"
    for key, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value)
    result = subprocess.run(
        [sys.executable, "-m", "macformer", "eval", str(NGSIM_VAL), "--model", str(path), "--limit", "2", "--no-baselines"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "| tiny |" in result.stdout and "| 2 |" in result.stdout
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    bad = subprocess.run(
        [sys.executable, "-m", "macformer", "eval", str(NGSIM_VAL), "--model", str(tmp_path / "junk.pt")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "junk.pt" in bad.stderr


def test_averaging_checkpoints_is_the_mean_of_their_weights_and_refuses_other_configs(tmp_path):
    import subprocess
    import sys

    from macformer.model.checkpoint import load_checkpoint, save_checkpoint

    paths = []
    for seed in (0, 1, 2):
        torch.manual_seed(seed)
        paths.append(tmp_path / f"run{seed}.pt")
        # Runs may differ in what only their training loss reads (here the second's): the network is the same.
        config = TINY.with_(losses="balanced", regression_loss="distance") if seed == 1 else TINY
        save_checkpoint(paths[-1], MacFormer(config), step=10 * seed, training={"seed": seed})
    older = torch.load(paths[2], weights_only=True)  # an older checkpoint: a retired field at its default is accepted
    older["config"]["lead_vehicle"] = False
    torch.save(older, paths[2])
    out = tmp_path / "soup.pt"
    result = subprocess.run(
        [sys.executable, "-m", "macformer", "average", *map(str, paths), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    soup, record = load_checkpoint(out)
    states = [load_checkpoint(p)[0].state_dict() for p in paths]
    for name, value in soup.state_dict().items():
        torch.testing.assert_close(value, sum(state[name] for state in states) / 3)
    assert not torch.equal(soup.state_dict()["decoder_out.weight"], states[0]["decoder_out.weight"])
    assert [source["training"] for source in record["averaged_from"]] == [{"seed": 0}, {"seed": 1}, {"seed": 2}]
    assert soup.config == TINY  # the first's config

    save_checkpoint(tmp_path / "wide.pt", MacFormer(TINY.with_(dim=32)))
    refused = subprocess.run(
        [
            sys.executable,
            "-m",
            "macformer",
            "average",
            str(paths[0]),
            str(tmp_path / "wide.pt"),
            "--out",
            str(tmp_path / "bad.pt"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert refused.returncode == 2 and "config differs" in refused.stderr and "dim" in refused.stderr
    assert not (tmp_path / "bad.pt").exists()


# --- the deployment recipe ---------------------------------------------------------------

DEPLOY = TINY.with_(anchor="kinematic", ranking_head="mode_state", losses="balanced")


def test_anchored_decoder_with_zero_corrections_is_its_baseline(av1_window):
    """Zero learned offsets give exactly baseline:cv6, mode by mode, in world coordinates."""
    from macformer.evaluation.baselines import Kinematic

    model = MacFormer(DEPLOY).eval()
    torch.nn.init.zeros_(model.decoder_out.weight)
    torch.nn.init.zeros_(model.decoder_out.bias)
    batch, inputs = _inputs(av1_window)
    with torch.no_grad():
        out = model(*inputs)
    targets = [av1_window.tracks.ids[i] for i in batch.track_index if i >= 0]
    expected = Kinematic().predict(av1_window, targets)
    for slot, track in enumerate(targets):
        trajectories = out["trajectories"][0, slot].double().numpy() + batch.origin  # packing frame -> world
        baseline = expected[track].trajectories  # [K, f, 2]
        np.testing.assert_allclose(trajectories, np.broadcast_to(baseline, trajectories.shape), atol=2e-3, err_msg=track)
    speed = out["local_states"][0, : len(targets), :, :, 4]  # held speed, as the anchor
    assert (speed >= 0).all() and speed.std(dim=-1).max() < 1e-5


def _same_weights_with_and_without(inputs, **change) -> tuple[dict, dict]:
    """The outputs of one random-weight DEPLOY network with the config `change` and without it."""
    free = MacFormer(DEPLOY).eval()
    changed = MacFormer(DEPLOY.with_(**change)).eval()
    changed.load_state_dict(free.state_dict())
    with torch.no_grad():
        return changed(*inputs), free(*inputs)


def test_stay_mode_makes_a_standing_targets_braking_mode_stand_still(av1_window):
    """With stay_mode a standing target's braking mode is baseline:cv6's braking rollout exactly; every other mode,
    and every mode of a moving target, is what the same weights give without it."""
    from macformer.evaluation.baselines import Kinematic
    from macformer.model.geometry import BRAKING_MODE
    from macformer.thresholds import STANDING_SPEED_MPS

    batch, inputs = _inputs(av1_window)
    out, free_out = _same_weights_with_and_without(inputs, stay_mode=True)
    targets = [av1_window.tracks.ids[i] for i in batch.track_index if i >= 0]
    braking = Kinematic().predict(av1_window, targets)
    scene = batch.scene_inputs()
    last = latest_observed_step(scene["agent_valid"])  # [A]
    velocity = scene["agent_history"][np.arange(len(last)), last, 3:5]  # [A, 2]
    standing = np.linalg.norm(velocity, axis=-1)[: len(targets)] <= STANDING_SPEED_MPS
    assert standing.any() and not standing.all()  # the window has both kinds
    for slot, track in enumerate(targets):
        trajectories = out["trajectories"][0, slot].double().numpy() + batch.origin  # packing frame -> world
        others = [mode for mode in range(6) if not (standing[slot] and mode == BRAKING_MODE)]
        torch.testing.assert_close(out["trajectories"][0, slot, others], free_out["trajectories"][0, slot, others])
        if standing[slot]:
            np.testing.assert_allclose(trajectories[BRAKING_MODE], braking[track].trajectories[BRAKING_MODE], atol=2e-3)
            moved = free_out["trajectories"][0, slot, BRAKING_MODE] - out["trajectories"][0, slot, BRAKING_MODE]
            assert moved.abs().max() > 0.01  # without it the random offsets show
    with pytest.raises(ValueError, match="stay_mode keeps the kinematic anchors' braking mode"):
        DEPLOY.with_(anchor="none", stay_mode=True)


def _lane_map(*lanes) -> tuple[torch.Tensor, torch.Tensor]:
    """map_points [1, 1, M, 31, 15] and map_valid of (centerline [P, 2], is_intersection[, left id, right id]) lanes,
    segmented by the runtime (runtime.lanes.segment_lanes: resampling, turn and neighbour attributes), for a target at
    the origin heading along +x."""
    from macformer.data.scenario import LaneMap, LaneSegment
    from macformer.runtime.lanes import segment_lanes

    no_boundary = np.zeros((0, 3))
    segments = {}
    for i, (line, inside, *neighbours) in enumerate(lanes):
        left, right = (*neighbours, None, None)[:2]
        segments[i] = LaneSegment(
            i,
            np.c_[line, np.zeros(len(line))],
            no_boundary,
            no_boundary,
            is_intersection=inside,
            left_neighbor_id=left,
            right_neighbor_id=right,
        )
    lane_map = LaneMap(segments)
    segments = segment_lanes(lane_map)
    return torch.tensor(segments.points, dtype=torch.float32)[None, None], torch.tensor(segments.valid)[None, None]


def _rollout(step_m: float, yaw_per_step: float, steps: int = 30) -> torch.Tensor:
    """A kinematic rollout [1, 1, 1, f, 2] from the origin along +x: `step_m` per step, turning `yaw_per_step` each."""
    heading = yaw_per_step * np.arange(1, steps + 1)
    moves = step_m * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return torch.tensor(np.cumsum(moves, axis=0), dtype=torch.float32)[None, None, None]


def _kinematic_modes(keep_yaw: float = 0.0, left_yaw: float = 0.015, right_yaw: float = -0.015) -> torch.Tensor:
    """Six rollouts [1, 1, 6, 30, 2] in the kinematic modes' order (keep, straight on, turn left, turn right, brake,
    speed up): 1 m per step (braking 0.5, speeding up 1.2), the keep and turn modes turning by their yaw per step."""
    return torch.cat(
        [
            _rollout(1.0, keep_yaw),
            _rollout(1.0, 0.0),
            _rollout(1.0, left_yaw),
            _rollout(1.0, right_yaw),
            _rollout(0.5, 0.0),
            _rollout(1.2, 0.0),
        ],
        dim=2,
    )


def _left_bend() -> tuple[torch.Tensor, torch.Tensor]:
    """_lane_map of one lane bending left along a 100 m radius for 60 m, no junction."""
    bend = np.linspace(0, 0.6, 40)
    return _lane_map((np.stack([100 * np.sin(bend), 100 * (1 - np.cos(bend))], axis=-1), False))


def test_lane_snapped_rollout_follows_a_lane_and_takes_the_junctions_turn_lane():
    from macformer.model.geometry import lane_snapped

    quarter = np.linspace(0, np.pi / 2, 17)
    left_turn = np.stack([5 + 10 * np.sin(quarter), 10 - 10 * np.cos(quarter)], axis=-1)  # (5, 0) -> (15, 10), +90 deg
    points, valid = _lane_map(
        (np.array([(-10, 0), (5, 0)]), False),  # the target's approach lane along +x
        (np.array([(5, 0), (25, 0)]), True),  # straight on through the junction
        (left_turn, True),  # the junction's left turn (the runtime marks it turns_left)
        (np.array([(15, 10), (15, 40)]), False),  # the exit lane after the left turn
    )
    straight_on = _rollout(1.0, 0.0)  # 30 m, no turn of its own
    left, took_junction = lane_snapped(straight_on, points, valid, ("turns_left",))
    left = left[0, 0, 0].numpy()
    end_heading = np.degrees(np.arctan2(*(left[-1] - left[-2])[::-1]))
    assert abs(left[-1, 0] - 15) < 0.5 and left[-1, 1] > 15 and abs(end_heading - 90) < 5  # on the exit lane, going up it
    np.testing.assert_allclose(np.linalg.norm(np.diff(left, axis=0), axis=1), 1.0, atol=1e-4)  # the rollout's speed is kept
    # No right-turn lane: inside the junction nothing counts, so the rollout goes on as it was (straight on).
    right, right_took_junction = lane_snapped(straight_on, points, valid, ("turns_right",))
    torch.testing.assert_close(right, straight_on, atol=1e-4, rtol=0)
    assert took_junction.item() > 0.9 and right_took_junction.item() < 0.01  # the junction share says which took the turn

    # A rollout that drifts left on a straight road is held on its lane, and pulled back onto it from 1 m beside it.
    drifting = _rollout(1.0, 0.02) + torch.tensor([0.0, 1.0])
    points, valid = _lane_map((np.array([(-10, 0), (60, 0)]), False))
    held, held_took_junction = lane_snapped(drifting, points, valid, ("turns_left",))
    assert drifting[0, 0, 0, -1, 1] > 8 and abs(held[0, 0, 0, -1, 1]) < 0.2 and held_took_junction.item() == 0


def test_lane_snapped_rollout_without_lanes_is_the_kinematic_rollout():
    from macformer.model.geometry import lane_snapped

    turning = _rollout(0.8, 0.01)
    points, valid = _lane_map((np.array([(-10, 0), (40, 0)]), False))
    empty = torch.zeros_like(valid)
    torch.testing.assert_close(lane_snapped(turning, points, empty, ("turns_left",))[0], turning, atol=1e-4, rtol=0)
    standing = torch.zeros(1, 1, 1, 30, 2)
    torch.testing.assert_close(lane_snapped(standing, points, valid, ("turns_left",))[0], standing)


def test_junction_turns_keep_the_lane_in_one_mode_and_turn_only_into_a_junctions_turn_lane():
    """With junction_turns: on a bending road without a junction the turn modes are the kinematic turns exactly and the
    keep mode follows the bend; before a junction with a left-turn lane the left mode takes it, the right mode (no
    right-turn lane) turns kinematically and the keep mode goes straight on through the junction."""
    from macformer.model.geometry import KEEP_MODE, LEFT_MODE, RIGHT_MODE, with_lane_turns

    anchors = _kinematic_modes()  # [1, 1, 6, 30, 2]
    points, valid = _left_bend()
    modes = with_lane_turns(anchors, points, valid, junction_turns=True)[0, 0]  # [6, f, 2]
    torch.testing.assert_close(modes[[LEFT_MODE, RIGHT_MODE]], anchors[0, 0, [LEFT_MODE, RIGHT_MODE]], atol=1e-4, rtol=0)
    assert abs(modes[KEEP_MODE, -1, 1].item() - 100 * (1 - np.cos(0.3))) < 0.5  # on the bend 30 m along (4.5 m left)
    assert anchors[0, 0, KEEP_MODE, -1, 1] == 0
    # Without junction_turns both turn modes follow the same bend: two more copies of lane keeping.
    lane_turns = with_lane_turns(anchors, points, valid)[0, 0]
    assert (lane_turns[LEFT_MODE, -1] - lane_turns[RIGHT_MODE, -1]).norm() < 0.5
    assert (modes[LEFT_MODE, -1] - modes[RIGHT_MODE, -1]).norm() > 10

    quarter = np.linspace(0, np.pi / 2, 17)
    points, valid = _lane_map(
        (np.array([(-10, 0), (5, 0)]), False),  # the target's approach lane along +x
        (np.array([(5, 0), (25, 0)]), True),  # straight on through the junction
        (np.stack([5 + 10 * np.sin(quarter), 10 - 10 * np.cos(quarter)], axis=-1), True),  # its left turn
        (np.array([(15, 10), (15, 40)]), False),  # the exit lane after the left turn
    )
    modes = with_lane_turns(anchors, points, valid, junction_turns=True)[0, 0]
    torch.testing.assert_close(modes[LEFT_MODE], with_lane_turns(anchors, points, valid)[0, 0, LEFT_MODE])
    assert abs(modes[LEFT_MODE, -1, 0].item() - 15) < 0.5 and modes[LEFT_MODE, -1, 1] > 15  # up the exit lane
    torch.testing.assert_close(modes[RIGHT_MODE], anchors[0, 0, RIGHT_MODE], atol=1e-3, rtol=0)
    assert abs(modes[KEEP_MODE, -1, 1].item()) < 0.2 and modes[KEEP_MODE, -1, 0] > 29  # straight on, not left
    with pytest.raises(ValueError, match="junction_turns keeps the lane-following turn modes"):
        DEPLOY.with_(junction_turns=True)


def _left_turn_junction() -> tuple[torch.Tensor, torch.Tensor]:
    """_lane_map of an approach lane along +x into a junction with a straight-on lane and a left turn onto an exit lane."""
    quarter = np.linspace(0, np.pi / 2, 17)
    return _lane_map(
        (np.array([(-10, 0), (5, 0)]), False),
        (np.array([(5, 0), (25, 0)]), True),  # straight on through the junction
        (np.stack([5 + 10 * np.sin(quarter), 10 - 10 * np.cos(quarter)], axis=-1), True),  # its left turn
        (np.array([(15, 10), (15, 40)]), False),
    )


def test_keep_turn_lanes_keeps_a_turning_target_on_its_turn_lane_and_a_straight_one_straight_on():
    """With keep_turn_lanes the keep mode inside a junction follows the lanes of the way its own rollout turns: the
    left-turn lane for a target already turning left (0.3 rad/s), straight on for one that is not (as without it)."""
    from macformer.model.geometry import KEEP_MODE, with_lane_turns

    points, valid = _left_turn_junction()
    for keep_yaw_per_step, turns_left in ((0.03, True), (0.0, False)):
        anchors = _kinematic_modes(keep_yaw_per_step)  # [1, 1, 6, 30, 2]
        kept = with_lane_turns(anchors, points, valid, junction_turns=True, keep_turn_lanes=True)[0, 0, KEEP_MODE]
        straight_on = with_lane_turns(anchors, points, valid, junction_turns=True)[0, 0, KEEP_MODE]
        if turns_left:  # up the exit lane after the left turn; without the switch, pulled straight on through the junction
            assert abs(kept[-1, 0].item() - 15) < 0.5 and kept[-1, 1] > 12
            assert abs(straight_on[-1, 1].item()) < 3
        else:
            torch.testing.assert_close(kept, straight_on)
            assert abs(kept[-1, 1].item()) < 0.2
    with pytest.raises(ValueError, match="keep_turn_lanes chooses the junction lanes"):
        DEPLOY.with_(lane_turns=True, keep_turn_lanes=True)


def test_distinct_turn_modes_keep_a_turning_targets_turn_mode_off_its_keep_modes_turn_lane():
    """keep_turn_lanes puts a target turning left (0.3 rad/s) on the junction's left-turn lane in its keep mode, and the
    turn-left mode takes the same lane: one path twice. With distinct_turn_modes the turn-left mode stays its kinematic
    turn; the keep mode, the turn-right mode and a target going straight on are as without the switch."""
    from macformer.model.geometry import KEEP_MODE, LEFT_MODE, RIGHT_MODE, with_lane_turns

    points, valid = _left_turn_junction()
    for keep_yaw_per_step in (0.03, 0.0):  # turning left, straight on
        anchors = _kinematic_modes(keep_yaw_per_step, keep_yaw_per_step + 0.015, keep_yaw_per_step - 0.015)
        same_lane = with_lane_turns(anchors, points, valid, junction_turns=True, keep_turn_lanes=True)[0, 0]  # [6, f, 2]
        distinct = with_lane_turns(anchors, points, valid, junction_turns=True, keep_turn_lanes=True, distinct_turn_modes=True)[
            0, 0
        ]
        if keep_yaw_per_step:
            assert (same_lane[KEEP_MODE, -1] - same_lane[LEFT_MODE, -1]).norm() < 1  # both up the exit lane
            torch.testing.assert_close(distinct[LEFT_MODE], anchors[0, 0, LEFT_MODE], atol=1e-3, rtol=0)
            assert (distinct[KEEP_MODE, -1] - distinct[LEFT_MODE, -1]).norm() > 3
            others = [k for k in range(6) if k != LEFT_MODE]
            torch.testing.assert_close(distinct[others], same_lane[others])
            assert RIGHT_MODE in others
        else:
            torch.testing.assert_close(distinct, same_lane)
    with pytest.raises(ValueError, match="distinct_turn_modes keeps a turn mode apart"):
        DEPLOY.with_(lane_turns=True, junction_turns=True, distinct_turn_modes=True)


def test_lane_turns_changes_only_the_turn_modes(av1_window):
    from macformer.model.geometry import LEFT_MODE, RIGHT_MODE

    _, inputs = _inputs(av1_window)
    out, free_out = _same_weights_with_and_without(inputs, lane_turns=True)
    others = [mode for mode in range(6) if mode not in (LEFT_MODE, RIGHT_MODE)]
    torch.testing.assert_close(out["trajectories"][:, :, others], free_out["trajectories"][:, :, others])
    turns = [LEFT_MODE, RIGHT_MODE]
    assert (out["trajectories"][:, :, turns] - free_out["trajectories"][:, :, turns]).abs().max() > 0.1
    with pytest.raises(ValueError, match="lane_turns snaps the kinematic anchors' turn modes"):
        DEPLOY.with_(anchor="none", lane_turns=True)


def test_ranking_head_sees_each_mode_but_does_not_move_it(av1_window):
    model = MacFormer(DEPLOY)
    _, inputs = _inputs(av1_window)
    out = model(*inputs, target_slots=torch.tensor([[0]]))
    assert out["probabilities"][0, 0].std() > 0  # modes get different scores
    out["probabilities"][0, 0, 0].backward()
    assert model.decoder_out.weight.grad is None or model.decoder_out.weight.grad.abs().max() == 0  # paths are inputs only
    assert model.agent_embed[0].weight.grad.abs().max() > 0  # but the shared encoder learns from the ranking


def test_fine_tuning_a_paper_checkpoint_into_the_anchored_recipe():
    from macformer.model.checkpoint import load_compatible

    paper, deploy = MacFormer(TINY), MacFormer(DEPLOY)
    fresh = load_compatible(deploy, paper)
    assert {"decoder_out.weight", "decoder_out.bias", "probability_head.0.weight", "mode_path_embed.0.weight"} <= set(fresh)
    assert all(name.startswith(("decoder_out.", "capture_head.", "probability_head.", "mode_path_embed.")) for name in fresh)
    torch.testing.assert_close(deploy.agent_embed[0].weight, paper.agent_embed[0].weight)
    assert load_compatible(MacFormer(TINY), paper) == []  # same recipe: everything carries over


def test_mode_comparison_starts_as_the_ranking_head_without_it_and_scores_a_mode_against_the_others(av1_window):
    from macformer.model.checkpoint import load_compatible

    with pytest.raises(ValueError, match="mode_comparison"):
        MacFormerConfig(mode_comparison=True)  # the paper's head scores the mean reference feature, no mode features
    without, compared = MacFormer(DEPLOY).eval(), MacFormer(DEPLOY.with_(mode_comparison=True)).eval()
    fresh = load_compatible(compared, without)
    assert fresh and all(name.startswith("mode_compare") for name in fresh)
    head = set(map(id, compared.ranking_head_parameters()))
    assert {id(p) for name, p in compared.named_parameters() if name.startswith("mode_compare")} <= head
    _, inputs = _inputs(av1_window)
    with torch.no_grad():
        before, same = without(*inputs), compared(*inputs)
        torch.testing.assert_close(same["probabilities"], before["probabilities"])  # zero-initialised: the same head
        torch.nn.init.normal_(compared.mode_compare_out.weight)
        changed = compared(*inputs)
    assert not torch.allclose(changed["probabilities"], before["probabilities"])
    torch.testing.assert_close(changed["trajectories"], before["trajectories"])  # it only ranks

    # A mode's score depends on the other modes' features: moving mode 5's decoder state moves mode 0's score, which
    # the head without the comparison scores from mode 0's features alone.
    refs, state = torch.randn(2, 3, 6, DEPLOY.dim), torch.randn(2, 6, DEPLOY.dim)  # F_psi [N, T, K, D], [N, K, D]
    target_now, positions = torch.randn(2, DEPLOY.dim), torch.randn(1, 2, 6, DEPLOY.future, 2)  # [N, D], [G, Bt, K, f, 2]
    geo = {"anchors": torch.zeros(1, 2, 6, DEPLOY.future, 2)}
    moved_state = state.clone()
    moved_state[:, 5] += 1.0
    with torch.no_grad():
        scores = {
            name: [head.score_modes(**head.ranking_inputs(refs, s, target_now, positions, geo)) for s in (state, moved_state)]
            for name, head in (("without", without), ("compared", compared))
        }
    torch.testing.assert_close(scores["without"][0][:, 0], scores["without"][1][:, 0])
    assert not torch.allclose(scores["compared"][0][:, 0], scores["compared"][1][:, 0])
