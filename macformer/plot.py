"""Bird's-eye plots of a scenario, styled like the paper's qualitative figure.

Lanes grey (centerlines dashed, boundaries solid), observed histories black (the focal agent's
marked), the ground-truth future red where the window has it, the K predicted modes of each target
on top of it in one colour per rank with their probabilities (labels that would overlap are left
out), a legend beside the map and a scale bar. With predictions, each panel fits its
target (one panel per target, up to MAX_PANELS); without, the view is a square around the
focal agent.
"""

from __future__ import annotations

import numpy as np

from macformer.data.prediction import Prediction
from macformer.data.scenario import FOCAL_CATEGORY, SCORED_CATEGORY, Scenario

VIEW_MARGIN_M = 10.0
MODE_COLOURS = ("#1b9e77", "#7570b3", "#d95f02", "#e7298a", "#66a61e", "#e6ab02", "#a6761d", "#666666")  # by rank
LABELLED_PROBABILITY = 0.05  # modes less likely than this get no probability label
MAX_PANELS = 4
LABEL_BOX_PX = (26.0, 10.0)  # a probability label whose box would overlap one already drawn is left out


def _view(scenario: Scenario, predictions: dict[str, Prediction], view_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(lower-left, upper-right) corners of a square view that fits `predictions` (their modes, histories
    and ground truth), or of the square of half width view_radius_m around the focal agent."""
    tracks, h = scenario.tracks, scenario.num_observed
    if predictions:
        rows = [tracks.index(t) for t in predictions]
        points = np.concatenate(
            [p.trajectories.reshape(-1, 2) for p in predictions.values()] + [tracks.position[r][tracks.valid[r]] for r in rows]
        )
        low, high = points.min(0) - VIEW_MARGIN_M, points.max(0) + VIEW_MARGIN_M
        center, half = (low + high) / 2, max((high - low).max() / 2, 20.0)
        return center - half, center + half
    focal = tracks.index(scenario.focal_track_id) if scenario.focal_track_id in tracks.ids else None
    if focal is not None and tracks.valid[focal, :h].any():
        center = tracks.position[focal, :h][tracks.valid[focal, :h]][-1]
    else:
        observed = tracks.position[:, :h][tracks.valid[:, :h]]
        center = observed.mean(0) if len(observed) else np.zeros(2)
    return center - view_radius_m, center + view_radius_m


def _draw_scene(ax, scenario: Scenario, predictions: dict[str, Prediction]) -> int:
    """Lanes, histories, every target's ranked modes and the ground truth on top; returns the most modes drawn."""
    tracks = scenario.tracks
    h = scenario.num_observed
    for lane in scenario.lane_map.lanes.values():
        for boundary in (lane.left_boundary, lane.right_boundary):
            if len(boundary):
                ax.plot(boundary[:, 0], boundary[:, 1], color="0.85", lw=0.8, zorder=1)
        ax.plot(lane.centerline[:, 0], lane.centerline[:, 1], color="0.6", lw=0.8, ls="--", zorder=1)

    focal = tracks.index(scenario.focal_track_id) if scenario.focal_track_id in tracks.ids else None
    for i, track_id in enumerate(tracks.ids):
        history = tracks.position[i, :h][tracks.valid[i, :h]]
        important = i == focal or tracks.categories[i] == SCORED_CATEGORY or track_id in predictions
        if len(history):
            ax.plot(
                history[:, 0],
                history[:, 1],
                color="black",
                lw=2.0 if important else 0.8,
                alpha=1.0 if important else 0.5,
                zorder=3,
            )
            ax.scatter(history[-1, 0], history[-1, 1], color="black", s=18 if important else 6, zorder=4)
        if i == focal and len(history):
            ax.scatter(history[-1, 0], history[-1, 1], marker="o", s=140, facecolors="none", edgecolors="red", lw=1.5, zorder=8)
            ax.annotate("focal", history[-1], xytext=(-28, 6), textcoords="offset points", color="red", fontsize=8, zorder=8)
        future = tracks.position[i, h:][tracks.valid[i, h:]]
        if len(future) and important:  # under the modes, so that a mode on the truth stays visible
            ax.plot(future[:, 0], future[:, 1], color="red", lw=1.8, ls=(0, (3, 1.5)), zorder=4.5)
            ax.scatter(future[-1, 0], future[-1, 1], marker="x", color="red", s=40, lw=1.2, zorder=4.5)

    num_modes, labels = 0, []  # labels: display positions of the probability labels drawn
    for prediction in predictions.values():
        order = np.argsort(-prediction.probabilities)  # rank 1 first, drawn last (on top)
        num_modes = max(num_modes, len(order))
        for rank in reversed(range(len(order))):
            mode = order[rank]
            path = prediction.trajectories[mode]
            colour = MODE_COLOURS[rank % len(MODE_COLOURS)]
            ax.plot(path[:, 0], path[:, 1], color=colour, lw=2.2 if rank == 0 else 1.3, zorder=5 + (rank == 0))
            ax.scatter(path[-1, 0], path[-1, 1], color=colour, s=20, zorder=6)
        for rank, mode in enumerate(order):  # labels in rank order: the most probable mode's label comes first
            end, p = prediction.trajectories[mode, -1], float(prediction.probabilities[mode])
            if p >= LABELLED_PROBABILITY and _free_spot(ax, end, labels):
                colour = MODE_COLOURS[rank % len(MODE_COLOURS)]
                ax.annotate(f"{p:.2f}", end, xytext=(4, -3), textcoords="offset points", color=colour, fontsize=7, zorder=7)
    return num_modes


def _free_spot(ax, point: np.ndarray, taken: list[np.ndarray]) -> bool:
    """Whether a label at `point` (data coordinates) overlaps no label in `taken` (display coordinates, boxes of
    LABEL_BOX_PX); if so, it is added to `taken`."""
    here = ax.transData.transform(point)
    if any(np.all(np.abs(here - other) < LABEL_BOX_PX) for other in taken):
        return False
    taken.append(here)
    return True


def plot_scenario(
    scenario: Scenario,
    out_path,
    predictions: dict[str, Prediction] | None = None,
    view_radius_m: float = 60.0,
    title: str | None = None,
) -> None:
    """Draw `scenario` (and optional predictions by track id) to a PNG at `out_path`: one panel per
    predicted target (up to MAX_PANELS; more share one view that fits them all)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.lines import Line2D
        from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar
    except ImportError:
        raise SystemExit("plotting needs matplotlib: pip install -e '.[plot]'") from None

    predictions = predictions or {}
    panels = [{t: p} for t, p in predictions.items()] if 1 < len(predictions) <= MAX_PANELS else [predictions]
    fig, axes = plt.subplots(1, len(panels), figsize=(7 * len(panels) + 1.5, 7), dpi=110, squeeze=False)
    for ax, focus in zip(axes[0], panels):
        low, high = _view(scenario, focus, view_radius_m)  # the view first: label spacing is measured in it
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(low[1], high[1])
        ax.set_aspect("equal")
        num_modes = _draw_scene(ax, scenario, predictions)
        ax.set_xlim(low[0], high[0])  # drawing must not widen the view
        ax.set_ylim(low[1], high[1])
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        span = high[0] - low[0]
        bar = 5.0 if span <= 60 else 10.0 if span <= 150 else 50.0
        ax.add_artist(
            AnchoredSizeBar(ax.transData, bar, f"{bar:.0f} m", "lower right", pad=0.5, frameon=False, size_vertical=span / 400)
        )
        legend = [
            Line2D([], [], color="0.6", lw=0.8, ls="--", label="lane centerline"),
            Line2D([], [], color="0.85", lw=0.8, label="lane boundary"),
            Line2D([], [], color="black", lw=2, label="observed history"),
            Line2D([], [], color="red", lw=1.8, ls=(0, (3, 1.5)), marker="x", label="ground-truth future"),
        ]
        legend += [
            Line2D(
                [],
                [],
                color=MODE_COLOURS[r % len(MODE_COLOURS)],
                lw=2.2 if r == 0 else 1.3,
                label=f"mode ranked {r + 1}" + (" (most probable)" if r == 0 else ""),
            )
            for r in range(num_modes)
        ]
        if ax is axes[0][-1]:  # one legend, beside the last panel
            ax.legend(handles=legend, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
        if len(panels) > 1:
            ax.set_title(f"target {next(iter(focus))}; labels: mode probabilities", fontsize=9)
    tracks = scenario.tracks
    categories = int((tracks.categories == FOCAL_CATEGORY).sum())
    fig.suptitle(
        title
        or f"{scenario.scenario_id}  ({tracks.num_tracks} tracks, {categories} focal, "
        f"{len(scenario.lane_map.lanes)} lanes, {len(predictions)} predicted)",
        fontsize=9,
    )
    fig.savefig(out_path, bbox_inches="tight")
    plt.close(fig)
