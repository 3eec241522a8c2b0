"""The GPU benchmark's machinery, on a CPU: engines that cannot run are recorded, not fatal."""

import numpy as np
import pytest

from macformer.data import AV1, cut_window, read_scenario
from macformer.runtime.packing import pack_batches

from conftest import AV2_FIXTURE

pytest.importorskip("torch")
gpu = pytest.importorskip("macformer.benchmarks.gpu")


@pytest.fixture(scope="module")
def scene_inputs():
    return pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))[0].graph_inputs()


def test_an_onnxruntime_engine_is_timed_and_compared(tiny_onnx, scene_inputs):
    import onnxruntime as ort

    reference = ort.InferenceSession(str(tiny_onnx), providers=["CPUExecutionProvider"]).run(None, scene_inputs)[0]
    result = gpu.measure_onnxruntime(tiny_onnx, [("CPUExecutionProvider", {})], scene_inputs, reference + 0.25, runs=2)
    assert result["status"] == "ok" and result["providers"] == ["CPUExecutionProvider"]
    assert 0 < result["p50_ms"] <= result["p99_ms"]
    assert result["max_trajectory_difference_m"] == pytest.approx(0.25, abs=1e-5)


def test_a_missing_provider_is_recorded_with_its_reason(tiny_onnx, scene_inputs):
    import onnxruntime as ort

    if "TensorrtExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has TensorRT")
    engines = gpu.onnxruntime_engines(tiny_onnx, tiny_onnx, tiny_onnx.parent)
    assert set(engines) == {f"onnxruntime_{p}_{d}" for p in ("cuda", "tensorrt") for d in ("fp32", "fp16")}
    result = gpu.measure_onnxruntime(*engines["onnxruntime_tensorrt_fp16"], scene_inputs, np.zeros(1), runs=1)
    assert result["status"].startswith("unavailable: TensorrtExecutionProvider is not in this onnxruntime build")


def test_failures_and_a_spent_budget_do_not_stop_the_run():
    import time

    def broken():
        raise RuntimeError("TensorRT could not build an engine")

    assert gpu._guarded(broken, time.monotonic() + 60) == {"status": "failed: RuntimeError: TensorRT could not build an engine"}
    assert gpu._guarded(lambda: {"status": "ok"}, time.monotonic() - 1)["status"] == "skipped: the time budget was spent"


def test_mtos_ablation_variants_share_one_budget_and_differ_only_in_their_losses():
    import argparse

    from macformer.benchmarks import mtos_ablation
    from macformer.model.train_options import build_parser

    args = argparse.Namespace(data=["train-a", "train-b"], runs_dir="runs/mtos", epochs=0.2129, precision="bf16", cache="cache")
    parsed = {
        variant: vars(build_parser().parse_args(mtos_ablation.train_command(variant, args)[4:]))
        for variant in mtos_ablation.VARIANTS
    }
    switches = ("out", "couple_loss", "capture_loss")
    recipe = {key: value for key, value in parsed["full"].items() if key not in switches}
    for variant, values in parsed.items():
        assert {key: value for key, value in values.items() if key not in switches} == recipe
        assert values["out"] == f"runs/mtos/{variant}"
    assert recipe["epochs"] == 0.2129 and recipe["seed"] == 0 and recipe["data"] == ["train-a", "train-b"]
    assert recipe["recipe"] == "paper"  # the paper's ablation
    assert [(v["couple_loss"], v["capture_loss"]) for v in parsed.values()] == [
        (None, None),  # the recipe's: both on
        (False, None),
        (None, False),
        (False, False),
    ]
    other_seed = vars(build_parser().parse_args(mtos_ablation.train_command("no-both", args, seed=1)[4:]))
    assert other_seed["seed"] == 1 and other_seed["out"] == "runs/mtos/no-both-seed1"
    assert {k: v for k, v in other_seed.items() if k not in switches + ("seed",)} == {
        k: v for k, v in recipe.items() if k != "seed"
    }


def test_mtos_ablation_means_each_variant_over_its_seeds():
    from macformer.benchmarks import mtos_ablation

    runs = [(variant, seed) for seed in (0, 1) for variant in mtos_ablation.VARIANTS]
    names = [f"{variant} seed {seed}" for variant, seed in runs]
    rows = {name: {"minADE6": 1.0, "minFDE6": 2.0 + k, "MR6": 0.5} for k, name in enumerate(names)}
    means = mtos_ablation.mean_over_seeds({"set": {"results": rows}}, names, runs)["set"]
    assert means["full"]["minFDE6"] == 4.0 and means["full"]["minFDE6_spread"] == 4.0  # runs 0 and 4
    assert means["no-both"]["minFDE6"] == 7.0 and means["no-both"]["MR6"] == 0.5


def test_the_targets_benchmark_keeps_the_call_and_moves_only_the_mask():
    from macformer.benchmarks import targets

    batch = targets.scene_with_every_slot_a_target(AV2_FIXTURE)
    occupied = batch.track_index >= 0
    np.testing.assert_array_equal(batch.is_target, occupied)
    assert occupied.sum() > 8
    default = pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))[0]
    np.testing.assert_array_equal(batch.track_index, default.track_index)  # the same slots as the default call
    inputs = targets.with_targets(batch, 3)
    assert inputs["target_mask"].sum() == 3 and inputs["target_mask"][:3].all()
    np.testing.assert_array_equal(inputs["agent_history"], batch.agent_history)
    assert targets.with_targets(batch, 32)["target_mask"].sum() == occupied.sum()


def test_profile_gives_kernel_time_by_operator_type(tiny_onnx, tmp_path):
    import json

    from macformer.benchmarks import profile

    out = tmp_path / "profile.json"
    profile.main(["--model", str(tiny_onnx), "--scene", "av2-fixture", "--runs", "2", "--threads", "1", "--json", str(out)])
    report = json.loads(out.read_text())
    by_op = report["ms_per_call_by_op_type"]
    assert {"MultiHeadAttention", "Gemm"} <= set(by_op) and all(ms > 0 for ms in by_op.values())
    assert list(by_op.values()) == sorted(by_op.values(), reverse=True)
    assert report["kernel_ms_per_call"] == pytest.approx(sum(by_op.values()))
    assert len(report["call_ms"]) == 2 and report["kernel_ms_per_call"] < 1.5 * max(report["call_ms"])
