"""The service as users run it: `macformer serve` in a real uvicorn process on 127.0.0.1.

A bounded burst of concurrent requests must each get their own correct answer, share graph
calls (dynamic batching, seen in /metrics), and an overloaded server must answer 503 with
Retry-After rather than hang. The last test installs the service the way the Dockerfile
does (a fresh virtualenv, the serve extra only, no torch) and starts it.
"""

import asyncio
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
pytest.importorskip("uvicorn")

from macformer.benchmarks.service_load import metric  # noqa: E402
from macformer.benchmarks.serving import burst, free_port, serve, small_scenes, start_server, stop  # noqa: E402
from macformer.data import scenario_to_dict  # noqa: E402
from macformer.data.json_format import parse_scenario  # noqa: E402

from conftest import REPO  # noqa: E402

TEMPLATES = 8


def _serve(model: Path, port: int, **settings) -> subprocess.Popen:
    return serve(model, port, threads=1, **settings)


@pytest.fixture(scope="module")
def templates(tiny_predictor):
    """Small scenes and the answer the runtime gives each of them alone."""
    scenes = small_scenes(TEMPLATES)
    expected = [tiny_predictor.predict(parse_scenario(scene)).predictions for scene in scenes]
    return scenes, expected


def _burst(port: int, bodies: list[dict], concurrency: int, path: str = "/v1/predict") -> list:
    return asyncio.run(burst(port, bodies, concurrency, path=path))[0]


def _packed(scene: dict) -> dict:
    """The graph inputs of a scene's first call, as an OIP v2 client would send them."""
    from macformer.data import AV1, cut_window
    from macformer.runtime.packing import pack_batches

    return pack_batches(cut_window(parse_scenario(scene), AV1))[0].graph_inputs()


def test_a_burst_of_concurrent_requests_is_batched_and_each_gets_its_own_answer(tiny_onnx, templates):
    scenes, expected = templates
    port = free_port()
    server = _serve(tiny_onnx, port, batching="true", max_batch_wait_ms=20, max_queue=256)
    try:
        bodies = [{"scenario": {**scenes[k % TEMPLATES], "scenario_id": f"request-{k}"}} for k in range(200)]
        responses = _burst(port, bodies, concurrency=16)
        metrics = httpx.get(f"http://127.0.0.1:{port}/metrics").text
    finally:
        stop(server)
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
    calls = metric(metrics, "macformer_graph_calls_total")
    requests_per_call = metric(metrics, "macformer_batch_requests_sum") / metric(metrics, "macformer_batch_requests_count")
    assert shared > 100 and calls < 150 and requests_per_call > 1.5, (shared, calls, requests_per_call)


def test_overload_gets_503_with_retry_after_not_a_hang(tiny_onnx, templates):
    scenes, _ = templates
    port = free_port()
    server = _serve(tiny_onnx, port, max_queue=2, batching="false")
    try:
        started = time.time()
        responses = _burst(port, [{"scenario": scenes[k % TEMPLATES]} for k in range(40)], concurrency=40)
        elapsed = time.time() - started
        # OIP v2 infer takes the same bounded queue (it used to run every request at once)
        tensors = [
            {"name": k, "shape": list(v.shape), "datatype": "BOOL" if v.dtype == bool else "FP32", "data": v.ravel().tolist()}
            for k, v in _packed(scenes[0]).items()
        ]
        raw = _burst(port, [{"inputs": tensors}] * 40, concurrency=40, path="/v2/models/macformer-tiny/infer")
        assert httpx.get(f"http://127.0.0.1:{port}/v2/health/ready").status_code == 200
    finally:
        stop(server)
    for answers, at_least in ((responses, 10), (raw, 1)):
        statuses = [r.status_code for r in answers]
        assert set(statuses) == {200, 503} and statuses.count(503) >= at_least, statuses
        refused = next(r for r in answers if r.status_code == 503)
        assert int(refused.headers["retry-after"]) >= 1 and "busy" in refused.json()["error"]
    assert elapsed < 60


@pytest.mark.skipif(os.environ.get("MACFORMER_SKIP_INSTALL_TEST") == "1", reason="MACFORMER_SKIP_INSTALL_TEST=1")
def test_a_client_that_hangs_up_costs_no_graph_call():
    """Through uvicorn and every middleware: while the bundled model works on one dense scene,
    three clients send theirs and hang up. Their requests are dropped (counted as disconnected)
    and none of their graph calls runs."""
    from macformer.benchmarks.service_load import DENSE, hang_up
    from macformer.data import read_scenario
    from macformer.runtime.predictor import bundled_model

    body = json.dumps({"scenario": scenario_to_dict(read_scenario(DENSE))}).encode()
    port = free_port()
    server = _serve(bundled_model(), port)
    try:

        async def run():
            async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=120) as client:
                busy = asyncio.create_task(client.post("/v1/predict", content=body, headers={"Content-Type": "application/json"}))
                await asyncio.sleep(0.3)  # its first graph call is running
                await asyncio.gather(*(hang_up(port, body, 0.2) for _ in range(3)))
                assert (await busy).status_code == 200
                await asyncio.sleep(0.5)
                return (await client.get("/metrics")).text

        text = asyncio.run(run())
    finally:
        stop(server)
    assert metric(text, "macformer_rejected_total", 'reason="disconnected"') == 3
    calls_per_request = 2  # the dense scene's scored agents need two 32-agent calls
    assert metric(text, "macformer_graph_calls_total") == calls_per_request  # the busy request's own, nothing more


def test_the_load_and_fault_benchmark_loses_no_accepted_request(tiny_onnx):
    """The service_load benchmark's phases on the tiny model: whatever the overload, the hang-ups
    and SIGTERM, every request the server accepted got an answer, and the server exited cleanly."""
    from macformer.benchmarks import service_load
    from macformer.data import AV1, cut_window, read_scenario, scenario_to_dict
    from macformer.runtime.packing import pack_batches

    scenario = read_scenario(service_load.DENSE)
    dense = {"scenario": scenario_to_dict(scenario)}
    inputs = pack_batches(cut_window(scenario, AV1))[0].graph_inputs()
    burst = asyncio.run(service_load.burst_phase(tiny_onnx, 1, dense, 1))
    assert sum(burst["answers"].values()) == burst["requests"] and set(burst["answers"]) <= {
        "predict 200",
        "predict 503",
        "predict 504",
    }
    disconnect = asyncio.run(service_load.disconnect_phase(tiny_onnx, 1, dense, 1))
    assert disconnect["after"]["answers"] == {"predict after 200": 1}
    assert disconnect["graph_calls_run_for_them"] <= disconnect["graph_calls_they_would_have_run"]
    assert disconnect["dropped_as_disconnected"] <= disconnect["clients_that_hung_up"]
    flood = asyncio.run(service_load.oip_flood_phase(tiny_onnx, 1, inputs, small_scenes(2), 1))
    assert flood["answers"].get("oip 200", 0) > 0 and flood["answers"].get("predict 200", 0) > 0
    assert flood["health_ready_during_flood"]["runs"] > 0 and 0 <= flood["admitted_504_share"] <= 1
    unauthenticated = asyncio.run(service_load.unauthenticated_phase(tiny_onnx, 1, 1))
    assert unauthenticated["answers"] == {"401": unauthenticated["connections"]}
    sigterm = asyncio.run(service_load.sigterm_phase(tiny_onnx, 1, dense, 1))
    assert sigterm["exit_code"] in (0, -15)  # uvicorn re-raises SIGTERM once its graceful shutdown is done
    answered = sigterm["answers"].get("predict 200", 0) + sigterm["answers"].get("predict 503", 0)
    assert answered + sigterm["not_accepted"] == sigterm["requests_in_flight"] + 2
    for outcomes in (burst, disconnect["idle"], disconnect["after"], flood, sigterm):
        assert outcomes["accepted_not_answered"] == 0


def test_the_dockerfile_install_serves_the_bundled_model_without_torch(tmp_path, av2_scenario):
    """What the Dockerfile does, in a fresh virtualenv: the pinned dependency layer, then the code of the build
    context without dependencies, `pip check`, and `macformer serve` configured by MACFORMER_* variables only."""
    dockerfile = (REPO / "Dockerfile").read_text()
    steps = [
        "RUN pip install --no-cache-dir -r requirements/serve.txt",
        "COPY macformer macformer",
        "RUN pip install --no-cache-dir --no-deps . && pip check",
    ]
    assert [dockerfile.index(step) for step in steps] == sorted(dockerfile.index(step) for step in steps), (
        "dependencies before code"
    )
    assert "MACFORMER_HOST=0.0.0.0" in dockerfile and 'CMD ["macformer", "serve"]' in dockerfile  # the host stays a setting
    assert "${MACFORMER_PORT:-8000}" in dockerfile.split("HEALTHCHECK")[1]  # the health check follows the port
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = str(venv / "bin" / "python")
    pip = [python, "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    subprocess.run(pip + ["-r", str(REPO / "requirements" / "serve.txt")], check=True, cwd=tmp_path)
    context = tmp_path / "context"  # what the image is built from (and setuptools' build/ stays out of the checkout)
    for name in _docker_context(REPO):
        (context / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, context / name)
    subprocess.run(pip + ["--no-deps", str(context)], check=True, cwd=tmp_path)
    check = subprocess.run([python, "-m", "pip", "check"], capture_output=True, text=True)
    assert check.returncode == 0, f"requirements/serve.txt misses a dependency: {check.stdout}"
    assert subprocess.run([python, "-c", "import torch"], capture_output=True).returncode != 0, (
        "the serve install must not bring torch"
    )
    port = free_port()
    server = start_server(
        [str(venv / "bin" / "macformer"), "serve", "--log-level", "warning"],
        {"MACFORMER_HOST": "127.0.0.1", "MACFORMER_PORT": str(port)},
        port,
    )
    try:
        model = httpx.get(f"http://127.0.0.1:{port}/v1/model").json()
        response = httpx.post(
            f"http://127.0.0.1:{port}/v1/predict", json={"scenario": scenario_to_dict(av2_scenario)}, timeout=120
        )
    finally:
        stop(server)
    assert model["name"] == "macformer-s-av1"
    assert response.status_code == 200, response.text
    assert {p["track_id"] for p in response.json()["predictions"]} >= {av2_scenario.focal_track_id}


def test_the_docker_image_builds_where_a_daemon_runs():
    """Build the image and run its health check, where a Docker daemon runs and the base image can be had."""
    docker = shutil.which("docker")
    if not docker or subprocess.run([docker, "info"], capture_output=True, timeout=30).returncode != 0:
        pytest.skip("no Docker daemon here: the image build is not run (the install test above follows the Dockerfile)")
    base = re.search(r"^FROM (\S+)", (REPO / "Dockerfile").read_text(), re.M).group(1)
    if subprocess.run([docker, "image", "inspect", base], capture_output=True).returncode != 0:
        pulled = subprocess.run([docker, "pull", base], capture_output=True, text=True, timeout=300)
        if pulled.returncode != 0:
            pytest.skip(f"the base image {base} cannot be pulled here: {pulled.stderr.strip().splitlines()[-1][:200]}")
    build = subprocess.run([docker, "build", "-t", "macformer-test", str(REPO)], capture_output=True, text=True, timeout=1800)
    assert build.returncode == 0, build.stderr[-3000:]
    container = subprocess.run(
        [docker, "run", "-d", "--rm", "macformer-test"], capture_output=True, text=True, check=True
    ).stdout.strip()
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            health = subprocess.run(
                [docker, "inspect", "-f", "{{.State.Health.Status}}", container], capture_output=True, text=True
            ).stdout.strip()
            if health in ("healthy", "unhealthy"):
                break
            time.sleep(2)
        assert health == "healthy", health
    finally:
        subprocess.run([docker, "rm", "-f", container], capture_output=True)


def _docker_context(root) -> list[str]:
    """The files Docker sends as the build context under `root`'s .dockerignore: its patterns in order, the last
        that matches a path deciding (`!` lets a path back in), `*` within one folder, `**` across folders (Docker's
    rules, as its documentation gives them)."""

    def pattern(line: str) -> re.Pattern:
        parts = re.split(r"(\*\*/|\*\*|\*|\?)", line.strip("/"))
        wildcards = {"**/": "(.*/)?", "**": ".*", "*": "[^/]*", "?": "[^/]"}  # **/ is zero or more folders
        text = "".join(wildcards.get(part, re.escape(part)) for part in parts)
        return re.compile(text + "(/.*)?")  # a folder's pattern covers what is inside it

    rules = [
        (line.startswith("!"), pattern(line.lstrip("!")))
        for line in (root / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    context = []
    for path in sorted(p for p in root.rglob("*") if p.is_file() and ".git" not in p.parts and ".venv" not in p.parts):
        name, kept = path.relative_to(root).as_posix(), True
        for keep, rule in rules:
            if rule.fullmatch(name):
                kept = keep
        if kept:
            context.append(name)
    return context


def test_the_docker_build_context_holds_the_package_and_the_onnx_model_only():
    context = _docker_context(REPO)
    assert "runtime/models/macformer-s-av1.onnx" in context and "server/app.py" in context
    assert not [name for name in context if name.endswith(".pt")], "checkpoints in the image"
    assert not [name for name in context if name.startswith(("benchmarks/results/", "tests/", "docs/", "examples/"))]
    tracked_code = subprocess.run(["git", "ls-files", "*.py"], cwd=REPO, capture_output=True, text=True, check=True)
    package = [n for n in tracked_code.stdout.split() if not n.startswith(("tests/", "examples/")) and (REPO / n).exists()]
    assert set(package) <= set(context), "the image lacks package code"


def _raw_request(port: int, head: bytes, body_part: bytes, wait_s: float) -> bytes:
    """Send a request's head and part of its body on a raw connection, then read what comes back within wait_s."""
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=wait_s) as connection:
        connection.sendall(head + body_part)
        answer = b""
        try:
            while chunk := connection.recv(65536):
                answer += chunk
        except TimeoutError:
            pass
    return answer


def test_no_body_is_read_before_the_token_and_a_stalled_body_gets_408(tiny_onnx):
    """Without a token, a chunked body still arriving gets its 401 at once, unread; with the token, a body that
    stops arriving gets 408 after MACFORMER_BODY_TIMEOUT_S, and the server keeps serving."""
    port = free_port()
    server = _serve(tiny_onnx, port, token="secret", body_timeout_s=1)
    try:
        head = b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\nContent-Type: application/json\r\n\r\n"
        started = time.time()
        answer = _raw_request(port, head, b"400\r\n" + b" " * 1024 + b"\r\n", wait_s=3)
        assert answer.startswith(b"HTTP/1.1 401") and time.time() - started < 2.9, answer[:200]
        authorised = head.replace(b"Host: x\r\n", b"Host: x\r\nAuthorization: Bearer secret\r\n")
        started = time.time()
        piece = b'{"scenario": {}}'  # 16 bytes: one chunk, and then nothing more
        answer = _raw_request(port, authorised, b"10\r\n" + piece + b"\r\n", wait_s=5)
        assert answer.startswith(b"HTTP/1.1 408") and b"MACFORMER_BODY_TIMEOUT_S" in answer, answer[:300]
        assert 0.9 < time.time() - started < 4.9
        assert httpx.get(f"http://127.0.0.1:{port}/v2/health/ready").status_code == 200
    finally:
        stop(server)


def test_shutdown_answers_queued_requests_503_once_its_grace_runs_out():
    """SIGTERM with a queue of dense scenes and MACFORMER_SHUTDOWN_TIMEOUT_S=1: every request gets an answer,
    the work past the grace a 503 with Retry-After, and the server exits long before the request timeout."""
    from macformer.benchmarks.service_load import DENSE
    from macformer.data import read_scenario
    from macformer.runtime.predictor import bundled_model

    body = {"scenario": scenario_to_dict(read_scenario(DENSE))}
    port = free_port()
    server = _serve(bundled_model(), port, shutdown_timeout_s=1, max_queue=64, request_timeout_s=120)

    async def run():
        sending = asyncio.create_task(burst(port, [body] * 6, concurrency=6))
        await asyncio.sleep(1.5)  # the first call runs, the others wait in the queue
        server.terminate()
        stopped = time.time()
        responses = (await sending)[0]
        return responses, stopped

    try:
        responses, stopped = asyncio.run(run())
        server.wait(timeout=60)
        exited_after_s = time.time() - stopped
    finally:
        stop(server)
    statuses = [r.status_code for r in responses]
    assert 503 in statuses and set(statuses) <= {200, 503}, statuses
    refused = next(r for r in responses if r.status_code == 503)
    assert refused.headers["retry-after"] == "1" and "shutting down" in refused.json()["error"]
    assert exited_after_s < 30, exited_after_s


@pytest.mark.parametrize("websocket", [False, True])
def test_replay_streams_a_scenario_to_a_running_service(tiny_onnx, websocket):
    """`macformer replay` against `macformer serve`: a frame per observed step over HTTP or the WebSocket, the
    latency percentiles, and minFDE against the recorded future (the NGSIM window has one)."""
    from macformer.benchmarks.service_load import DENSE

    port = free_port()
    server = _serve(tiny_onnx, port, token="secret")
    try:
        command = [sys.executable, "-m", "macformer", "replay", str(DENSE), "--url", f"http://127.0.0.1:{port}", "--rate", "0"]
        result = subprocess.run(
            command + (["--ws"] if websocket else []),
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "MACFORMER_TOKEN": "secret"},
        )
        refused = subprocess.run(command + ["--token", "wrong"], capture_output=True, text=True, timeout=120)
    finally:
        stop(server)
    assert result.returncode == 0, result.stderr
    assert re.search(r"^20 frames: latency p50 [0-9.]+ ms, p99 [0-9.]+ ms$", result.stdout, re.M), result.stdout
    assert re.search(r"^minFDE at the last frame against the recorded future: [0-9.]+ m over \d+ agents$", result.stdout, re.M)
    assert refused.returncode == 2 and "401" in refused.stderr


def test_the_streams_benchmark_runs_streams_and_requests_side_by_side(tiny_onnx):
    from macformer.benchmarks import SCENES
    from macformer.benchmarks.streams import eight_agent_scene, run_requests, run_streams

    scenario = eight_agent_scene(SCENES["ngsim-dense"])
    assert scenario.tracks.num_tracks == 8 and scenario.tracks.valid[:, scenario.num_observed - 1].all()
    port = free_port()
    server = _serve(tiny_onnx, port)
    try:
        streamed = asyncio.run(run_streams(port, scenario, 2, 0.5))
        requested = asyncio.run(run_requests(port, scenario, 2, 0.5))
    finally:
        stop(server)
    assert len(streamed) == len(requested) == 10 and min(streamed + requested) > 0


def test_the_python_stream_example_of_the_docs_runs(tiny_onnx):
    block = re.search(
        r"```python\n(from macformer.client import StreamClient.*?)```", (REPO / "docs" / "server.md").read_text(), re.S
    )
    port = free_port()
    server = _serve(tiny_onnx, port)
    try:
        code = block.group(1).replace("http://127.0.0.1:8000", f"http://127.0.0.1:{port}")
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    finally:
        stop(server)
    assert result.returncode == 0, result.stderr
    assert len(json.loads(result.stdout.replace("'", '"'))) == 6  # the six modes' probabilities
