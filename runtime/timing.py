"""Latency measurement of the runtime, stage by stage (library function behind `macformer bench`)."""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable

import numpy as np

from macformer.data.scenario import Scenario
from macformer.runtime.lanes import LaneSegments, segment_lanes
from macformer.runtime.packing import PackedBatch, pack_batches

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
    return {f"p{p}_ms": float(np.percentile(values, p)) for p in PERCENTILES} | {
        "mean_ms": float(values.mean()),
        "runs": len(values),
    }


def bench_batch(window: Scenario, targets: str, segments: LaneSegments | None = None) -> PackedBatch:
    """The window's first 32-agent call, predicting "scored" (focal + scored, the default), "focal"
    (the focal agent alone where the window has one) or "all" (every agent of the default call: the
    same slots, all of them targets)."""
    focal_only = targets == "focal" and window.focal_track_id is not None
    batch = pack_batches(window, [window.focal_track_id] if focal_only else None, segments)[0]
    return dataclasses.replace(batch, is_target=batch.track_index >= 0) if targets == "all" else batch


def measure(
    run: Callable[[PackedBatch], object],
    windows: list[Scenario],
    runs: int,
    warmup: int = 2,
    postprocess: Callable[[PackedBatch, object], object] | None = None,
    targets: str = "scored",
) -> dict:
    """Time preprocess (map segmentation + packing), inference (`run`) and postprocess per 32-agent call.

    windows are cut to the model's protocol; each timed run takes the next window in turn;
    `targets` says which agents each call predicts (see `bench_batch`).
    """
    stages = {"preprocess": [], "inference": [], "postprocess": []}
    batches = [bench_batch(w, targets) for w in windows]
    for i in range(warmup):
        run(batches[i % len(batches)])
    predicted = []
    for i in range(runs):
        window = windows[i % len(windows)]
        start = time.perf_counter()
        batch = bench_batch(window, targets, segment_lanes(window.lane_map))
        packed = time.perf_counter()
        outputs = run(batch)
        inferred = time.perf_counter()
        if postprocess:
            postprocess(batch, outputs)
        done = time.perf_counter()
        stages["preprocess"].append(packed - start)
        stages["inference"].append(inferred - packed)
        stages["postprocess"].append(done - inferred)
        predicted.append(int(batch.is_target.sum()))
    report = {stage: summarize(values) for stage, values in stages.items()}
    total = [a + b + c for a, b, c in zip(*stages.values())]
    report["total"] = summarize(total)
    report["targets"] = targets
    report["targets_per_call_p50"] = float(np.median(predicted))
    report["throughput_targets_per_s"] = sum(predicted) / sum(total)
    return report
