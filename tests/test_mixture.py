"""A mixture of networks' modes as one model: the reduction, the checkpoint, the pooled ranking, and the export."""

import json
import subprocess
import sys

import numpy as np
import onnx
import pytest

torch = pytest.importorskip("torch")

from macformer.data import AV1, cut_window, read_scenario  # noqa: E402
from macformer.evaluation.runner import evaluation_targets  # noqa: E402
from macformer.model.checkpoint import load_checkpoint, load_model, save_checkpoint, save_mixture, save_pooled_mixture  # noqa: E402
from macformer.model.mixture import ModeMixture, reduce_modes  # noqa: E402
from macformer.runtime.packing import pack_batches  # noqa: E402

from conftest import AV2_FIXTURE, tiny_deploy_model  # noqa: E402

STEPS = np.linspace(0.1, 1.0, 30)[:, None]


def _paths(*endpoints) -> torch.Tensor:
    return torch.from_numpy(np.stack([STEPS * e for e in endpoints]))[None]  # [1, M, 30, 2] straight paths


def test_modes_within_the_radius_merge_into_the_heaviest_and_k_stay():
    """Heaviest first: [31, 0.5] absorbs [30, 0] (1.1 m away), [30, 6] and [20, 0] are kept, and the two beyond every
    kept mode once K = 3 are kept are dropped (the probabilities renormalised)."""
    trajectories = _paths([30.0, 0.0], [30.0, 6.0], [0.0, 0.0], [31.0, 0.5], [20.0, 0.0], [30.0, -6.0])
    weights = torch.tensor([[0.25, 0.16, 0.10, 0.30, 0.14, 0.05]], dtype=torch.float64)
    reduced, probabilities = reduce_modes(trajectories, weights, num_modes=3)
    np.testing.assert_allclose(reduced[0, :, -1].numpy(), [[31.0, 0.5], [30.0, 6.0], [20.0, 0.0]])
    np.testing.assert_allclose(probabilities[0].numpy(), np.array([0.55, 0.16, 0.14]) / 0.85, rtol=1e-6)


def test_when_fewer_than_k_stay_apart_the_farthest_absorbed_modes_come_back():
    """All three end within 2 m of the heaviest: it absorbs both, then the farthest ([11.5, 0]) and the next come
    back with their own weights."""
    reduced, probabilities = reduce_modes(
        _paths([10.0, 0.0], [10.5, 0.0], [11.5, 0.0]), torch.tensor([[0.5, 0.3, 0.2]], dtype=torch.float64), num_modes=3
    )
    np.testing.assert_allclose(reduced[0, :, -1].numpy(), [[10.0, 0.0], [10.5, 0.0], [11.5, 0.0]])
    np.testing.assert_allclose(probabilities[0].numpy(), [0.5, 0.3, 0.2], rtol=1e-6)


def _networks():
    """Two networks with other anchors (kinematic modes, lane modes) and a second ranking head of the second."""
    kinematic = tiny_deploy_model(num_segments=16)
    lanes = tiny_deploy_model(num_segments=16, lane_turns=True, junction_turns=True, mode_comparison=True)
    second_head = tiny_deploy_model(num_segments=16, lane_turns=True, junction_turns=True, mode_comparison=True)
    second_head.load_state_dict(lanes.state_dict())
    torch.manual_seed(1)
    for parameter in second_head.ranking_head_parameters():
        torch.nn.init.normal_(parameter, std=0.3)
    return kinematic, lanes, second_head


@pytest.fixture(scope="module")
def mixture_file(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixture")
    for name, network in zip(("kinematic", "lanes", "second_head"), _networks()):
        save_checkpoint(root / f"{name}.pt", network)
    made = _mix(str(root / "kinematic.pt"), f"{root / 'lanes.pt'},{root / 'second_head.pt'}", "--out", str(root / "mixture.pt"))
    assert made.returncode == 0, made.stderr
    return root


def _mix(*arguments):
    return subprocess.run([sys.executable, "-m", "macformer", "mix", *arguments], capture_output=True, text=True, timeout=300)


def test_a_mixture_checkpoint_predicts_its_components_pooled(mixture_file):
    """The loaded mixture's answer is the components' modes, the second ranked by the mean of its two heads, each
    component weighing 1/2, reduced to K; the heads share the network's trajectories."""
    mixture, _ = load_model(mixture_file / "mixture.pt")
    assert isinstance(mixture, ModeMixture)
    kinematic, lanes, second_head = _networks()
    inputs = _scene_inputs()
    with torch.no_grad():
        got = mixture(*inputs)
        a, b, c = (network(*inputs) for network in (kinematic, lanes, second_head))
    torch.testing.assert_close(b["trajectories"], c["trajectories"])
    assert not torch.allclose(b["probabilities"], c["probabilities"])  # the second head ranks otherwise
    g, bt, k = a["probabilities"].shape
    pooled = torch.cat([a["trajectories"], b["trajectories"]], dim=2).flatten(0, 1)  # [N, 2 K, f, 2]
    weights = torch.cat([a["probabilities"] / 2, (b["probabilities"] + c["probabilities"]) / 4], dim=2).flatten(0, 1)
    expected, probabilities = reduce_modes(pooled, weights, k)
    torch.testing.assert_close(got["trajectories"], expected.reshape(g, bt, k, *expected.shape[2:]))
    torch.testing.assert_close(got["probabilities"], probabilities.reshape(g, bt, k))
    assert not torch.allclose(got["probabilities"], a["probabilities"])  # not one component's answer


def test_networks_with_one_encoder_run_it_once_and_answer_as_if_run_apart(mixture_file, monkeypatch):
    """The fixture's networks differ in their anchors and heads only: the loaded mixture encodes once and decodes
    twice, with the answer of each network run on its own; a network with other encoder weights runs its own."""
    from macformer.model.macformer import MacFormer

    mixture, _ = load_model(mixture_file / "mixture.pt")
    assert mixture.encoder_sources == (0, 0)
    encodings = []
    original_encode = MacFormer.encode
    monkeypatch.setattr(MacFormer, "encode", lambda self, *a, **k: encodings.append(self) or original_encode(self, *a, **k))
    inputs = _scene_inputs()
    with torch.no_grad():
        shared = mixture(*inputs)
        assert len(encodings) == 1
        mixture.encoder_sources = (0, 1)  # as if the encoders differed: each network runs its own
        apart = mixture(*inputs)
    assert len(encodings) == 2 + 1
    torch.testing.assert_close(shared["trajectories"], apart["trajectories"], rtol=0, atol=0)
    torch.testing.assert_close(shared["probabilities"], apart["probabilities"], rtol=0, atol=0)

    kinematic, lanes, _ = _networks()
    with torch.no_grad():
        lanes.agent_social.norm1.bias.add_(0.1)  # one encoder weight differs
    assert ModeMixture([[kinematic], [lanes]]).encoder_sources == (0, 1)


def test_a_head_of_another_network_and_a_mixture_as_a_network_are_refused(mixture_file, tmp_path):
    with pytest.raises(ValueError, match="kinematic.pt: not a ranking head of .*lanes.pt"):
        save_mixture(
            [[mixture_file / "lanes.pt", mixture_file / "kinematic.pt"], [mixture_file / "kinematic.pt"]], tmp_path / "m.pt"
        )
    with pytest.raises(ValueError, match="at least two components"):
        save_mixture([[mixture_file / "kinematic.pt"]], tmp_path / "m.pt")
    with pytest.raises(ValueError, match="a mixture of networks .* only a single network's checkpoint can be trained"):
        load_checkpoint(mixture_file / "mixture.pt")
    refused = _mix(
        f"{mixture_file / 'lanes.pt'},{mixture_file / 'kinematic.pt'}",
        str(mixture_file / "kinematic.pt"),
        "--out",
        str(tmp_path / "bad.pt"),
    )
    assert refused.returncode == 2 and "not a ranking head" in refused.stderr and not (tmp_path / "bad.pt").exists()
    refused = _mix(
        str(mixture_file / "kinematic.pt"),
        str(mixture_file / "lanes.pt"),
        "--merge-radius",
        "0",
        "--out",
        str(tmp_path / "bad.pt"),
    )
    assert refused.returncode == 2 and "--merge-radius" in refused.stderr


def _scene_inputs():
    batch = pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))[0]
    return [torch.from_numpy(x)[None] for x in batch.scene_inputs().values()]


def _with_trained_pooled_ranking(mixture: ModeMixture) -> ModeMixture:
    """The mixture with a pooled ranking whose correction is not zero (as if trained)."""
    torch.manual_seed(2)
    torch.nn.init.normal_(mixture.add_pooled_ranking().correction.weight, std=1.0)
    return mixture


def test_a_pooled_ranking_starts_as_the_plain_mixture_and_reweights_its_pooled_modes(mixture_file):
    """Untrained, a pooled ranking gives the plain mixture's answer; with a correction it picks and weighs the same
    pooled modes otherwise, and hands training the pooled modes' states and ranking inputs."""
    mixture, _ = load_model(mixture_file / "mixture.pt")
    inputs = _scene_inputs()
    with torch.no_grad():
        plain = mixture(*inputs)
        mixture.add_pooled_ranking()
        untrained = mixture(*inputs)
        trained = _with_trained_pooled_ranking(mixture)(*inputs)
        pooled_ends = torch.cat([network(*inputs)["trajectories"][..., -1, :] for network, *_ in mixture.components], dim=2)
    torch.testing.assert_close(untrained["trajectories"], plain["trajectories"])
    torch.testing.assert_close(untrained["probabilities"], plain["probabilities"])
    assert not torch.allclose(trained["probabilities"], plain["probabilities"], atol=1e-3)
    k = mixture.config.num_modes
    assert trained["local_states"].shape[2] == 2 * k and trained["ranking_inputs"]["log_weights"].shape[-1] == 2 * k
    gaps = (trained["trajectories"][..., -1, :][:, :, :, None] - pooled_ends[:, :, None]).norm(dim=-1)  # [G, Bt, K, 2 K]
    assert gaps.amin(dim=-1).max() < 1e-5  # every mode it keeps is one of the pooled modes
    torch.testing.assert_close(trained["probabilities"].sum(-1), torch.ones(trained["probabilities"].shape[:2]))


@pytest.mark.slow
def test_a_mixture_with_a_pooled_ranking_exports_to_the_same_contract_and_matches_pytorch(mixture_file, ngsim_val_dirs):
    from macformer.evaluation.runner import load_predictor
    from macformer.export.onnx_export import export

    mixture, record = load_model(mixture_file / "mixture.pt")
    save_pooled_mixture(mixture_file / "pooled.pt", _with_trained_pooled_ranking(mixture), record)
    report = export(mixture_file / "pooled.pt", mixture_file / "pooled.onnx", validate_on=[AV2_FIXTURE, ngsim_val_dirs[0]])
    assert report.passed, report.checks
    recorded = json.loads({p.key: p.value for p in onnx.load(str(report.path)).metadata_props}["macformer.mixture"])
    assert recorded["merge_radius_m"] == 2.0 and recorded["pooled_ranking"]
    assert [len(c["sources"]) for c in recorded["components"]] == [1, 2]
    window = cut_window(read_scenario(ngsim_val_dirs[0]), AV1)
    targets = evaluation_targets(window, "scored")
    onnx_answer, torch_answer = (
        load_predictor(str(path)).predict(window, targets) for path in (report.path, mixture_file / "pooled.pt")
    )
    for track in targets:
        np.testing.assert_allclose(onnx_answer[track].trajectories, torch_answer[track].trajectories, atol=1e-3)
        np.testing.assert_allclose(onnx_answer[track].probabilities, torch_answer[track].probabilities, atol=1e-4)
