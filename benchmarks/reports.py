"""Where benchmark results live and what every result records about how it was measured."""

from __future__ import annotations

import json
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def environment(module: str) -> dict:
    """What every result records about how it was measured: the command that reproduces it, the
    machine, the libraries and the allocator (torch only where the benchmark imported it)."""
    import onnxruntime as ort

    from macformer.runtime.timing import allocator

    found = {
        "command": f"python -m {module} " + " ".join(sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "onnxruntime": ort.__version__,
        "allocator": allocator(),
        "malloc_conf": os.environ.get("MALLOC_CONF", ""),
    }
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
