"""The result type every predictor returns: K trajectories with probabilities per track."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Prediction:
    """K predicted futures of one track, world frame, at the window's future steps."""

    trajectories: np.ndarray  # [K, f, 2] metres
    probabilities: np.ndarray  # [K], sums to 1
