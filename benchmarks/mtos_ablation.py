"""The paper's MTOS ablation: MacFormer-S trained with both auxiliary losses, without L_couple, without L_capture, without both.

    python -m macformer.benchmarks.mtos_ablation --data ../shared/data/ngsim/train data/sumo-av1-train \
        --runs-dir runs/mtos --sumo-val data/sumo-av1-val [--epochs 0.2129] [--seeds 0 1 2] [--cache CACHE]

Every variant gets the same budget: the same data, seed, batch, learning-rate schedule,
augmentation and number of steps (0.2129 epochs of the 30,064 samples = 199 steps of 32);
only the loss terms differ. --seeds repeats every variant with other seeds (initialisation,
data order, augmentation), to tell the variants' differences from seed noise. A run whose
last.pt exists is not trained again: <runs-dir>/<variant> for seed 0, <variant>-seed<s>
otherwise. Then every run's last checkpoint is evaluated side by side on NGSIM val (real)
and SUMO val (unseen seeds), with the baselines, and each variant's mean over its seeds is
reported. Writes benchmarks/results/mtos_ablation.json and prints one table per data set.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from macformer import shared_data_dir
from macformer.benchmarks.accuracy import evaluate_sets
from macformer.benchmarks.reports import RESULTS_DIR
from macformer.data import AV1
from macformer.evaluation.baselines import BASELINES
from macformer.evaluation.runner import load_predictor

VARIANTS = {
    "full": [],
    "no-couple": ["--no-couple-loss"],
    "no-capture": ["--no-capture-loss"],
    "no-both": ["--no-couple-loss", "--no-capture-loss"],
}


def run_dir(runs_dir: str, variant: str, seed: int) -> Path:
    return Path(runs_dir) / (variant if seed == 0 else f"{variant}-seed{seed}")


def train_command(variant: str, args: argparse.Namespace, seed: int = 0) -> list[str]:
    """The one training recipe, with the variant's loss switches."""
    command = [
        sys.executable,
        "-m",
        "macformer",
        "train",
        "--data",
        *args.data,
        "--val",
        str(shared_data_dir() / "ngsim" / "val"),
        "--out",
        str(run_dir(args.runs_dir, variant, seed)),
        "--recipe",
        "paper",
        "--preset",
        "S",
        "--protocol",
        "av1",
        "--epochs",
        str(args.epochs),
        "--batch-size",
        "32",
        "--lr",
        "0.001",
        "--warmup-steps",
        "20",
        "--seed",
        str(seed),
        "--precision",
        args.precision,
        "--drop-frames",
        "0.1",
        "--position-noise",
        "0.05",
        "--val-every",
        "200",
        "--log-every",
        "20",
        "--save-every",
        "50",
    ]
    if args.cache:
        command += ["--cache", args.cache]
    return command + VARIANTS[variant]


def mean_over_seeds(sets: dict, names: list[str], runs: list[tuple[str, int]]) -> dict:
    """Per data set and variant: the mean of minADE6, minFDE6 and MR6 over its seeds, and the
    minFDE6 spread (largest minus smallest)."""
    means = {}
    for title, result in sets.items():
        means[title] = {}
        for variant in VARIANTS:
            rows = [result["results"][name] for name, (v, _) in zip(names, runs) if v == variant]
            fde = [row["minFDE6"] for row in rows]
            means[title][variant] = {
                metric: sum(row[metric] for row in rows) / len(rows) for metric in ("minADE6", "minFDE6", "MR6")
            }
            means[title][variant]["minFDE6_spread"] = max(fde) - min(fde)
    return means


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", required=True, help="training sets, as for macformer train")
    parser.add_argument("--runs-dir", required=True, help="one run folder per variant goes here")
    parser.add_argument("--sumo-val", help="a SUMO validation set from unseen seeds (macformer generate --seed 2)")
    parser.add_argument("--sumo-limit", type=int, default=None, help="evaluate on the first N SUMO val scenarios only")
    parser.add_argument("--epochs", type=float, default=0.2129, help="the budget of every variant")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="train every variant with each of these seeds")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="bf16")
    parser.add_argument("--cache", help="a feature cache shared by the variants (default: one per run)")
    parser.add_argument("--json", default=str(RESULTS_DIR / "mtos_ablation.json"))
    args = parser.parse_args()
    runs = [(variant, seed) for seed in args.seeds for variant in VARIANTS]
    for variant, seed in runs:
        if not (run_dir(args.runs_dir, variant, seed) / "last.pt").is_file():
            print(f"training {variant}, seed {seed}: {' '.join(train_command(variant, args, seed))}", flush=True)
            subprocess.run(train_command(variant, args, seed), check=True)
    names = [f"MacFormer-S {variant}" + (f" seed {seed}" if len(args.seeds) > 1 else "") for variant, seed in runs]
    predictors = []
    for (variant, seed), name in zip(runs, names):
        predictor = load_predictor(str(run_dir(args.runs_dir, variant, seed) / "last.pt"))
        predictor.name = name
        predictors.append(predictor)
    predictors += [cls() for cls in BASELINES.values()]
    sets = evaluate_sets(predictors, args.sumo_val, args.sumo_limit)
    report = {
        "protocol": AV1.name,
        "budget_epochs": args.epochs,
        "seeds": args.seeds,
        "variants": dict(VARIANTS),
        "training": {
            run_dir(args.runs_dir, v, s).name: json.loads((run_dir(args.runs_dir, v, s) / "config.json").read_text())["args"]
            for v, s in runs
        },
        "sets": sets,
        "mean_over_seeds": mean_over_seeds(sets, names, runs),
        "command": "python -m macformer.benchmarks.mtos_ablation " + " ".join(sys.argv[1:]),
    }
    for title, means in report["mean_over_seeds"].items():
        print(f"\n{title}, mean over seeds {args.seeds}:")
        for variant, row in means.items():
            print(f"  {variant:12s} minFDE6 {row['minFDE6']:.3f} (spread {row['minFDE6_spread']:.3f})  MR6 {row['MR6']:.3f}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
