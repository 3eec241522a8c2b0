"""Bird's-eye plots of a scenario, styled like the paper's qualitative figure.

Lanes grey, observed history black, future ground truth red, predicted modes green with
the most probable mode's endpoint as a blue star and its probability in the corner.
"""

from __future__ import annotations

import numpy as np

from macformer.data.prediction import Prediction
from macformer.data.scenario import FOCAL_CATEGORY, SCORED_CATEGORY, Scenario


def plot_scenario(
    scenario: Scenario,
    out_path,
    predictions: dict[str, Prediction] | None = None,
    view_radius_m: float = 60.0,
    title: str | None = None,
) -> None:
    """Draw `scenario` (and optional predictions by track id) to a PNG at `out_path`."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("plotting needs matplotlib: pip install 'macformer[plot]'") from None

    predictions = predictions or {}
    tracks = scenario.tracks
    h = scenario.num_observed
    fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
    for lane in scenario.lane_map.lanes.values():
        for boundary in (lane.left_boundary, lane.right_boundary):
            if len(boundary):
                ax.plot(boundary[:, 0], boundary[:, 1], color="0.85", lw=0.8, zorder=1)
        ax.plot(lane.centerline[:, 0], lane.centerline[:, 1], color="0.6", lw=0.8, ls="--", zorder=1)

    focal = tracks.index(scenario.focal_track_id) if scenario.focal_track_id in tracks.ids else None
    for i, track_id in enumerate(tracks.ids):
        history = tracks.position[i, :h][tracks.valid[i, :h]]
        future = tracks.position[i, h:][tracks.valid[i, h:]]
        important = i == focal or tracks.categories[i] == SCORED_CATEGORY or track_id in predictions
        if len(history):
            ax.plot(history[:, 0], history[:, 1], color="black", lw=2.0 if important else 0.8, alpha=1.0 if important else 0.5, zorder=3)
            ax.scatter(history[-1, 0], history[-1, 1], color="black", s=18 if important else 6, zorder=4)
        if len(future) and important:
            ax.plot(future[:, 0], future[:, 1], color="red", lw=2.0, zorder=3)

    corner_text = []
    for track_id, prediction in predictions.items():
        for mode in prediction.trajectories:
            ax.plot(mode[:, 0], mode[:, 1], color=(0, 140 / 255, 0), lw=1.5, zorder=5)
        best = int(np.argmax(prediction.probabilities))
        end = prediction.trajectories[best, -1]
        ax.scatter(end[0], end[1], marker="*", s=160, color="blue", zorder=6)
        corner_text.append(f"{track_id}: p={prediction.probabilities[best]:.2f}")
    if corner_text:
        ax.text(0.02, 0.02, "\n".join(corner_text), transform=ax.transAxes, fontsize=9, color="blue", va="bottom")

    if focal is not None and tracks.valid[focal, :h].any():
        center = tracks.position[focal, :h][tracks.valid[focal, :h]][-1]
    else:
        observed = tracks.position[:, :h][tracks.valid[:, :h]]
        center = observed.mean(0) if len(observed) else np.zeros(2)
    ax.set_xlim(center[0] - view_radius_m, center[0] + view_radius_m)
    ax.set_ylim(center[1] - view_radius_m, center[1] + view_radius_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    categories = int((tracks.categories == FOCAL_CATEGORY).sum())
    ax.set_title(title or f"{scenario.scenario_id}  ({tracks.num_tracks} tracks, {categories} focal, {len(scenario.lane_map.lanes)} lanes)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_path)
    plt.close(fig)
