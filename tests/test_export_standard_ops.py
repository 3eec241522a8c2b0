"""The export with attention as standard ONNX operators (for runtimes without onnxruntime's contrib
operators). A file of its own, so that pytest-xdist can run its export beside test_export_runtime's."""

import numpy as np
import pytest

from conftest import AV2_FIXTURE, tiny_deploy_model

torch = pytest.importorskip("torch")


def test_standard_ops_export_has_no_contrib_operator_and_answers_like_pytorch(tmp_path):
    """Like the fused export (test_export_runtime), within 1e-4 of PyTorch on a real scene, so the two agree; the model
    also has the offset deadzone (--offset-deadzone), the stay mode (--stay-mode; the scene has standing agents), the
    lane-following turn modes for junctions with every junction switch (--lane-turns --junction-turns --keep-turn-lanes
    --distinct-turn-modes --junction-keep) and the ranking's mode comparison (--mode-comparison), so their operators
    are covered too (--lane-changes: the next test)."""
    import onnx

    from macformer.export.onnx_export import export
    from macformer.model.checkpoint import save_checkpoint

    model = tiny_deploy_model(offset_deadzone=0.05, stay_mode=True, lane_turns=True, junction_turns=True, keep_turn_lanes=True,
                              distinct_turn_modes=True, junction_keep=True, mode_comparison=True)
    save_checkpoint(tmp_path / "tiny.pt", model)
    standard = export(tmp_path / "tiny.pt", tmp_path / "standard.onnx", standard_ops=True, validate_on=[AV2_FIXTURE])
    assert standard.passed, standard.checks
    assert standard.max_difference["trajectories"] <= 1e-4 and "on 2 scene(s)" in " ".join(standard.checks)
    proto = onnx.load(str(standard.path))
    assert {node.domain for node in proto.graph.node} <= {"", "ai.onnx"}
    assert {p.key: p.value for p in proto.metadata_props}["macformer.attention"] == "standard"


def test_lane_changes_export_with_standard_operators_and_answer_like_pytorch(tmp_path):
    """The lane changes of the turn modes (--lane-changes, geometry.lane_changed) as a graph of their own, on the real
    scene's lanes: the rest of a model with them is the graph above (a whole model would be two more minutes of export,
    most of it the lane-following loop exported above)."""
    import onnx
    import onnxruntime as ort

    from macformer.data import AV1, cut_window, read_scenario
    from macformer.data.scenario import TIMESTEP_S
    from macformer.model import geometry
    from macformer.runtime.batching import pack_batches

    class LaneChanges(torch.nn.Module):
        def forward(self, paths, map_points, map_valid):
            return geometry.lane_changed(paths, map_points, map_valid, ("has_left_neighbor", "has_right_neighbor"), TIMESTEP_S)

    model = tiny_deploy_model(lane_turns=True).eval()
    inputs = pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))[0].graph_inputs()
    slots = torch.arange(int(inputs["agent_valid"].any(axis=-1).sum()))[None]  # [1, Bt]: every occupied slot
    with torch.no_grad():
        geo = model.coupled_inputs(*(torch.from_numpy(inputs[name])[None] for name in
                                     ("agent_history", "agent_valid", "lane_points", "lane_valid")), target_slots=slots)
    turns = (geometry.LEFT_MODE, geometry.RIGHT_MODE)
    arguments = (geo["anchors"][:, :, list(turns)], geo["map_points"], geo["map_valid"])  # [1, Bt, 2, f, 2], ...
    expected = LaneChanges()(*arguments)
    assert (expected - arguments[0]).abs().max() > 1  # some target has a neighbouring lane to change into
    names = ["paths", "map_points", "map_valid"]
    path = tmp_path / "lane_changes.onnx"
    torch.onnx.export(LaneChanges(), arguments, str(path), input_names=names, dynamo=True, external_data=False)
    assert {node.domain for node in onnx.load(str(path)).graph.node} <= {"", "ai.onnx"}
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (got,) = session.run(None, dict(zip(names, (a.numpy() for a in arguments))))
    np.testing.assert_allclose(got, expected.numpy(), atol=1e-4, rtol=0)
