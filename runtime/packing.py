"""Scenario window -> fixed-size 32-agent batches in the contract's layout.

This is all the runtime does before the graph: choose which agents fill the 32 slots
(targets first, then the nearest others), choose the lane-segment pool they share, move
everything into a packing frame centred on the first target (float64 arithmetic, then
float32, so large world coordinates lose no precision), and pad with masks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from macformer.data.errors import ScenarioError
from macformer.data.scenario import FOCAL_CATEGORY, SCORED_CATEGORY, Scenario
from macformer.runtime.contract import (
    AGENT_STATE,
    MAP_RADIUS_M,
    NUM_AGENTS,
    NUM_LANE_SLOTS,
    NUM_POINT_ATTRIBUTES,
    POINTS_PER_SEGMENT,
)
from macformer.runtime.lanes import LaneSegments, segment_lanes, select_pool
from macformer.runtime.reference_geometry import latest_observed_step


@dataclass
class PackedBatch:
    """One 32-agent graph call (inputs) plus what is needed to read its outputs."""

    agent_history: np.ndarray  # [32, h, 5] AGENT_STATE, packing frame
    agent_valid: np.ndarray  # [32, h] bool
    lane_points: np.ndarray  # [S, P_m, 15] POINT_ATTRIBUTES, packing frame
    lane_valid: np.ndarray  # [S, P_m] bool
    agent_future: np.ndarray  # [32, f, 5] ground truth where the window has it, packing frame
    future_valid: np.ndarray  # [32, f] bool
    origin: np.ndarray  # [2] float64: world position of the packing frame's origin
    track_index: np.ndarray  # [32] int64: row in scenario.tracks, -1 for an empty slot
    is_target: np.ndarray  # [32] bool: slots whose predictions were asked for
    lane_segment_index: np.ndarray  # [S] int64: row in the map's LaneSegments, -1 for empty

    def scene_inputs(self) -> dict[str, np.ndarray]:
        """The scene arrays, in the PyTorch model's argument order (it takes target slots apart)."""
        return {
            "agent_history": self.agent_history,
            "agent_valid": self.agent_valid,
            "lane_points": self.lane_points,
            "lane_valid": self.lane_valid,
        }

    def graph_inputs(self) -> dict[str, np.ndarray]:
        """The contract's inputs: the scene plus which slots to predict (the others are context only)."""
        return {**self.scene_inputs(), "target_mask": self.is_target}


def observed_tracks(window: Scenario) -> np.ndarray:
    """Indices of tracks with at least one observed history step (the only ones usable)."""
    return np.flatnonzero(window.tracks.valid[:, : window.num_observed].any(axis=1))


def default_targets(window: Scenario) -> list[str]:
    """Focal track first, then scored tracks (AV2 categories 3 and 2) that were observed."""
    tracks = window.tracks
    usable = observed_tracks(window)
    ranked = sorted(
        (i for i in usable if tracks.categories[i] in (FOCAL_CATEGORY, SCORED_CATEGORY)),
        key=lambda i: -tracks.categories[i],  # stable: file order within a category
    )
    if not ranked:  # no labels (e.g. API input): every observed agent is a target
        ranked = list(usable)
    return [tracks.ids[i] for i in ranked]


def last_observed_position(window: Scenario) -> np.ndarray:
    """[N, 2] each track's position at its latest observed history step (0 if none)."""
    valid = window.tracks.valid[:, : window.num_observed]
    last = latest_observed_step(valid)  # [N]
    position = window.tracks.position[np.arange(len(last)), last]
    return np.where(valid.any(1)[:, None], position, 0.0)


def _state(window: Scenario, steps: slice) -> np.ndarray:
    """[N, t, 5] AGENT_STATE of all tracks over `steps`, world frame."""
    tracks = window.tracks
    return np.concatenate([tracks.position[:, steps], tracks.heading[:, steps, None], tracks.velocity[:, steps]], axis=-1)


def pack_batches(
    window: Scenario,
    targets: list[str] | None = None,
    segments: LaneSegments | None = None,
    dtype=np.float32,
) -> list[PackedBatch]:
    """Pack a protocol window (see `cut_window`) into as many 32-agent batches as needed.

    targets: track ids to predict, in order (default: `default_targets`). More than 32
    targets are split into consecutive groups of 32. Free slots of a batch are filled with
    the nearest other observed agents within MAP_RADIUS_M of one of its targets.
    segments: the map's `segment_lanes` result, if already computed (it depends only on
    the map, so callers with a fixed map compute it once).
    """
    tracks = window.tracks
    h = window.num_observed
    usable = observed_tracks(window)
    targets = default_targets(window) if targets is None else list(targets)
    if not targets:
        raise ScenarioError("targets", "the scenario has no observed agent to predict")
    target_index = []
    usable_set = set(usable.tolist())
    for track_id in targets:
        if track_id not in tracks.ids:
            raise ScenarioError("targets", f"{track_id!r} is not a track of the scenario")
        i = tracks.index(track_id)
        if i not in usable_set:
            raise ScenarioError("targets", f"{track_id!r} has no observed step in the history window, so it cannot be predicted")
        target_index.append(i)
    if len(set(target_index)) != len(target_index):
        raise ScenarioError("targets", "a track id is listed more than once")
    segments = segment_lanes(window.lane_map) if segments is None else segments

    current = last_observed_position(window)  # [N, 2]
    history = _state(window, slice(0, h))  # [N, h, 5]
    future = _state(window, slice(h, None))  # [N, f, 5]
    batches = []
    for start in range(0, len(target_index), NUM_AGENTS):
        chosen = target_index[start : start + NUM_AGENTS]
        others = np.setdiff1d(usable, chosen)
        if len(others) and len(chosen) < NUM_AGENTS:
            distance = np.linalg.norm(current[others][:, None] - current[chosen][None], axis=-1).min(1)  # [n_others]
            order = np.argsort(distance, kind="stable")
            order = order[distance[order] <= MAP_RADIUS_M]
            chosen = chosen + others[order[: NUM_AGENTS - len(chosen)]].tolist()
        batches.append(
            _pack_one(
                window, np.array(chosen), len(target_index[start : start + NUM_AGENTS]), history, future, current, segments, dtype
            )
        )
    return batches


def _pack_one(window, chosen, num_targets, history, future, current, segments, dtype) -> PackedBatch:
    n = len(chosen)
    h = window.num_observed
    f = window.num_timesteps - h
    valid_history = window.tracks.valid[chosen, :h]
    valid_future = window.tracks.valid[chosen, h:]
    origin = current[chosen[0]].copy()  # float64 world position of the first target

    def to_packing_frame(state: np.ndarray, valid: np.ndarray) -> np.ndarray:
        moved = state.copy()
        moved[..., :2] -= origin
        return np.where(valid[..., None], moved, 0.0)

    agent_history = np.zeros((NUM_AGENTS, h, len(AGENT_STATE)), dtype)
    agent_valid = np.zeros((NUM_AGENTS, h), bool)
    agent_future = np.zeros((NUM_AGENTS, f, len(AGENT_STATE)), dtype)
    future_valid = np.zeros((NUM_AGENTS, f), bool)
    agent_history[:n] = to_packing_frame(history[chosen], valid_history)
    agent_valid[:n] = valid_history
    agent_future[:n] = to_packing_frame(future[chosen], valid_future)
    future_valid[:n] = valid_future

    pool = select_pool(segments, current[chosen], MAP_RADIUS_M, NUM_LANE_SLOTS)  # [S'] nearest first
    lane_points = np.zeros((NUM_LANE_SLOTS, POINTS_PER_SEGMENT, NUM_POINT_ATTRIBUTES), dtype)
    lane_valid = np.zeros((NUM_LANE_SLOTS, POINTS_PER_SEGMENT), bool)
    points = segments.points[pool].copy()  # [S', P_m, 15]
    points[..., :2] -= origin  # x, y; the directions are unchanged by a shift
    lane_points[: len(pool)] = np.where(segments.valid[pool][..., None], points, 0.0)
    lane_valid[: len(pool)] = segments.valid[pool]

    track_index = np.full(NUM_AGENTS, -1, np.int64)
    track_index[:n] = chosen
    is_target = np.zeros(NUM_AGENTS, bool)
    is_target[:num_targets] = True
    lane_segment_index = np.full(NUM_LANE_SLOTS, -1, np.int64)
    lane_segment_index[: len(pool)] = pool
    return PackedBatch(
        agent_history,
        agent_valid,
        lane_points,
        lane_valid,
        agent_future,
        future_valid,
        origin,
        track_index,
        is_target,
        lane_segment_index,
    )
