"""Benchmarks; each writes JSON (and a PNG where it helps) under benchmarks/results/."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

from macformer import shared_data_dir

# Two real scenes: a sparse one (22 occupied agent slots, 53 of 128 segment slots used) and a dense one
# (32 agents, about 100 segment slots): the graph computes only occupied and used slots.
SCENES = {
    "av2-fixture": shared_data_dir() / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151",
    "ngsim-dense": shared_data_dir() / "ngsim" / "val" / "ngsim-lankershim-1_2_t-1-1432-000",
}


def time_call(run: Callable[[], object], runs: int, warmup: int = 1) -> dict:
    """p50/p90/p95/p99 and mean of `runs` calls of `run`, after `warmup` untimed ones."""
    from macformer.runtime.latency import summarize

    for _ in range(warmup):
        run()
    seconds = []
    for _ in range(runs):
        start = time.perf_counter()
        run()
        seconds.append(time.perf_counter() - start)
    return summarize(seconds)


def environment(module: str) -> dict:
    """What every result records about how it was measured: the command that reproduces it, the
    machine, the libraries and the allocator (torch only where the benchmark imported it)."""
    import onnxruntime as ort

    from macformer.runtime.latency import allocator

    found = {"command": f"python -m macformer.benchmarks.{module} " + " ".join(sys.argv[1:]),
             "machine": f"{platform.machine()}, {os.cpu_count()} cores", "onnxruntime": ort.__version__,
             "allocator": allocator(), "malloc_conf": os.environ.get("MALLOC_CONF", "")}
    if "torch" in sys.modules:
        found["torch"] = sys.modules["torch"].__version__
    return found


def write_report(report: dict, path: str | Path, plot: Callable[[dict, Path], None] | None = None) -> None:
    """Write `report` as JSON at `path` and, given `plot`, its picture beside it (same name, .png)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
    if plot is None:
        print(f"wrote {path}")
        return
    plot(report, path.with_suffix(".png"))
    print(f"wrote {path} and {path.with_suffix('.png')}")
