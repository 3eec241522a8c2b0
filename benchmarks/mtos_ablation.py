"""The paper's MTOS ablation: MacFormer-S trained with both auxiliary losses, without L_couple, without L_capture, without both.

    python -m macformer.benchmarks.mtos_ablation --data ../shared/data/ngsim/train data/sumo-av1-train \
        --runs-dir runs/mtos --sumo-val data/sumo-av1-val [--epochs 0.2129] [--cache CACHE]

Every variant gets the same budget: the same data, seed, batch, learning-rate schedule,
augmentation and number of steps (0.2129 epochs of the 30,064 samples = 199 steps of 32);
only the loss terms differ. A variant whose <runs-dir>/<variant>/last.pt exists is not
trained again. Then every variant's last checkpoint is evaluated side by side on NGSIM val
(real) and SUMO val (unseen seeds), with the baselines. Writes
benchmarks/results/mtos_ablation.json and prints one table per data set.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from macformer import shared_data_dir
from macformer.benchmarks.accuracy import evaluate_sets
from macformer.data import AV1
from macformer.evaluation.baselines import BASELINES
from macformer.evaluation.runner import load_predictor

RESULTS = Path(__file__).resolve().parent / "results"
VARIANTS = {
    "full": [],
    "no-couple": ["--no-couple-loss"],
    "no-capture": ["--no-capture-loss"],
    "no-both": ["--no-couple-loss", "--no-capture-loss"],
}


def train_command(variant: str, args: argparse.Namespace) -> list[str]:
    """The one training recipe, with the variant's loss switches."""
    command = [sys.executable, "-m", "macformer", "train", "--data", *args.data, "--val", str(shared_data_dir() / "ngsim" / "val"),
               "--out", str(Path(args.runs_dir) / variant), "--preset", "S", "--protocol", "av1", "--epochs", str(args.epochs),
               "--batch-size", "32", "--lr", "0.001", "--warmup-steps", "20", "--seed", "0", "--precision", args.precision,
               "--drop-frames", "0.1", "--position-noise", "0.05", "--val-every", "200", "--log-every", "20", "--save-every", "50"]
    if args.cache:
        command += ["--cache", args.cache]
    return command + VARIANTS[variant]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", required=True, help="training sets, as for macformer train")
    parser.add_argument("--runs-dir", required=True, help="one run folder per variant goes here")
    parser.add_argument("--sumo-val", help="a SUMO validation set from unseen seeds (macformer generate --seed 2)")
    parser.add_argument("--sumo-limit", type=int, default=None, help="evaluate on the first N SUMO val scenarios only")
    parser.add_argument("--epochs", type=float, default=0.2129, help="the budget of every variant")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="bf16")
    parser.add_argument("--cache", help="a feature cache shared by the variants (default: one per run)")
    parser.add_argument("--json", default=str(RESULTS / "mtos_ablation.json"))
    args = parser.parse_args()
    for variant in VARIANTS:
        if not (Path(args.runs_dir) / variant / "last.pt").is_file():
            print(f"training {variant}: {' '.join(train_command(variant, args))}", flush=True)
            subprocess.run(train_command(variant, args), check=True)
    predictors = []
    for variant in VARIANTS:
        predictor = load_predictor(str(Path(args.runs_dir) / variant / "last.pt"))
        predictor.name = f"MacFormer-S {variant}"
        predictors.append(predictor)
    predictors += [cls() for cls in BASELINES.values()]
    report = {"protocol": AV1.name, "budget_epochs": args.epochs, "variants": dict(VARIANTS),
              "training": {v: json.loads((Path(args.runs_dir) / v / "config.json").read_text())["args"] for v in VARIANTS},
              "sets": evaluate_sets(predictors, args.sumo_val, args.sumo_limit),
              "command": "python -m macformer.benchmarks.mtos_ablation " + " ".join(sys.argv[1:])}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
