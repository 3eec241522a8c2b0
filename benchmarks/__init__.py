"""Benchmarks; each writes JSON (and a PNG where it helps) under benchmarks/results/."""

from __future__ import annotations

import time
from collections.abc import Callable

from macformer import shared_data_dir

# Two real scenes: a sparse one (22 occupied agent slots, 53 of 128 segment slots used) and a dense one
# (32 agents, about 100 segment slots): the graph computes only occupied and used slots.
SCENES = {
    "av2-fixture": shared_data_dir() / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151",
    "ngsim-dense": shared_data_dir() / "ngsim" / "val" / "ngsim-lankershim-1_2_t-1-1432-000",
}


def time_call(run: Callable[[], object], runs: int, warmup: int = 1) -> dict:
    """p50/p90/p95/p99 and mean of `runs` calls of `run`, after `warmup` untimed ones."""
    from macformer.runtime.timing import summarize

    for _ in range(warmup):
        run()
    seconds = []
    for _ in range(runs):
        start = time.perf_counter()
        run()
        seconds.append(time.perf_counter() - start)
    return summarize(seconds)
