"""Which of a model's own modes should rank first: the ranking head's choice against the least-risk one.

    python -m macformer.benchmarks.top_mode --model CKPT.pt [--model CKPT2.pt ...] --sumo-val data/sumo-val --sumo-limit 200

minFDE1 scores one mode per agent. Given a model's modes (end points e_k) and probabilities p_k,
the mode with the least expected final error under the model's own mixture is
argmin_k sum_j p_j |e_k - e_j| (the minimum-Bayes-risk choice). It differs from argmax p where
modes end close together and split their probability between them (two lane-keeping modes
beside a constant-velocity one on a freeway, say): the head's top mode is then the one that is
most often the closest, not the one that is least far off. `LeastRiskTop(model)` predicts the
same trajectories with that mode's probability swapped with the largest one, so minFDE6 and the
set of probabilities stay as they are, and minFDE1 and the top-1 hit rate are the least-risk
choice's. Writes results/top_mode.json: the accuracy benchmark's rows (real Lankershim and
US-101 held-out, focal and scored; SUMO val) for each model with and without it, beside
constant velocity. A probe of the ranking, not a shipped one.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from macformer.benchmarks.accuracy import RESULTS, evaluate_sets
from macformer.data.prediction import Prediction
from macformer.evaluation.baselines import BASELINES
from macformer.evaluation.runner import load_predictor


def least_risk_mode(trajectories: np.ndarray, probabilities: np.ndarray) -> int:
    """argmin_k sum_j p_j |e_k - e_j| over the end points e of trajectories [K, f, 2]."""
    ends = trajectories[:, -1]  # [K, 2]
    distances = np.linalg.norm(ends[:, None] - ends[None], axis=-1)  # [K, K]
    return int(np.argmin(distances @ probabilities))


class LastCall:
    """`predictor` answering a repeated call on the same window and targets from memory (one model inference for both rows)."""

    def __init__(self, predictor):
        self.predictor, self.name, self.num_modes = predictor, predictor.name, predictor.num_modes
        self.last_key, self.last_predictions = None, None

    def predict(self, window, targets: list[str]) -> dict[str, Prediction]:
        key = (window.scenario_id, tuple(targets))
        if key != self.last_key:
            self.last_key, self.last_predictions = key, self.predictor.predict(window, targets)
        return self.last_predictions


class LeastRiskTop:
    """A predictor whose top-ranked mode is the least-risk one of `predictor`'s modes (same trajectories)."""

    def __init__(self, predictor):
        self.predictor = predictor
        self.name, self.num_modes = f"{predictor.name}+least-risk-top", predictor.num_modes

    def predict(self, window, targets: list[str]) -> dict[str, Prediction]:
        predictions = self.predictor.predict(window, targets)
        ranked = {}
        for track, prediction in predictions.items():
            probabilities = prediction.probabilities.copy()
            top, chosen = int(np.argmax(probabilities)), least_risk_mode(prediction.trajectories, probabilities)
            probabilities[[top, chosen]] = probabilities[[chosen, top]]
            ranked[track] = Prediction(prediction.trajectories, probabilities)
        return ranked


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", action="append", required=True, help="checkpoint .pt or .onnx (repeatable)")
    parser.add_argument("--sumo-val", help="a SUMO validation set from unseen seeds")
    parser.add_argument("--sumo-limit", type=int, default=None)
    parser.add_argument("--json", default=str(RESULTS / "top_mode.json"))
    args = parser.parse_args()
    predictors = []
    for spec in args.model:
        model = LastCall(load_predictor(spec))
        predictors += [model, LeastRiskTop(model)]
    predictors.append(BASELINES["baseline:cv"]())
    report = {"models": args.model, "sets": evaluate_sets(predictors, args.sumo_val, args.sumo_limit)}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
