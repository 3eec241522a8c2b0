"""Accuracy benchmark: the model next to every baseline on real (NGSIM) and simulated validation data.

    python -m macformer.benchmarks.accuracy --model MODEL.onnx|CKPT.pt --sumo-val data/sumo-av1-val

Writes benchmarks/results/accuracy.json and prints one table per data set and agent choice
(Argoverse-1 protocol, metrics as in `macformer eval`): real NGSIM Lankershim val and the
held-out US-101 recordings (`--split us101-heldout`), each on its focal agents and on all
scored agents (the focal agents are chosen to move; the scored ones include slow and queued
cars), and SUMO val on its focal agents; each also by motion at the prediction time
(standing, stays or starts, 0.5-3, 3-8, >= 8 m/s: `macformer eval --by-motion`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from macformer import shared_data_dir
from macformer.benchmarks.reports import RESULTS_DIR
from macformer.data import AV1
from macformer.evaluation.baselines import BASELINES
from macformer.evaluation.runner import evaluate, format_motion_table, format_table, load_predictor, scenario_paths

SHARED = shared_data_dir()


def evaluate_sets(predictors: list, sumo_val: str | None, sumo_limit: int | None) -> dict:
    """Every predictor on the real sets (focal and scored agents) and, if given, a SUMO val set; one table each."""
    lankershim, us101 = (
        scenario_paths([SHARED / "ngsim" / "val"]),
        scenario_paths([SHARED / "ngsim" / "train"], split="us101-heldout"),
    )
    sets = {
        "NGSIM Lankershim val (real), focal agents": (lankershim, "focal"),
        "NGSIM Lankershim val (real), scored agents": (lankershim, "scored"),
        "NGSIM US-101 held-out recordings (real), focal agents": (us101, "focal"),
        "NGSIM US-101 held-out recordings (real), scored agents": (us101, "scored"),
    }
    if sumo_val:
        sets["SUMO val (unseen seeds), focal agents"] = (scenario_paths([Path(sumo_val)], sumo_limit), "focal")
    results = {}
    for title, (paths, agents) in sets.items():
        result = evaluate(predictors, paths, AV1, agents, motion_groups=True)
        result.pop("_predictions")
        results[title] = result
        print(f"\n{title}: {result['scenarios']} scenarios\n{format_table(result)}\n\nby motion\n{format_motion_table(result)}")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--sumo-val", help="a SUMO validation set from unseen seeds (macformer generate --seed 2)")
    parser.add_argument("--sumo-limit", type=int, default=None)
    parser.add_argument("--json", default=str(RESULTS_DIR / "accuracy.json"))
    args = parser.parse_args()
    predictors = [load_predictor(args.model)] + [cls() for cls in BASELINES.values()]
    report = {"model": args.model, "protocol": AV1.name, "sets": evaluate_sets(predictors, args.sumo_val, args.sumo_limit)}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
