"""Imperfect tracklets for the robustness benchmark: missing history frames and position noise.

Applied to a protocol window after the evaluation targets are chosen; the future (the
ground truth) is never touched.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from macformer.data.scenario import Scenario
from macformer.runtime.reference_geometry import latest_observed_step


def corrupt_history(window: Scenario, drop: float, noise_m: float, rng: np.random.Generator) -> Scenario:
    """Drop each observed history frame with probability `drop`; add N(0, noise_m) to history positions.

    A track that would lose every history frame keeps its latest one (it stays predictable).
    """
    h = window.num_observed
    tracks = window.tracks
    valid = tracks.valid.copy()
    history = valid[:, :h]  # [N, h] view
    original = history.copy()
    history &= rng.random(history.shape) >= drop
    lost = original.any(1) & ~history.any(1)
    history[np.flatnonzero(lost), latest_observed_step(original)[lost]] = True
    position = tracks.position.copy()
    if noise_m:
        position[:, :h] += rng.normal(0.0, noise_m, position[:, :h].shape)
    position[~valid] = 0.0
    return dataclasses.replace(window, tracks=dataclasses.replace(tracks, valid=valid, position=position))
