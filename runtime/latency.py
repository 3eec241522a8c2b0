"""Latency measurement of the runtime, stage by stage (library function behind `macformer bench`)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from macformer.data.scenario import Scenario
from macformer.runtime.batching import PackedBatch, pack_batches
from macformer.runtime.lanes import segment_lanes

PERCENTILES = (50, 90, 95, 99)


def allocator() -> str:
    """The memory allocator this process runs on. It matters for PyTorch eager, which allocates every
    intermediate afresh: with glibc malloc its large tensors come from new pages each call, and
    first touching them cost up to 1.7x its time on the dense scene here. onnxruntime reuses its arena."""
    preload = os.environ.get("LD_PRELOAD", "")
    return next((name for name in ("jemalloc", "tcmalloc", "mimalloc") if name in preload), "system malloc")


def summarize(seconds: list[float]) -> dict[str, float]:
    """p50/p90/p95/p99 and mean in milliseconds."""
    values = np.asarray(seconds) * 1e3
    return {f"p{p}_ms": float(np.percentile(values, p)) for p in PERCENTILES} | {"mean_ms": float(values.mean()), "runs": len(values)}


def measure(run: Callable[[PackedBatch], object], windows: list[Scenario], runs: int, warmup: int = 2,
            postprocess: Callable[[PackedBatch, object], object] | None = None) -> dict:
    """Time preprocess (map segmentation + packing), inference (`run`) and postprocess per 32-agent call.

    windows are cut to the model's protocol; each timed run takes the next window in turn.
    """
    stages = {"preprocess": [], "inference": [], "postprocess": []}
    batches = [pack_batches(w)[0] for w in windows]
    for i in range(warmup):
        run(batches[i % len(batches)])
    for i in range(runs):
        window = windows[i % len(windows)]
        start = time.perf_counter()
        batch = pack_batches(window, segments=segment_lanes(window.lane_map))[0]
        packed = time.perf_counter()
        outputs = run(batch)
        inferred = time.perf_counter()
        if postprocess:
            postprocess(batch, outputs)
        done = time.perf_counter()
        stages["preprocess"].append(packed - start)
        stages["inference"].append(inferred - packed)
        stages["postprocess"].append(done - inferred)
    report = {stage: summarize(values) for stage, values in stages.items()}
    total = [a + b + c for a, b, c in zip(*stages.values())]
    report["total"] = summarize(total)
    report["throughput_agents_per_s"] = 32 / float(np.median(total))
    return report
