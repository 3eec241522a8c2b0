"""OIP v2 through the KServe Python SDK's REST client, against `macformer serve` in a real process.

The SDK brings uvloop, httptools and a Kubernetes client, so it lives in a virtualenv of its own
(requirements/kserve-client.txt) and runs tests/kserve_client.py there; the answers must equal the
runtime's own. uv makes that virtualenv (3 s here, against 63 s for venv and pip)."""

import subprocess
import sys

import numpy as np

from macformer.benchmarks.serving import free_port, serve, stop
from macformer.data import AV1, cut_window, read_scenario
from macformer.runtime.packing import pack_batches

from conftest import AV2_FIXTURE, REPO


def test_the_kserve_sdk_infers_with_json_and_binary_tensors(tmp_path, tiny_onnx, tiny_predictor):
    from uv import find_uv_bin

    uv, venv = find_uv_bin(), tmp_path / "venv"
    subprocess.run([uv, "venv", "--quiet", "--python", sys.executable, str(venv)], check=True)
    python = str(venv / "bin" / "python")
    subprocess.run(
        [uv, "pip", "install", "--quiet", "--python", python, "-r", str(REPO / "requirements" / "kserve-client.txt")], check=True
    )
    inputs = pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))[0].graph_inputs()
    np.savez(tmp_path / "inputs.npz", **inputs)
    port = free_port()
    server = serve(tiny_onnx, port, threads=1)
    try:
        run = subprocess.run(
            [
                python,
                str(REPO / "tests" / "kserve_client.py"),
                f"http://127.0.0.1:{port}",
                "macformer-tiny",
                str(tmp_path / "inputs.npz"),
                str(tmp_path),
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        stop(server)
    assert run.returncode == 0, run.stdout + run.stderr
    trajectories, probabilities = tiny_predictor.run_inputs(inputs)
    for encoding in ("json", "binary"):
        answer = np.load(tmp_path / f"{encoding}.npz")
        np.testing.assert_allclose(answer["trajectories"], trajectories, atol=1e-5, err_msg=encoding)
        np.testing.assert_allclose(answer["probabilities"], probabilities, atol=1e-6, err_msg=encoding)
