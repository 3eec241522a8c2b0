"""The service as users run it: `macformer serve` in a real uvicorn process on 127.0.0.1.

A bounded burst of concurrent requests must each get their own correct answer, share graph
calls (dynamic batching, seen in /metrics), and an overloaded server must answer 503 with
Retry-After rather than hang. The last test installs the service the way the Dockerfile
does (a fresh virtualenv, the serve extra only, no torch) and starts it.
"""

import asyncio
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
pytest.importorskip("uvicorn")

from conftest import NGSIM_VAL, REPO  # noqa: E402
from macformer.data import read_scenario, scenario_to_dict  # noqa: E402

TEMPLATES = 8


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(command: list[str], env: dict, port: int, timeout_s: float = 120.0) -> subprocess.Popen:
    process = subprocess.Popen(command, env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if process.poll() is not None:
            raise AssertionError(f"the server exited ({process.returncode}): {process.stdout.read()}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=1).status_code == 200:
                return process
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    process.kill()
    raise AssertionError(f"the server was not ready within {timeout_s} s: {process.stdout.read()}")


def _stop(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()


def _serve(model: Path, port: int, **env) -> subprocess.Popen:
    settings = {"MACFORMER_MODEL": str(model), "MACFORMER_THREADS": "1", **{f"MACFORMER_{k.upper()}": str(v) for k, v in env.items()}}
    command = [sys.executable, "-m", "macformer", "serve", "--port", str(port), "--log-level", "warning"]
    return _start(command, settings, port)


def _small_scene(folder: Path, index: int) -> dict:
    """The focal agent of an NGSIM scene with its two nearest neighbours and the lanes within 40 m."""
    doc = scenario_to_dict(read_scenario(folder))
    step = doc["num_observed"] - 1
    last = {t["id"]: (t["x"][-1], t["y"][-1]) for t in doc["tracks"] if t["timesteps"][-1] >= step - 5}
    focal = np.array(last[doc["focal_track_id"]])
    nearest = sorted(last, key=lambda i: np.hypot(*(np.array(last[i]) - focal)))[:3]
    lanes = [lane for lane in doc["lanes"] if np.min(np.hypot(*(np.array(lane["centerline"])[:, :2] - focal).T)) < 40]
    keep = {lane["id"] for lane in lanes}
    lanes = [dict(lane, predecessors=[p for p in lane["predecessors"] if p in keep], successors=[s for s in lane["successors"] if s in keep],
                  left_neighbor_id=lane["left_neighbor_id"] if lane["left_neighbor_id"] in keep else None,
                  right_neighbor_id=lane["right_neighbor_id"] if lane["right_neighbor_id"] in keep else None) for lane in lanes]
    tracks = [t for t in doc["tracks"] if t["id"] in nearest]
    return {**doc, "scenario_id": f"template-{index}", "tracks": tracks, "lanes": lanes}


@pytest.fixture(scope="module")
def templates(tiny_predictor):
    """Small scenes and the answer the runtime gives each of them alone."""
    from macformer.data.json_format import parse_scenario

    scenes = [_small_scene(folder, i) for i, folder in enumerate(sorted(NGSIM_VAL.iterdir())[:TEMPLATES])]
    expected = [tiny_predictor.predict(parse_scenario(scene)).predictions for scene in scenes]
    return scenes, expected


async def _burst(port: int, bodies: list[dict], concurrency: int) -> list[httpx.Response]:
    limit = asyncio.Semaphore(concurrency)
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=120) as client:
        async def one(body):
            async with limit:
                return await client.post("/v1/predict", json=body)

        return await asyncio.gather(*(one(body) for body in bodies))


def _metric(text: str, name: str) -> float:
    return sum(float(v) for v in re.findall(rf"^{name}(?:{{[^}}]*}})? ([0-9.e+-]+)$", text, flags=re.M))


def test_a_burst_of_concurrent_requests_is_batched_and_each_gets_its_own_answer(tiny_onnx, templates):
    scenes, expected = templates
    port = _free_port()
    server = _serve(tiny_onnx, port, max_batch_wait_ms=20, max_queue=256)
    try:
        bodies = [{"scenario": {**scenes[k % TEMPLATES], "scenario_id": f"request-{k}"}} for k in range(200)]
        responses = asyncio.run(_burst(port, bodies, concurrency=16))
        metrics = httpx.get(f"http://127.0.0.1:{port}/metrics").text
    finally:
        _stop(server)
    assert [r.status_code for r in responses] == [200] * 200, {r.status_code for r in responses}
    shared = 0
    for k, response in enumerate(responses):
        body = response.json()
        assert body["scenario_id"] == f"request-{k}"
        answer = expected[k % TEMPLATES]
        assert [p["track_id"] for p in body["predictions"]] == list(answer)
        for entry in body["predictions"]:
            np.testing.assert_allclose(entry["trajectories"], answer[entry["track_id"]].trajectories, atol=5e-3)
            np.testing.assert_allclose(entry["probabilities"], answer[entry["track_id"]].probabilities, atol=1e-4)
        shared += body["shared_calls"]
    calls = _metric(metrics, "macformer_graph_calls_total")
    requests_per_call = _metric(metrics, "macformer_batch_requests_sum") / _metric(metrics, "macformer_batch_requests_count")
    assert shared > 100 and calls < 150 and requests_per_call > 1.5, (shared, calls, requests_per_call)


def test_overload_gets_503_with_retry_after_not_a_hang(tiny_onnx, templates):
    scenes, _ = templates
    port = _free_port()
    server = _serve(tiny_onnx, port, max_queue=2, batching="false")
    try:
        started = time.time()
        responses = asyncio.run(_burst(port, [{"scenario": scenes[k % TEMPLATES]} for k in range(40)], concurrency=40))
        elapsed = time.time() - started
        assert httpx.get(f"http://127.0.0.1:{port}/v2/health/ready").status_code == 200
    finally:
        _stop(server)
    statuses = [r.status_code for r in responses]
    assert set(statuses) == {200, 503} and statuses.count(503) >= 10, statuses
    refused = next(r for r in responses if r.status_code == 503)
    assert refused.headers["retry-after"] == "1" and "busy" in refused.json()["error"]
    assert elapsed < 60


@pytest.mark.skipif(os.environ.get("MACFORMER_SKIP_INSTALL_TEST") == "1", reason="MACFORMER_SKIP_INSTALL_TEST=1")
def test_the_dockerfile_install_serves_the_bundled_model_without_torch(tmp_path, av2_scenario):
    """What the Dockerfile does (`pip install .[serve]`, then `macformer serve`), in a fresh virtualenv."""
    dockerfile = (REPO / "Dockerfile").read_text()
    assert "pip install --no-cache-dir '.[serve]'" in dockerfile and 'CMD ["macformer", "serve", "--host", "0.0.0.0"]' in dockerfile
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    subprocess.run(pip + [f"{REPO}[serve]"], check=True, cwd=tmp_path)
    python = str(venv / "bin" / "python")
    assert subprocess.run([python, "-c", "import torch"], capture_output=True).returncode != 0, "the serve install must not bring torch"
    port = _free_port()
    server = _start([str(venv / "bin" / "macformer"), "serve", "--port", str(port), "--log-level", "warning"], {}, port)
    try:
        model = httpx.get(f"http://127.0.0.1:{port}/v1/model").json()
        response = httpx.post(f"http://127.0.0.1:{port}/v1/predict", json={"scenario": scenario_to_dict(av2_scenario)}, timeout=120)
    finally:
        _stop(server)
    assert model["name"] == "macformer-s-av1"
    assert response.status_code == 200, response.text
    assert {p["track_id"] for p in response.json()["predictions"]} >= {av2_scenario.focal_track_id}
