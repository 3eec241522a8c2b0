"""Generation benchmark: SUMO scenarios written per CPU-minute, and the share of junction turns.

    python -m macformer.benchmarks.generation [--scenarios 1000] [--workers 2] [--protocol av1]

Writes benchmarks/results/generation.json. CPU time includes the SUMO child processes, so
the figure is per CPU-minute whatever the number of workers.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

from macformer.benchmarks.reports import RESULTS_DIR, environment
from macformer.data import get_protocol
from macformer.sim.generate import generate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--protocol", choices=("av1", "av2"), default="av1")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--json", default=str(RESULTS_DIR / "generation.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as out:
        summary = generate(Path(out), args.scenarios, args.seed, get_protocol(args.protocol), workers=args.workers)
        size = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file())
    summary |= {
        "bytes_per_scenario": size / summary["scenarios"],
        "workers": args.workers,
        **environment("macformer.benchmarks.generation"),
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
