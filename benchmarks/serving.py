"""Serving benchmark: end-to-end HTTP latency against the raw runtime, and throughput with and without batching.

    python -m macformer.benchmarks.serving [--model M.onnx] [--requests 12] [--concurrency 1 4 16] [--threads 2]

Every request is a small real scene (an NGSIM Lankershim validation scenario cut to its
focal agent, the two nearest neighbours and the lanes within 40 m), the case dynamic
batching is for. In one run: the runtime's own latency on those scenes (in-process
`Predictor.predict`), then `macformer serve` in a uvicorn process, with batching on and
off, at each concurrency. Writes benchmarks/results/serving.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from macformer import shared_data_dir
from macformer.benchmarks.reports import RESULTS_DIR, environment
from macformer.data import read_scenario, scenario_to_dict
from macformer.data.json_format import parse_scenario
from macformer.runtime.predictor import Predictor, bundled_model
from macformer.runtime.timing import summarize


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(command: list[str], env: dict[str, str], port: int, timeout_s: float = 120.0) -> subprocess.Popen:
    """Start a server process and wait until /v2/health/ready answers 200."""
    import httpx

    process = subprocess.Popen(command, env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the server exited ({process.returncode}): {process.stdout.read()}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=1).status_code == 200:
                return process
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    process.kill()
    raise RuntimeError(f"the server was not ready within {timeout_s} s: {process.stdout.read()}")


def serve(model: Path, port: int, **settings) -> subprocess.Popen:
    """`macformer serve` on 127.0.0.1:port; settings become MACFORMER_* variables."""
    env = {"MACFORMER_MODEL": str(model), **{f"MACFORMER_{k.upper()}": str(v) for k, v in settings.items()}}
    return start_server([sys.executable, "-m", "macformer", "serve", "--port", str(port), "--log-level", "warning"], env, port)


def stop(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()


def small_scene(folder: Path, name: str) -> dict:
    """A scenario's focal agent with its two nearest neighbours and the lanes within 40 m, as JSON."""
    doc = scenario_to_dict(read_scenario(folder))
    step = doc["num_observed"] - 1
    last = {t["id"]: np.array([t["x"][-1], t["y"][-1]]) for t in doc["tracks"] if t["timesteps"][-1] >= step - 5}
    focal = last[doc["focal_track_id"]]
    nearest = set(sorted(last, key=lambda i: np.hypot(*(last[i] - focal)))[:3])
    lanes = [lane for lane in doc["lanes"] if np.hypot(*(np.array(lane["centerline"])[:, :2] - focal).T).min() < 40]
    keep = {lane["id"] for lane in lanes}
    lanes = [
        dict(
            lane,
            predecessors=[p for p in lane["predecessors"] if p in keep],
            successors=[s for s in lane["successors"] if s in keep],
            left_neighbor_id=lane["left_neighbor_id"] if lane["left_neighbor_id"] in keep else None,
            right_neighbor_id=lane["right_neighbor_id"] if lane["right_neighbor_id"] in keep else None,
        )
        for lane in lanes
    ]
    return {**doc, "scenario_id": name, "tracks": [t for t in doc["tracks"] if t["id"] in nearest], "lanes": lanes}


def small_scenes(count: int) -> list[dict]:
    folders = sorted(p for p in (shared_data_dir() / "ngsim" / "val").iterdir() if p.is_dir())[:count]
    return [small_scene(folder, f"scene-{i}") for i, folder in enumerate(folders)]


async def burst(
    port: int, bodies: list[dict], concurrency: int, token: str | None = None, path: str = "/v1/predict"
) -> tuple[list, list[float], float]:
    """POST every body to `path`, `concurrency` at a time: (responses, latencies in s, wall time in s)."""
    import httpx

    limit = asyncio.Semaphore(concurrency)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=600, headers=headers) as client:

        async def one(body):
            async with limit:
                started = time.perf_counter()
                response = await client.post(path, json=body)
                return response, time.perf_counter() - started

        started = time.perf_counter()
        results = await asyncio.gather(*(one(body) for body in bodies))
        wall = time.perf_counter() - started
    return [r for r, _ in results], [t for _, t in results], wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="default: the bundled model")
    parser.add_argument("--requests", type=int, default=12, help="requests per setting (at least 2x the concurrency)")
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="onnxruntime threads, in both measurements")
    parser.add_argument("--batch-wait-ms", type=float, default=5.0)
    parser.add_argument("--json", default=str(RESULTS_DIR / "serving.json"))
    args = parser.parse_args()
    model = Path(args.model) if args.model else bundled_model()
    scenes = small_scenes(8)

    predictor = Predictor(model, threads=args.threads, warmup=2)
    runtime_seconds = []
    for i in range(args.requests):
        started = time.perf_counter()
        predictor.predict(parse_scenario(scenes[i % len(scenes)]))
        runtime_seconds.append(time.perf_counter() - started)
    del predictor
    report = {"runtime_predict": summarize(runtime_seconds), "http": {}}

    for batching in (False, True):
        port = free_port()
        server = serve(
            model,
            port,
            threads=args.threads,
            batching=str(batching).lower(),
            max_batch_wait_ms=args.batch_wait_ms,
            max_queue=1024,
            request_timeout_s=3600,
        )  # a benchmark measures queueing, it does not time out
        try:
            for concurrency in args.concurrency:
                count = max(args.requests, 2 * concurrency)
                bodies = [{"scenario": scenes[k % len(scenes)]} for k in range(count)]
                responses, latencies, wall = asyncio.run(burst(port, bodies, concurrency))
                failed = [r.status_code for r in responses if r.status_code != 200]
                if failed:
                    raise RuntimeError(f"{len(failed)} requests failed: {sorted(set(failed))}")
                shared = sum(r.json()["shared_calls"] > 0 for r in responses)
                key = f"{'batching' if batching else 'no_batching'}/concurrency_{concurrency}"
                report["http"][key] = {
                    **summarize(latencies),
                    "requests_per_s": count / wall,
                    "requests_sharing_a_call": shared / count,
                }
                print(key, json.dumps(report["http"][key]), file=sys.stderr)
        finally:
            stop(server)

    runtime_p50 = report["runtime_predict"]["p50_ms"]
    single = report["http"][f"no_batching/concurrency_{args.concurrency[0]}"]
    report["overhead_ratio_p50"] = single["p50_ms"] / runtime_p50
    report["overhead_ratio_p99"] = single["p99_ms"] / report["runtime_predict"]["p99_ms"]
    top = max(args.concurrency)
    report["batching_throughput_gain"] = (
        report["http"][f"batching/concurrency_{top}"]["requests_per_s"]
        / report["http"][f"no_batching/concurrency_{top}"]["requests_per_s"]
    )
    report |= {
        "model": model.name,
        "threads": args.threads,
        "scene": "NGSIM Lankershim val: focal + 2 nearest agents, lanes within 40 m",
        **environment("macformer.benchmarks.serving"),
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: v for k, v in report.items() if k != "http"}, indent=2))


if __name__ == "__main__":
    main()
