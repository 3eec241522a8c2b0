"""Benchmarks; each writes JSON (and a PNG where it helps) under benchmarks/results/."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path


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
