"""The GPU benchmark's machinery, on this CPU machine: engines that cannot run are recorded, not fatal."""

import numpy as np
import pytest

from conftest import AV2_FIXTURE
from macformer.data import AV1, cut_window, read_scenario
from macformer.runtime.batching import pack_batches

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
