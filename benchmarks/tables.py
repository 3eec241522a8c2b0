"""The accuracy tables of README.md and MODEL_CARD.md, written from benchmarks/results/accuracy.json.

    python -m macformer.benchmarks.tables          # rewrite the tables in place
    python -m macformer.benchmarks.tables --check  # exit 1 if a table differs from the results

A table is the text between `<!-- accuracy: KEY -->` and `<!-- /accuracy -->`, KEY naming
one evaluated set (SETS). A test runs --check, so the docs cannot drift from the results.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results" / "accuracy.json"
DOCUMENTS = (REPO / "README.md", REPO / "MODEL_CARD.md")
SETS = {
    "lankershim-focal": "NGSIM Lankershim val (real), focal agents",
    "lankershim-scored": "NGSIM Lankershim val (real), scored agents",
    "us101-heldout-focal": "NGSIM US-101 held-out recordings (real), focal agents",
    "us101-heldout-scored": "NGSIM US-101 held-out recordings (real), scored agents",
    "sumo-focal": "SUMO val (unseen seeds), focal agents",
}
COLUMNS = ("minADE6", "minFDE6", "MR6", "brier-minFDE6", "minADE1", "minFDE1", "top1-hit", "agents")
BLOCK = re.compile(r"(<!-- accuracy: (?P<key>[\w-]+) -->\n)(?P<table>.*?)(<!-- /accuracy -->)", re.S)


def table(result: dict) -> str:
    """A markdown table of one set: every predictor's row, the best value of each error column in bold."""
    rows = result["results"]
    best = {c: min(row[c] for row in rows.values()) for c in COLUMNS if c not in ("top1-hit", "agents")}
    best["top1-hit"] = max(row["top1-hit"] for row in rows.values() if row["modes"] > 1)
    lines = ["| model | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for name, row in rows.items():
        cells = []
        for column in COLUMNS:
            if column == "agents":
                cells.append(str(row[column]))
            elif column == "top1-hit" and row["modes"] == 1:
                cells.append("-")  # one mode: always its own best
            else:
                text = f"{row[column]:.3f}"
                cells.append(f"**{text}**" if row[column] == best[column] else text)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def render(text: str, report: dict) -> str:
    def replace(match: re.Match) -> str:
        key = match.group("key")
        if key not in SETS:
            raise ValueError(f"unknown accuracy table {key!r}; expected one of {sorted(SETS)}")
        return match.group(1) + table(report["sets"][SETS[key]]) + match.group(4)

    return BLOCK.sub(replace, text)


def stale(report: dict) -> list[Path]:
    """The documents whose tables differ from the report."""
    return [path for path in DOCUMENTS if render(path.read_text(), report) != path.read_text()]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m macformer.benchmarks.tables", description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only report documents whose tables differ; exit 1 if any")
    p.add_argument("--results", default=str(RESULTS))
    args = p.parse_args(argv)
    report = json.loads(Path(args.results).read_text())
    differing = stale(report)
    if args.check:
        for path in differing:
            print(f"{path.name}: accuracy tables differ from {args.results}; run python -m macformer.benchmarks.tables")
        sys.exit(1 if differing else 0)
    for path in differing:
        path.write_text(render(path.read_text(), report))
        print(f"rewrote the accuracy tables of {path.name}")


if __name__ == "__main__":
    main()
