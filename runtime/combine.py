"""Several small scenes in one 32-agent graph call, with the same answers as separate calls.

Inside the graph a target attends only to agents within MAP_RADIUS_M of it and selects
only lane segments within MAP_RADIUS_M (see docs/contract.md). Scenes laid side by side
along x, with more than that radius between their extents, therefore cannot see each
other: each keeps exactly the agents and segments it had alone. This is how the server
batches concurrent requests that use only a few of the 32 agent slots.

Each scene keeps its own packing frame, shifted by `Placement.shift`; the layout is
centred on 0 so coordinates stay small (float32 resolves 0.2 mm at 2 km).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from macformer.runtime.contract import MAP_RADIUS_M, NUM_AGENTS, NUM_LANE_SLOTS
from macformer.runtime.packing import PackedBatch

GAP_M = 2 * MAP_RADIUS_M  # free space between neighbouring scenes' extents (more than the radius)


def slots_used(batch: PackedBatch) -> tuple[int, int]:
    """(agent slots, lane slots) a packed batch fills; both are filled from slot 0."""
    return int((batch.track_index >= 0).sum()), int((batch.lane_segment_index >= 0).sum())


def fits(batches: list[PackedBatch], extra: PackedBatch) -> bool:
    """Whether `extra` still fits beside `batches` in one graph call."""
    agents, lanes = slots_used(extra)
    for batch in batches:
        a, s = slots_used(batch)
        agents, lanes = agents + a, lanes + s
    return agents <= NUM_AGENTS and lanes <= NUM_LANE_SLOTS


@dataclass
class Placement:
    """Where one scene sits in a combined call."""

    agents: slice  # its agent slots in the call
    shift: np.ndarray  # [2] added to its packing-frame x, y
    targets: np.ndarray  # [agents] bool: which of them are predicted (the other rows are zeros)


def _x_extent(batch: PackedBatch) -> tuple[float, float]:
    xs = np.concatenate([batch.agent_history[..., 0][batch.agent_valid], batch.lane_points[..., 0][batch.lane_valid], [0.0]])
    return float(xs.min()), float(xs.max())


def combine(batches: list[PackedBatch]) -> tuple[dict[str, np.ndarray], list[Placement]]:
    """Graph inputs holding every batch's filled slots, and where each one went.

    The batches must fit together (`fits`). Outputs of scene i are read from
    `placements[i].agents`, minus `placements[i].shift`, plus `batches[i].origin`.
    """
    first = batches[0]
    inputs = {name: np.zeros_like(value) for name, value in first.graph_inputs().items()}
    extents = [_x_extent(batch) for batch in batches]
    cursor, shifts = 0.0, []
    for low, high in extents:
        shifts.append(cursor - low)  # this scene's leftmost point lands on the cursor
        cursor += (high - low) + GAP_M
    centre = (cursor - GAP_M) / 2
    placements, agent_start, lane_start = [], 0, 0
    for batch, shift_x in zip(batches, shifts):
        shift = np.array([shift_x - centre, 0.0])
        agents, lanes = slots_used(batch)
        history = batch.agent_history[:agents].copy()  # [a, h, 5]
        history[..., :2] += np.where(batch.agent_valid[:agents, :, None], shift, 0.0).astype(history.dtype)
        points = batch.lane_points[:lanes].copy()  # [s, P_m, 15]
        points[..., :2] += np.where(batch.lane_valid[:lanes, :, None], shift, 0.0).astype(points.dtype)
        inputs["agent_history"][agent_start : agent_start + agents] = history
        inputs["agent_valid"][agent_start : agent_start + agents] = batch.agent_valid[:agents]
        inputs["target_mask"][agent_start : agent_start + agents] = batch.is_target[:agents]
        inputs["lane_points"][lane_start : lane_start + lanes] = points
        inputs["lane_valid"][lane_start : lane_start + lanes] = batch.lane_valid[:lanes]
        placements.append(Placement(slice(agent_start, agent_start + agents), shift, batch.is_target[:agents].copy()))
        agent_start, lane_start = agent_start + agents, lane_start + lanes
    return inputs, placements


def split(outputs: list[np.ndarray], placements: list[Placement]) -> list[list[np.ndarray]]:
    """Combined graph outputs -> each scene's outputs in its own packing frame, padded to 32 slots."""
    trajectories, probabilities = outputs  # [32, K, f, 2], [32, K]
    scenes = []
    for placement in placements:
        n = placement.agents.stop - placement.agents.start
        own_trajectories = np.zeros_like(trajectories)
        own_probabilities = np.zeros_like(probabilities)
        moved = trajectories[placement.agents] - placement.shift.astype(trajectories.dtype)  # [n, K, f, 2]
        own_trajectories[:n] = np.where(placement.targets[:, None, None, None], moved, 0.0)
        own_probabilities[:n] = probabilities[placement.agents]
        scenes.append([own_trajectories, own_probabilities])
    return scenes
