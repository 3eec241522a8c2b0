"""How many concurrent 10 Hz streams the service sustains at p99 <= 100 ms, against the same load sent as
full /v1/predict requests.

    python -m macformer.benchmarks.streams [--model M.onnx] [--threads 2] [--streams 1 2 3 4 6 8] [--seconds 5]

Each stream is an 8-agent scene (the focal agent of a dense NGSIM Lankershim window and its 7 nearest
neighbours, the lanes within 50 m), one target (the focal agent). A stream first sends its 20 history frames
without asking for a prediction, then one frame every 100 ms for --seconds, each predicted. The comparison
sends, on the same schedule, the whole 2 s history as one /v1/predict request. A frame that comes back late
delays the next one: the load is what a client at 10 Hz can send. Writes benchmarks/results/streams.json and
streams.png.
"""

from __future__ import annotations

import argparse
import asyncio
import time
from pathlib import Path

import numpy as np

from macformer.benchmarks import SCENES
from macformer.benchmarks.reports import RESULTS_DIR, environment, write_report
from macformer.benchmarks.serving import free_port, serve, stop
from macformer.data import read_scenario, scenario_to_dict
from macformer.data.scenario import Scenario
from macformer.runtime.frames import scenario_frames
from macformer.runtime.predictor import bundled_model
from macformer.runtime.timing import summarize

PERIOD_S = 0.1
GOAL_P99_MS = 100.0


def eight_agent_scene(path: Path) -> Scenario:
    """The focal agent and its 7 nearest neighbours at the prediction time, with the lanes within 50 m."""
    from dataclasses import replace

    scenario = read_scenario(path)
    tracks, now = scenario.tracks, scenario.num_observed - 1
    focal = tracks.index(scenario.focal_track_id)
    present = np.flatnonzero(tracks.valid[:, now])
    distance = np.linalg.norm(tracks.position[present, now] - tracks.position[focal, now], axis=1)
    keep = sorted(present[np.argsort(distance)[:8]])
    subset = replace(
        tracks,
        ids=[tracks.ids[i] for i in keep],
        object_types=[tracks.object_types[i] for i in keep],
        categories=tracks.categories[keep],
        position=tracks.position[keep],
        heading=tracks.heading[keep],
        velocity=tracks.velocity[keep],
        valid=tracks.valid[keep],
    )
    centre = tracks.position[focal, now]
    lanes = {
        k: lane
        for k, lane in scenario.lane_map.lanes.items()
        if np.linalg.norm(lane.centerline[:, :2] - centre, axis=1).min() < 50
    }
    lanes = {
        k: replace(lane, predecessors=(), successors=(), left_neighbor_id=None, right_neighbor_id=None)
        for k, lane in lanes.items()
    }
    return replace(
        scenario, tracks=subset, lane_map=replace(scenario.lane_map, lanes=lanes, drivable_areas=[], pedestrian_crossings=[])
    )


async def _paced(count: int, one) -> list[float]:
    """Call `one(k)` for k < count every PERIOD_S (later when the previous answer is late): each call's seconds."""
    seconds, start = [], time.perf_counter()
    for k in range(count):
        await asyncio.sleep(max(0.0, start + k * PERIOD_S - time.perf_counter()))
        sent = time.perf_counter()
        await one(k)
        seconds.append(time.perf_counter() - sent)
    return seconds


async def run_streams(port: int, scenario: Scenario, streams: int, seconds: float) -> list[float]:
    import httpx

    doc = scenario_to_dict(scenario)
    frames = scenario_frames(scenario, range(scenario.num_timesteps))
    history, live = frames[: scenario.num_observed], frames[scenario.num_observed :]
    count = min(len(live), int(seconds / PERIOD_S))
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:

        async def one_stream() -> list[float]:
            created = await client.post("/v1/streams", json={"map": {"lanes": doc["lanes"]}, "targets": "named"})
            stream = f"/v1/streams/{created.json()['stream_id']}"
            for frame in history:
                await client.post(f"{stream}/frames", json={**frame, "predict": False})

            async def one(k):
                response = await client.post(f"{stream}/frames", json={**live[k], "targets": [scenario.focal_track_id]})
                assert response.status_code == 200, response.text

            try:
                return await _paced(count, one)
            finally:
                await client.delete(stream)

        return [s for stream in await asyncio.gather(*(one_stream() for _ in range(streams))) for s in stream]


async def run_requests(port: int, scenario: Scenario, clients: int, seconds: float) -> list[float]:
    import httpx

    body = {"scenario": scenario_to_dict(scenario), "targets": [scenario.focal_track_id]}
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:

        async def one(k):
            response = await client.post("/v1/predict", json=body)
            assert response.status_code == 200, response.text

        runs = await asyncio.gather(*(_paced(int(seconds / PERIOD_S), one) for _ in range(clients)))
    return [s for run in runs for s in run]


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4), constrained_layout=True)
    for kind, colour in (("streams", "C0"), ("predict_requests", "C1")):
        counts = [row["streams"] for row in report[kind]]
        for percentile, style in (("p50_ms", "--"), ("p99_ms", "-")):
            label = f"{kind.replace('_', ' ')} {percentile.split('_')[0]}"
            values = [row["latency"][percentile] for row in report[kind]]
            axis.plot(counts, values, style, color=colour, marker="o", label=label)
    axis.axhline(GOAL_P99_MS, color="grey", lw=0.8, ls=":", label="100 ms")
    axis.set_xlabel("concurrent 10 Hz clients (8 agents, 1 target each)")
    axis.set_ylabel("latency per frame [ms]")
    axis.set_yscale("log")
    axis.legend(fontsize=7)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="default: the bundled model")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime threads of the server")
    parser.add_argument("--streams", type=int, nargs="+", default=[1, 2, 3, 4, 6, 8])
    parser.add_argument("--seconds", type=float, default=3.0, help="predicted frames per stream: seconds at 10 Hz")
    parser.add_argument("--json", default=str(RESULTS_DIR / "streams.json"))
    args = parser.parse_args()
    model = Path(args.model) if args.model else bundled_model()
    scenario = eight_agent_scene(SCENES["ngsim-dense"])
    port = free_port()
    server = serve(model, port, threads=args.threads, max_streams=64, max_queue=256)
    report = {
        "model": model.name,
        "threads": args.threads,
        "seconds": args.seconds,
        "scene": SCENES["ngsim-dense"].name,
        "agents": scenario.tracks.num_tracks,
        **environment("macformer.benchmarks.streams"),
        "streams": [],
        "predict_requests": [],
    }
    try:
        asyncio.run(run_requests(port, scenario, 1, 1.0))  # warm-up
        for n in args.streams:
            for kind, run in (("streams", run_streams), ("predict_requests", run_requests)):
                latency = summarize(asyncio.run(run(port, scenario, n, args.seconds)))
                report[kind].append({"streams": n, "latency": latency})
                print(kind, n, f"p50 {latency['p50_ms']:.1f} ms, p99 {latency['p99_ms']:.1f} ms", flush=True)
    finally:
        stop(server)
    for kind in ("streams", "predict_requests"):
        within = [row["streams"] for row in report[kind] if row["latency"]["p99_ms"] <= GOAL_P99_MS]
        report[f"{kind}_sustained_at_p99_100ms"] = max(within, default=0)
    write_report(report, args.json, plot)


if __name__ == "__main__":
    main()
