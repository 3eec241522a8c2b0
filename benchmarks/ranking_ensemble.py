"""Rank one network's modes by the mean probability of several ranking heads (a probability ensemble), or pool the
modes of several such predictors as one mixture.

    python -m macformer.benchmarks.ranking_ensemble --ensemble A.pt,B.pt [--ensemble A.pt,B.pt,C.pt ...] \
        --sumo-val data/sumo-val --sumo-limit 200 --json results/accuracy_candidate_E2.json [--json ...]
    python -m macformer.benchmarks.ranking_ensemble --ensemble "R.pt;A.pt,B.pt" --json results/accuracy_candidate_M.json

Each member is a checkpoint of the same network whose ranking head alone was trained
(`macformer train --trainable ranking_head`), so every member predicts the same trajectories and
only the probabilities differ. A weight average of such heads is only meaningful when they were
fine-tuned from one start; heads whose layers started from different seeds need their
probabilities averaged instead (MODEL_CARD, "Many passes over one ranking's inputs"). An ensemble
predicts the members' common trajectories with p = mean_i p_i, and refuses members whose
trajectories differ. Each `--json` is written in the accuracy benchmark's format (the ensemble
first, then the baselines), so `python -m macformer.benchmarks.release_rule` reads it as any
candidate. Members shared by several ensembles run once per window.

A `;` in an `--ensemble` separates the components of a mixture, each a checkpoint or a `,`-list of heads as above,
whose modes may differ (e.g. this release's kinematic modes and another anchor set's lane modes): every component
weighs 1/C, and its K modes with p / C are reduced to K modes by `macformer.model.mixture.reduce_modes`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from macformer.benchmarks.accuracy import evaluate_sets
from macformer.benchmarks.top_mode import LastCall
from macformer.data import AV1
from macformer.data.prediction import Prediction
from macformer.evaluation.baselines import BASELINES
from macformer.evaluation.runner import load_predictor
from macformer.model.mixture import reduce_modes

TRAJECTORY_TOLERANCE_M = 1e-4  # members are one network: their trajectories agree to float rounding


class _PerTrack:
    """Several predictors as one: each track's answer combines theirs (`combine`, defined by the kind)."""

    too_few = ""  # the refusal of fewer than two parts

    def __init__(self, parts: list, name: str):
        if len(parts) < 2:
            raise SystemExit(f"--ensemble {name}: {self.too_few}")
        self.parts, self.name, self.num_modes = parts, name, parts[0].num_modes

    def predict(self, window, targets: list[str]) -> dict[str, Prediction]:
        per_part = [part.predict(window, targets) for part in self.parts]
        return {track: self.combine(window, track, [answers[track] for answers in per_part]) for track in targets}


class ProbabilityEnsemble(_PerTrack):
    """The members' common trajectories with the mean of their mode probabilities."""

    too_few = "an ensemble needs at least two members"

    def combine(self, window, track: str, predictions: list[Prediction]) -> Prediction:
        trajectories = predictions[0].trajectories  # [K, f, 2]
        for member, prediction in zip(self.parts[1:], predictions[1:]):
            gap = float(np.abs(prediction.trajectories - trajectories).max())
            if gap > TRAJECTORY_TOLERANCE_M:
                raise SystemExit(f"--ensemble {self.name}: {member.name} predicts other trajectories than "
                                 f"{self.parts[0].name} ({gap:.3g} m apart on {window.scenario_id}/{track}); "
                                 "members must differ in the ranking head only")
        return Prediction(trajectories, np.mean([p.probabilities for p in predictions], axis=0))  # p [K]


class MixtureEnsemble(_PerTrack):
    """Equal-weight mixture of predictors whose modes may differ, reduced to K modes (model/mixture.reduce_modes, as
    a mixture checkpoint does in its graph)."""

    too_few = "a mixture needs at least two components"

    def combine(self, window, track: str, predictions: list[Prediction]) -> Prediction:
        trajectories = np.concatenate([p.trajectories for p in predictions])  # [C K, f, 2]
        weights = np.concatenate([p.probabilities for p in predictions]) / len(predictions)  # [C K]
        reduced, probabilities = reduce_modes(torch.from_numpy(trajectories)[None], torch.from_numpy(weights)[None], self.num_modes)
        return Prediction(reduced[0].numpy(), probabilities[0].numpy())


def reports(sets: dict, ensembles: list[ProbabilityEnsemble]) -> list[dict]:
    """One accuracy-benchmark report per ensemble: its rows and the baselines', the ensemble first."""
    out = []
    for ensemble in ensembles:
        keep = lambda results: {name: m for name, m in results.items() if name == ensemble.name or name.startswith("baseline:")}
        report_sets = {}
        for title, result in sets.items():
            report_sets[title] = dict(result, results=keep(result["results"]),
                                      by_motion={group: keep(rows) for group, rows in result["by_motion"].items()})
        out.append({"model": ensemble.name, "protocol": AV1.name, "sets": report_sets})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ensemble", action="append", required=True, help="comma-separated heads of one network; `;` between the components of a mixture (repeatable)")
    parser.add_argument("--json", action="append", required=True, help="accuracy JSON to write, one per --ensemble")
    parser.add_argument("--sumo-val", help="a SUMO validation set from unseen seeds")
    parser.add_argument("--sumo-limit", type=int, default=None)
    args = parser.parse_args()
    if len(args.json) != len(args.ensemble):
        raise SystemExit(f"--json: {len(args.json)} given for {len(args.ensemble)} --ensemble; give one each")
    members = {}  # checkpoint -> predictor, shared between ensembles

    def heads(spec: str):
        """One component: a checkpoint, or a probability ensemble of a `,`-list of heads."""
        paths = [p for p in spec.split(",") if p]
        for path in paths:
            if path not in members:
                members[path] = LastCall(load_predictor(path))
        if len(paths) == 1:
            return members[paths[0]]
        return ProbabilityEnsemble([members[p] for p in paths], "ensemble:" + "+".join(paths))

    ensembles = []
    for spec in args.ensemble:
        components = [heads(part) for part in spec.split(";") if part]
        if len(components) > 1:
            ensembles.append(MixtureEnsemble(components, "mixture:" + spec))
        elif isinstance(components[0], ProbabilityEnsemble):
            ensembles.append(components[0])
        else:
            raise SystemExit(f"--ensemble {spec}: an ensemble needs at least two members")
    if len({e.name for e in ensembles}) < len(ensembles):
        raise SystemExit("--ensemble: the same ensemble is given twice; each is evaluated once")
    predictors = [*ensembles, *(cls() for cls in BASELINES.values())]
    sets = evaluate_sets(predictors, args.sumo_val, args.sumo_limit)
    for path, report in zip(args.json, reports(sets, ensembles)):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
