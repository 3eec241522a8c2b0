"""The OIP v2 routes as Triton and KServe users reach them: the official `tritonclient[http]`
against `macformer serve` in a real process, with JSON tensors and with the binary tensor
data extension, and its errors."""

import numpy as np
import pytest

httpclient = pytest.importorskip("tritonclient.http")
from tritonclient.utils import InferenceServerException  # noqa: E402

from macformer.benchmarks.serving import free_port, serve, stop  # noqa: E402
from macformer.data import AV1, cut_window, read_scenario  # noqa: E402
from macformer.runtime.contract import input_specs  # noqa: E402
from macformer.runtime.packing import pack_batches  # noqa: E402

from conftest import AV2_FIXTURE  # noqa: E402

DATATYPES = {"float32": "FP32", "bool": "BOOL"}


@pytest.fixture(scope="module")
def triton(tiny_onnx):
    port = free_port()
    server = serve(tiny_onnx, port, threads=1)
    try:
        yield httpclient.InferenceServerClient(f"127.0.0.1:{port}", network_timeout=120.0)
    finally:
        stop(server)


@pytest.fixture(scope="module")
def scene():
    batch = pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))[0]
    return batch.graph_inputs()


def _inputs(arrays: dict, binary: bool) -> list:
    tensors = []
    for spec in input_specs(AV1):
        tensor = httpclient.InferInput(spec.name, list(spec.shape), DATATYPES[spec.dtype])
        tensor.set_data_from_numpy(arrays[spec.name], binary_data=binary)
        tensors.append(tensor)
    return tensors


def test_health_and_metadata(triton):
    assert triton.is_server_live() and triton.is_server_ready() and triton.is_model_ready("macformer-tiny")
    assert "binary_tensor_data" in triton.get_server_metadata()["extensions"]
    metadata = triton.get_model_metadata("macformer-tiny")
    assert [(t["name"], t["datatype"], t["shape"]) for t in metadata["inputs"]] == [
        (s.name, DATATYPES[s.dtype], list(s.shape)) for s in input_specs(AV1)
    ]
    assert [t["name"] for t in metadata["outputs"]] == ["trajectories", "probabilities"]


@pytest.mark.parametrize("binary_inputs, binary_outputs", [(False, False), (True, True), (True, False), (False, True)])
def test_infer_gives_the_runtime_answer(triton, tiny_predictor, scene, binary_inputs, binary_outputs):
    outputs = [httpclient.InferRequestedOutput(name, binary_data=binary_outputs) for name in ("trajectories", "probabilities")]
    result = triton.infer("macformer-tiny", _inputs(scene, binary_inputs), outputs=outputs)
    trajectories, probabilities = tiny_predictor.run_inputs(scene)
    np.testing.assert_allclose(result.as_numpy("trajectories"), trajectories, atol=1e-5)
    np.testing.assert_allclose(result.as_numpy("probabilities"), probabilities, atol=1e-6)
    assert (result.get_output("trajectories").get("parameters", {}).get("binary_data_size") is not None) == binary_outputs


def test_infer_without_requested_outputs_returns_all_in_binary(triton, tiny_predictor, scene):
    result = triton.infer("macformer-tiny", _inputs(scene, True))  # the client then asks binary_data_output
    trajectories, _ = tiny_predictor.run_inputs(scene)
    np.testing.assert_allclose(result.as_numpy("trajectories"), trajectories, atol=1e-5)
    assert result.as_numpy("probabilities").shape == (32, 6)


def test_errors_name_the_tensor(triton, scene):
    wrong = {**scene, "agent_history": scene["agent_history"][:, :10]}  # [32, 10, 5]
    tensors = _inputs(scene, True)
    tensors[0] = httpclient.InferInput("agent_history", [32, 10, 5], "FP32")
    tensors[0].set_data_from_numpy(wrong["agent_history"], binary_data=True)
    with pytest.raises(InferenceServerException, match="agent_history: shape must be"):
        triton.infer("macformer-tiny", tensors)
    with pytest.raises(InferenceServerException, match="missing tensor 'target_mask'"):
        triton.infer("macformer-tiny", _inputs(scene, True)[:4])
    with pytest.raises(InferenceServerException, match="not served here"):
        triton.infer("another-model", _inputs(scene, True))
