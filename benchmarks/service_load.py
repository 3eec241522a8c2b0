"""Load and fault benchmark of the service: overload, disconnecting clients, an OIP flood, SIGTERM.

    python -m macformer.benchmarks.service_load [--model M.onnx] [--threads 2] [--scale 1]

All on loopback against `macformer serve` in its own process, bounded in count and time
(`--scale` multiplies the request counts). Each phase records the answers by status, p50/p99
of each kind of answer, the requests that were accepted and never answered (must be 0), and
the server's resident memory before and after:

- burst: 4x the queue bound of real dense scenes at once (every focal and scored agent of an
  NGSIM Lankershim scene), against a small queue and timeout; the excess must be refused at
  once with 503 + Retry-After, not hang.
- disconnect: clients that send a dense-scene request and hang up; their graph calls must not
  run (counted in /metrics), and the next request must not wait behind them.
- oip_flood: OIP v2 infers (the dense scene's packed call, binary tensors) beside small
  /v1/predict requests; both routes share one admission path. A probe asks /v2/health/ready every
  50 ms meanwhile: its p99 must stay below 100 ms (the event loop is never stalled).
- unauthenticated: chunked bodies sent without a token, still arriving: each must get its 401 at
  once, unread, and the server's memory must not grow with them.
- sigterm: SIGTERM while a burst is in flight; every accepted request must still be answered (a 503
  once the shutdown's grace is over counts as an answer).

Every phase also reports the share of admitted requests (those not refused with 503) that ended in 504.

Writes benchmarks/results/service_load.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import time
from collections import Counter
from pathlib import Path

import numpy as np

from macformer.benchmarks import SCENES
from macformer.benchmarks.reports import RESULTS_DIR, environment, write_report
from macformer.benchmarks.serving import free_port, serve, small_scenes, stop
from macformer.data import AV1, cut_window, read_scenario, scenario_to_dict
from macformer.runtime.packing import pack_batches
from macformer.runtime.predictor import bundled_model
from macformer.runtime.timing import summarize
from macformer.server.oip import HEADER_LENGTH

DENSE = SCENES["ngsim-dense"]


def rss_mib(pid: int) -> float:
    """Resident memory of a process (Linux /proc), in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def metric(text: str, name: str, label: str = "") -> float:
    """The sum of a Prometheus metric's samples (any labels) whose labels contain `label`."""
    return sum(
        float(value)
        for labels, value in re.findall(rf"^{name}(?:{{([^}}]*)}})? ([0-9.e+-]+)$", text, flags=re.M)
        if label in labels
    )


def oip_body(inputs: dict[str, np.ndarray]) -> tuple[bytes, dict[str, str]]:
    """An OIP v2 infer request with every input as binary tensor data."""
    tensors, chunks = [], []
    for name, value in inputs.items():
        raw = np.ascontiguousarray(value).tobytes()
        tensors.append(
            {
                "name": name,
                "shape": list(value.shape),
                "datatype": "BOOL" if value.dtype == bool else "FP32",
                "parameters": {"binary_data_size": len(raw)},
            }
        )
        chunks.append(raw)
    header = json.dumps({"inputs": tensors, "parameters": {"binary_data_output": True}}).encode()
    return header + b"".join(chunks), {HEADER_LENGTH: str(len(header)), "Content-Type": "application/octet-stream"}


class Outcomes:
    """What each request of a phase got: a status, or the transport error that took its answer."""

    def __init__(self):
        self.statuses: Counter[str] = Counter()
        self.seconds: dict[str, list[float]] = {}
        self.not_accepted = 0  # the connection was refused: the server had stopped listening
        self.lost = 0  # the request was sent and no answer came

    def record(self, kind: str, status: int, seconds: float) -> None:
        key = f"{kind} {status}"
        self.statuses[key] += 1
        self.seconds.setdefault(key, []).append(seconds)

    def report(self) -> dict:
        admitted = sum(n for key, n in self.statuses.items() if not key.endswith(" 503"))
        timed_out = sum(n for key, n in self.statuses.items() if key.endswith(" 504"))
        return {
            "answers": dict(sorted(self.statuses.items())),
            "admitted_504_share": timed_out / admitted if admitted else None,
            "not_accepted": self.not_accepted,
            "accepted_not_answered": self.lost,
            "latency": {key: summarize(values) for key, values in sorted(self.seconds.items())},
        }


async def send(client, outcomes: Outcomes, kind: str, path: str, **request) -> None:
    import httpx

    started = time.perf_counter()
    try:
        response = await client.post(path, **request)
    except httpx.ConnectError:
        outcomes.not_accepted += 1
        return
    except httpx.TransportError:
        outcomes.lost += 1
        return
    outcomes.record(kind, response.status_code, time.perf_counter() - started)


async def hang_up(port: int, body: bytes, after_s: float) -> None:
    """Send a whole predict request on a raw connection, then close it without reading the answer."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(
        b"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        + f"Content-Length: {len(body)}\r\n\r\n".encode()
        + body
    )
    await writer.drain()
    await asyncio.sleep(after_s)
    writer.close()
    await writer.wait_closed()


class Phase:
    """One phase against a fresh server: its settings, its memory before and after."""

    def __init__(self, model: Path, threads: int, **settings):
        self.port = free_port()
        self.server = serve(model, self.port, threads=threads, **settings)
        self.settings = settings

    def client(self, timeout_s: float = 120.0):
        import httpx

        return httpx.AsyncClient(
            base_url=f"http://127.0.0.1:{self.port}",
            timeout=timeout_s,
            limits=httpx.Limits(max_connections=256, max_keepalive_connections=0),
        )

    def metrics(self) -> str:
        import httpx

        return httpx.get(f"http://127.0.0.1:{self.port}/metrics", timeout=30).text

    def rss(self) -> float:
        return rss_mib(self.server.pid)


async def burst_phase(model: Path, threads: int, dense: dict, scale: int) -> dict:
    queue = 4
    phase = Phase(model, threads, max_queue=queue, request_timeout_s=20)
    try:
        outcomes, before = Outcomes(), phase.rss()
        async with phase.client() as client:
            await send(client, Outcomes(), "warm-up", "/v1/predict", json=dense)  # measures seconds per target
            started = time.perf_counter()
            await asyncio.gather(
                *(send(client, outcomes, "predict", "/v1/predict", json=dense) for _ in range(4 * queue * scale))
            )
            wall = time.perf_counter() - started
        text = phase.metrics()
        return {
            "settings": phase.settings,
            "requests": 4 * queue * scale,
            "wall_s": wall,
            **outcomes.report(),
            "refused": {
                reason: metric(text, "macformer_rejected_total", f'reason="{reason}"')
                for reason in ("queue_full", "backlog", "timeout")
            },
            "rss_mib_before": before,
            "rss_mib_after": phase.rss(),
        }
    finally:
        stop(phase.server)


async def disconnect_phase(model: Path, threads: int, dense: dict, scale: int) -> dict:
    phase = Phase(model, threads, max_queue=64, request_timeout_s=60)
    try:
        body = json.dumps(dense).encode()
        async with phase.client() as client:
            idle = Outcomes()
            for _ in range(3):
                await send(client, idle, "predict alone", "/v1/predict", json=dense)
            calls_before, before = metric(phase.metrics(), "macformer_graph_calls_total"), phase.rss()
            calls_per_request = calls_before / 3
            hung_up = 8 * scale
            await asyncio.gather(*(hang_up(phase.port, body, 0.2) for _ in range(hung_up)))
            await asyncio.sleep(1.0)  # each waiting request notices within 50 ms
            after = Outcomes()
            await send(client, after, "predict after", "/v1/predict", json=dense)
        text = phase.metrics()
        calls = metric(text, "macformer_graph_calls_total") - calls_before - calls_per_request  # less the request after
        return {
            "settings": phase.settings,
            "clients_that_hung_up": hung_up,
            "graph_calls_per_request": calls_per_request,
            "graph_calls_they_would_have_run": hung_up * calls_per_request,
            "graph_calls_run_for_them": calls,
            "dropped_as_disconnected": metric(text, "macformer_rejected_total", 'reason="disconnected"'),
            "idle": idle.report(),
            "after": after.report(),
            "after_vs_idle_p50": after.report()["latency"]["predict after 200"]["p50_ms"]
            / idle.report()["latency"]["predict alone 200"]["p50_ms"],
            "rss_mib_before": before,
            "rss_mib_after": phase.rss(),
        }
    finally:
        stop(phase.server)


async def oip_flood_phase(model: Path, threads: int, inputs: dict, small: list[dict], scale: int) -> dict:
    phase = Phase(model, threads, max_queue=16, request_timeout_s=20)
    try:
        body, headers = oip_body(inputs)
        name = model.stem
        outcomes, before = Outcomes(), phase.rss()
        async with phase.client() as client:
            await send(client, Outcomes(), "warm-up", f"/v2/models/{name}/infer", content=body, headers=headers)
            flood = [
                send(client, outcomes, "oip", f"/v2/models/{name}/infer", content=body, headers=headers)
                for _ in range(12 * scale)
            ]

            async def predicts():
                await asyncio.sleep(0.5)  # once the flood is queued
                await asyncio.gather(
                    *(send(client, outcomes, "predict", "/v1/predict", json={"scenario": s}) for s in small * scale)
                )

            started = time.perf_counter()
            probe = asyncio.create_task(health_probe(phase.port))
            await asyncio.gather(*flood, predicts())
            wall = time.perf_counter() - started
            probe.cancel()
            await asyncio.gather(probe, return_exceptions=True)
        return {
            "settings": phase.settings,
            "oip_requests": 12 * scale,
            "predict_requests": len(small) * scale,
            "wall_s": wall,
            "health_ready_during_flood": summarize(PROBED),
            **outcomes.report(),
            "rss_mib_before": before,
            "rss_mib_after": phase.rss(),
        }
    finally:
        stop(phase.server)


PROBED: list[float] = []  # seconds of each health probe of the running flood phase


async def health_probe(port: int, every_s: float = 0.05) -> None:
    """Ask /v2/health/ready every `every_s` on a connection of its own, recording each answer's seconds in PROBED."""
    import httpx

    PROBED.clear()
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
        while True:
            started = time.perf_counter()
            await client.get("/v2/health/ready")
            PROBED.append(time.perf_counter() - started)
            await asyncio.sleep(every_s)


async def unauthenticated_phase(model: Path, threads: int, scale: int) -> dict:
    """Chunked bodies without the token, each sending 1 MiB and then holding its connection open."""
    phase = Phase(model, threads, token="benchmark-token")
    connections, chunk = 20 * scale, b"x" * (1 << 20)
    head = b"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n\r\n"
    try:
        before, seconds, statuses, opened = phase.rss(), [], Counter(), []

        async def body(writer) -> None:  # 1 MiB and no end: the body is still arriving
            try:
                writer.write(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n")
                await writer.drain()
            except (BrokenPipeError, ConnectionResetError):
                pass  # the server answered and closed the connection without reading it: what is measured

        async def one() -> None:
            reader, writer = await asyncio.open_connection("127.0.0.1", phase.port)
            opened.append(writer)
            started = time.perf_counter()
            writer.write(head)
            await writer.drain()
            sending = asyncio.create_task(body(writer))  # while the answer is read, so a closed socket cannot lose it
            status = (await asyncio.wait_for(reader.readline(), 30)).split(b" ")[1].decode()
            await sending
            seconds.append(time.perf_counter() - started)
            statuses[status] += 1

        await asyncio.gather(*(one() for _ in range(connections)))
        during = phase.rss()
        for writer in opened:
            writer.close()
        return {
            "settings": {"token": "set"},
            "connections": connections,
            "bytes_sent_each": len(chunk),
            "answers": dict(statuses),
            "answer_latency": summarize(seconds),
            "rss_mib_before": before,
            "rss_mib_with_the_connections_open": during,
        }
    finally:
        stop(phase.server)


async def sigterm_phase(model: Path, threads: int, dense: dict, scale: int) -> dict:
    phase = Phase(model, threads, max_queue=64, request_timeout_s=120)
    outcomes = Outcomes()
    try:
        before = phase.rss()
        async with phase.client() as client:
            await send(client, Outcomes(), "warm-up", "/v1/predict", json=dense)
            requests = [
                asyncio.create_task(send(client, outcomes, "predict", "/v1/predict", json=dense)) for _ in range(6 * scale)
            ]
            await asyncio.sleep(1.0)  # all sent, one or two answered
            phase.server.send_signal(signal.SIGTERM)
            signalled = time.perf_counter()
            await asyncio.sleep(0.5)  # uvicorn has closed its listening socket: these must be refused, not lost
            late = [
                asyncio.create_task(send(client, outcomes, "predict sent after SIGTERM", "/v1/predict", json=dense))
                for _ in range(2)
            ]
            await asyncio.gather(*requests, *late)
        exit_code = await asyncio.to_thread(phase.server.wait, 300)
        return {
            "settings": phase.settings,
            "requests_in_flight": 6 * scale,
            "requests_after_sigterm": 2,
            **outcomes.report(),
            "exit_code": exit_code,
            "exit_code_note": "-15: uvicorn re-raises SIGTERM after its graceful shutdown",
            "exit_s_after_sigterm": time.perf_counter() - signalled,
            "rss_mib_before": before,
        }
    finally:
        stop(phase.server)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="default: the bundled model")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="onnxruntime threads of the server")
    parser.add_argument("--scale", type=int, default=1, help="multiplies every phase's request count")
    parser.add_argument("--json", default=str(RESULTS_DIR / "service_load.json"))
    args = parser.parse_args()
    model = Path(args.model) if args.model else bundled_model()
    dense_scenario = read_scenario(DENSE)
    dense = {"scenario": scenario_to_dict(dense_scenario)}
    inputs = pack_batches(cut_window(dense_scenario, AV1))[0].graph_inputs()
    small = small_scenes(4)
    report = {
        "model": model.name,
        "threads": args.threads,
        "scale": args.scale,
        "dense_scene": DENSE.name,
        **environment("macformer.benchmarks.service_load"),
        "phases": {},
    }
    for name, run in (
        ("burst", lambda: burst_phase(model, args.threads, dense, args.scale)),
        ("disconnect", lambda: disconnect_phase(model, args.threads, dense, args.scale)),
        ("oip_flood", lambda: oip_flood_phase(model, args.threads, inputs, small, args.scale)),
        ("unauthenticated", lambda: unauthenticated_phase(model, args.threads, args.scale)),
        ("sigterm", lambda: sigterm_phase(model, args.threads, dense, args.scale)),
    ):
        report["phases"][name] = result = asyncio.run(run())
        print(name, json.dumps({k: v for k, v in result.items() if k not in ("latency", "settings")}), flush=True)
    report["accepted_not_answered"] = sum(
        p.get("accepted_not_answered", 0) + p.get("after", {}).get("accepted_not_answered", 0) for p in report["phases"].values()
    )
    write_report(report, args.json)


if __name__ == "__main__":
    main()
