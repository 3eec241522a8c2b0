"""The shipping rule: which candidate, if any, replaces the release (MODEL_CARD, fixed before training).

    python -m macformer.benchmarks.release_rule results/accuracy_candidate_r19.json [...] \
        [--release results/accuracy.json]

Every file is the output of `python -m macformer.benchmarks.accuracy` (one model next to the
baselines on the four real rows and SUMO val). The rule, as MODEL_CARD states it since session 15:

1. **Goal rule** (session 14): the most probable mode beats `baseline:cv` (minFDE1) on all four
   real rows; the mean minFDE1 ratio to the release over the two scored real rows is below 1 and
   neither is more than 3 % worse; neither scored row's minFDE6 is more than 1 % worse, neither
   focal row's more than 5 %; every goal of issue 14 the release meets stays met.
2. Else the **trajectory rule** (session 10): the mean minFDE6 ratio over the two scored real
   rows is below 1; neither scored row's minFDE6 or minFDE1 is more than 1 % worse; neither focal
   row's minFDE6 more than 5 %; every goal the release meets stays met.

Among the candidates that pass the first rule that any passes, the lowest mean ratio of that rule
ships. Robustness (issue 14's fifth goal) is not in these files: it is re-measured on the pick.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
REAL_ROWS = {
    "lankershim-focal": "NGSIM Lankershim val (real), focal agents",
    "lankershim-scored": "NGSIM Lankershim val (real), scored agents",
    "us101-focal": "NGSIM US-101 held-out recordings (real), focal agents",
    "us101-scored": "NGSIM US-101 held-out recordings (real), scored agents",
}
SUMO_ROW = "SUMO val (unseen seeds), focal agents"
SCORED, FOCAL = ("lankershim-scored", "us101-scored"), ("lankershim-focal", "us101-focal")
SCORED_LIMIT, FOCAL_LIMIT, MINFDE1_TRADE_LIMIT = 1.01, 1.05, 1.03  # worst allowed ratio to the release
GOAL_FACTOR, GOAL_TOP1_HIT = 0.8, 0.35  # issue 14: minFDE6 <= 0.8 x the better baseline; top-1 hit >= 35 %


@dataclass
class Clause:
    name: str
    passed: bool
    detail: str


def model_rows(report: dict) -> dict[str, dict[str, dict]]:
    """row key -> {"model": metrics, "baseline:cv": metrics, ...}; the model is the report's first entry."""
    titles = dict(REAL_ROWS, sumo=SUMO_ROW)
    rows = {}
    for key, title in titles.items():
        if title not in report["sets"]:
            raise SystemExit(f"{report.get('model', '?')}: no '{title}' in the report (run the accuracy benchmark with --sumo-val)")
        results = report["sets"][title]["results"]
        model = next(name for name in results if not name.startswith("baseline:"))
        rows[key] = {"model": results[model], **{name: m for name, m in results.items() if name.startswith("baseline:")}}
    return rows


def issue_goals(rows: dict[str, dict[str, dict]]) -> dict[str, bool]:
    """Issue 14's goals that these files measure, on the focal rows: name -> met."""
    goals = {}
    for key in FOCAL:
        row = rows[key]
        better_baseline = min(row["baseline:cv6"]["minFDE6"], row["baseline:lane"]["minFDE6"])
        goals[f"{key} minFDE6 <= {GOAL_FACTOR} x better of cv6, lane"] = row["model"]["minFDE6"] <= GOAL_FACTOR * better_baseline
        goals[f"{key} minFDE1 < cv"] = row["model"]["minFDE1"] < row["baseline:cv"]["minFDE1"]
    sumo = rows["sumo"]
    goals[f"sumo minFDE6 <= {GOAL_FACTOR} x lane"] = sumo["model"]["minFDE6"] <= GOAL_FACTOR * sumo["baseline:lane"]["minFDE6"]
    goals["sumo minFDE1 < lane"] = sumo["model"]["minFDE1"] < sumo["baseline:lane"]["minFDE1"]
    for key in (*FOCAL, "sumo"):
        goals[f"{key} top1-hit >= {GOAL_TOP1_HIT}"] = rows[key]["model"]["top1-hit"] >= GOAL_TOP1_HIT
    return goals


def _ratio(candidate: dict, release: dict, key: str, metric: str) -> float:
    return candidate[key]["model"][metric] / release[key]["model"][metric]


def _limit(candidate: dict, release: dict, keys: tuple[str, ...], metric: str, limit: float) -> Clause:
    ratios = {key: _ratio(candidate, release, key, metric) for key in keys}
    detail = ", ".join(f"{key} {r - 1:+.1%}" for key, r in ratios.items())
    return Clause(f"{metric} on {' and '.join(keys)} at most {limit - 1:.0%} worse", all(r <= limit for r in ratios.values()), detail)


def _mean_below_one(candidate: dict, release: dict, metric: str) -> tuple[Clause, float]:
    mean = sum(_ratio(candidate, release, key, metric) for key in SCORED) / len(SCORED)
    return Clause(f"mean scored {metric} ratio below 1", mean < 1, f"{mean:.4f}"), mean


def _keeps_goals(candidate: dict, release: dict) -> Clause:
    met_by_release = [goal for goal, met in issue_goals(release).items() if met]
    candidate_goals = issue_goals(candidate)
    lost = [goal for goal in met_by_release if not candidate_goals[goal]]
    return Clause("keeps every goal the release meets", not lost, "lost: " + "; ".join(lost) if lost else f"{len(met_by_release)} kept")


def _holds_focal_and_goals(candidate: dict, release: dict) -> list[Clause]:
    """The clauses both rules end with: the focal best of six within the focal seed spread, no goal lost."""
    return [_limit(candidate, release, FOCAL, "minFDE6", FOCAL_LIMIT), _keeps_goals(candidate, release)]


def goal_rule(candidate: dict, release: dict) -> tuple[list[Clause], float]:
    beats_cv = {key: candidate[key]["model"]["minFDE1"] < candidate[key]["baseline:cv"]["minFDE1"] for key in REAL_ROWS}
    mean_clause, mean = _mean_below_one(candidate, release, "minFDE1")
    clauses = [
        Clause("minFDE1 below cv on all four real rows", all(beats_cv.values()),
               ", ".join(f"{key} {candidate[key]['model']['minFDE1']:.3f}/{candidate[key]['baseline:cv']['minFDE1']:.3f}"
                         for key in REAL_ROWS)),
        mean_clause,
        _limit(candidate, release, SCORED, "minFDE1", MINFDE1_TRADE_LIMIT),
        _limit(candidate, release, SCORED, "minFDE6", SCORED_LIMIT),
        *_holds_focal_and_goals(candidate, release),
    ]
    return clauses, mean


def trajectory_rule(candidate: dict, release: dict) -> tuple[list[Clause], float]:
    mean_clause, mean = _mean_below_one(candidate, release, "minFDE6")
    clauses = [
        mean_clause,
        _limit(candidate, release, SCORED, "minFDE6", SCORED_LIMIT),
        _limit(candidate, release, SCORED, "minFDE1", SCORED_LIMIT),
        *_holds_focal_and_goals(candidate, release),
    ]
    return clauses, mean


RULES = {"goal rule (session 14)": goal_rule, "trajectory rule (session 10)": trajectory_rule}


def decide(candidates: dict[str, dict], release: dict) -> tuple[str | None, dict]:
    """(the name of the candidate that ships or None, {rule: {candidate: (clauses, mean ratio)}})."""
    release_rows = model_rows(release)
    verdicts = {rule: {name: check(model_rows(report), release_rows) for name, report in candidates.items()}
                for rule, check in RULES.items()}
    for per_candidate in verdicts.values():
        passing = {name: mean for name, (clauses, mean) in per_candidate.items() if all(c.passed for c in clauses)}
        if passing:
            return min(passing, key=passing.get), verdicts
    return None, verdicts


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("candidates", nargs="+", help="accuracy benchmark JSON of each candidate")
    parser.add_argument("--release", default=str(RESULTS / "accuracy.json"), help="the shipped model's accuracy JSON")
    args = parser.parse_args(argv)
    release = json.loads(Path(args.release).read_text())
    candidates = {path: json.loads(Path(path).read_text()) for path in args.candidates}
    pick, verdicts = decide(candidates, release)
    for rule, per_candidate in verdicts.items():
        print(f"\n## {rule}")
        for name, (clauses, mean) in per_candidate.items():
            print(f"\n{name}: {'PASSES' if all(c.passed for c in clauses) else 'fails'} (mean ratio {mean:.4f})")
            for clause in clauses:
                print(f"  [{'x' if clause.passed else ' '}] {clause.name}: {clause.detail}")
    print(f"\nships: {pick}" if pick else "\nnone passes: the release stands")


if __name__ == "__main__":
    main()
