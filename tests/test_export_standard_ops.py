"""The export with attention as standard ONNX operators (for runtimes without onnxruntime's contrib
operators). A file of its own, so that pytest-xdist can run its export beside test_export_runtime's."""

import pytest

from conftest import AV2_FIXTURE, tiny_deploy_model

torch = pytest.importorskip("torch")


@pytest.mark.slow
def test_standard_ops_export_has_no_contrib_operator_and_answers_like_pytorch(tmp_path):
    """Like the fused export (test_export_runtime), within 1e-4 of PyTorch on a real scene, so the two agree; the model
    also has the stay mode (--stay-mode; the scene has standing agents), the lane-following turn modes for junctions
    with every junction switch (--lane-turns --junction-turns --keep-turn-lanes --distinct-turn-modes) and the
    ranking's mode comparison (--mode-comparison), so their operators are covered too."""
    import onnx

    from macformer.export.onnx_export import export
    from macformer.model.checkpoint import save_checkpoint

    model = tiny_deploy_model(
        stay_mode=True, lane_turns=True, junction_turns=True, keep_turn_lanes=True, distinct_turn_modes=True, mode_comparison=True
    )
    save_checkpoint(tmp_path / "tiny.pt", model)
    standard = export(tmp_path / "tiny.pt", tmp_path / "standard.onnx", standard_ops=True, validate_on=[AV2_FIXTURE])
    assert standard.passed, standard.checks
    assert standard.max_difference["trajectories"] <= 1e-4 and "on 2 scene(s)" in " ".join(standard.checks)
    proto = onnx.load(str(standard.path))
    assert {node.domain for node in proto.graph.node} <= {"", "ai.onnx"}
    assert {p.key: p.value for p in proto.metadata_props}["macformer.attention"] == "standard"
