"""Robustness as in the paper's figure: minFDE6 on NGSIM val as history frames go missing and positions get noisy.

    python -m macformer.benchmarks.robustness [--model CKPT.pt|M.onnx] [--seed 0]

The shipped model and every baseline see the same corrupted windows (same seed per
scenario and level). Writes benchmarks/results/robustness.json and robustness.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from macformer import shared_data_dir
from macformer.benchmarks.reports import RESULTS_DIR, write_report
from macformer.data import AV1
from macformer.evaluation.baselines import BASELINES
from macformer.evaluation.corruption import corrupt_history
from macformer.evaluation.runner import default_model, evaluate, load_predictor, scenario_paths

DROP_SHARES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
NOISE_STDS_M = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)


def sweep(predictors, paths, name: str, levels, seed: int) -> dict[str, list[float]]:
    curves = {p.name: [] for p in predictors}
    for level_index, level in enumerate(levels):
        drop, noise = (level, 0.0) if name == "drop" else (0.0, level)

        def corrupt(window, index):
            return corrupt_history(window, drop, noise, np.random.default_rng([seed, level_index, index]))

        report = evaluate(predictors, paths, AV1, progress=False, corrupt=corrupt)
        for predictor in predictors:
            curves[predictor.name].append(report["results"][predictor.name]["minFDE6"])
        print(f"{name} {level:.1f}: " + ", ".join(f"{k} {v[-1]:.3f}" for k, v in curves.items()))
    return curves


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for axis, (key, xlabel) in zip(axes, (("drop", "share of invalid history frames"), ("noise", "position noise std (m)"))):
        for name, values in report[key]["minFDE6"].items():
            axis.plot(report[key]["levels"], values, marker="o", label=name)
        axis.set_xlabel(xlabel)
        axis.set_ylabel("minFDE6 (m)")
        axis.grid(alpha=0.3)
    axes[0].legend()
    figure.suptitle(f"Robustness on NGSIM Lankershim val ({report['scenarios']} focal agents, AV1)")
    figure.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="default: the shipped model")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=str(RESULTS_DIR / "robustness.json"))
    args = parser.parse_args()
    model = args.model or str(default_model())
    predictors = [load_predictor(model)] + [cls() for cls in BASELINES.values()]
    paths = scenario_paths([shared_data_dir() / "ngsim" / "val"])
    report = {
        "model": Path(model).name,
        "scenarios": len(paths),
        "seed": args.seed,
        "drop": {"levels": list(DROP_SHARES), "minFDE6": sweep(predictors, paths, "drop", DROP_SHARES, args.seed)},
        "noise": {"levels": list(NOISE_STDS_M), "minFDE6": sweep(predictors, paths, "noise", NOISE_STDS_M, args.seed)},
        "command": "python -m macformer.benchmarks.robustness" + (f" --model {args.model}" if args.model else ""),
    }
    write_report(report, args.json, plot)


if __name__ == "__main__":
    main()
