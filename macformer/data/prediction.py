"""The result type every predictor returns: K trajectories with probabilities per track."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Prediction:
    """K predicted futures of one track, world frame, at the window's future steps."""

    trajectories: np.ndarray  # [K, f, 2] metres
    probabilities: np.ndarray  # [K], sums to 1


def prediction_entries(predictions: dict[str, Prediction]) -> list[dict]:
    """The JSON form of predictions (CLI and HTTP API): one entry per track, in order."""
    return [
        {
            "track_id": track_id,
            "probabilities": p.probabilities.round(6).tolist(),
            "trajectories": p.trajectories.round(3).tolist(),
        }
        for track_id, p in predictions.items()
    ]
