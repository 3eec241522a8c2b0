"""Numpy reference of the agent-centric geometry the model computes from the graph inputs.

The PyTorch model (and so the exported ONNX graph) implements exactly these functions;
tests compare the two. Notation: B = 32 agents (each one is a target with its own
frame), A = the same 32 agents seen as context, S = lane slots in the pool, k = N_m
segments per agent, P = P_m points per segment, T = timesteps.

Agent frame of agent b: origin at its latest observed position, x axis along its heading
at that step (the paper's agent-centric normalisation).
"""

from __future__ import annotations

import numpy as np

from macformer.runtime.contract import FRAME_DEPENDENT_ATTRIBUTES, MAP_RADIUS_M, SEGMENTS_PER_AGENT


def latest_observed_step(valid: np.ndarray) -> np.ndarray:
    """[N] index of each row's last True in valid [N, h] (0 for a row with none)."""
    return valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)


def agent_frames(agent_history: np.ndarray, agent_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """origin [B, 2] and heading [B] of each agent's frame (zeros for an empty slot).

    agent_history: [B, h, 5]; agent_valid: [B, h].
    """
    last = latest_observed_step(agent_valid)  # [B]
    state = agent_history[np.arange(len(last)), last]  # [B, 5]
    has_history = agent_valid.any(axis=1)
    return np.where(has_history[:, None], state[:, :2], 0.0), np.where(has_history, state[:, 2], 0.0)


def _rotation(heading: np.ndarray, ndim: int) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin of `heading` [B] shaped to broadcast against a [B, ..., 2] array of `ndim` dims."""
    shape = (len(heading),) + (1,) * (ndim - 2)
    return np.cos(heading).reshape(shape), np.sin(heading).reshape(shape)


def rotate_into(vectors: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Vectors [B, ..., 2] expressed in the frames rotated by `heading` [B]."""
    c, s = _rotation(heading, vectors.ndim)
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1)


def to_frame(points: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Points [B, ..., 2] (packing frame) -> agent frames given by origin [B, 2], heading [B]."""
    shift = origin.reshape((len(origin),) + (1,) * (points.ndim - 2) + (2,))
    return rotate_into(points - shift, heading)


def from_frame(points: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Inverse of `to_frame`: agent-frame points [B, ..., 2] -> packing frame."""
    c, s = _rotation(heading, points.ndim)
    x, y = points[..., 0], points[..., 1]
    shift = origin.reshape((len(origin),) + (1,) * (points.ndim - 2) + (2,))
    return np.stack([c * x - s * y, s * x + c * y], axis=-1) + shift


def agent_motion(agent_history: np.ndarray, agent_valid: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """[B, A, h, 5] motion [x, y, cos a, sin a, v] of every agent in every agent's frame.

    Unobserved steps, and every row of an empty slot b, are zero (the model also gets the mask).
    """
    num = len(origin)
    xy = to_frame(np.broadcast_to(agent_history[None, :, :, :2], (num,) + agent_history.shape[:2] + (2,)), origin, heading)
    relative_heading = agent_history[None, :, :, 2] - heading[:, None, None]  # [B, A, h]
    speed = np.broadcast_to(np.linalg.norm(agent_history[:, :, 3:5], axis=-1), relative_heading.shape)
    motion = np.concatenate(
        [xy, np.cos(relative_heading)[..., None], np.sin(relative_heading)[..., None], speed[..., None]], axis=-1
    )  # [B, A, h, 5]
    present = agent_valid.any(axis=1)  # [B] viewers that exist
    return np.where(agent_valid[None, :, :, None] & present[:, None, None, None], motion, 0.0)


def context_agents(origin: np.ndarray, present: np.ndarray, radius: float = MAP_RADIUS_M) -> np.ndarray:
    """[B, A] the agents each agent b attends to: observed, and within `radius` of b (latest positions).

    Training samples only ever hold agents within this radius of their target, so joint
    prediction keeps the same neighbourhood; it also makes scenes that lie farther apart
    than the radius independent inside one graph call (the server's dynamic batching).
    """
    distance = np.linalg.norm(origin[None, :, :] - origin[:, None, :], axis=-1)  # [B, A]
    return present[None, :] & (distance <= radius)


def select_segments(
    lane_points: np.ndarray,
    lane_valid: np.ndarray,
    origin: np.ndarray,
    present: np.ndarray,
    k: int = SEGMENTS_PER_AGENT,
    radius: float = MAP_RADIUS_M,
) -> tuple[np.ndarray, np.ndarray]:
    """The k pool segments nearest to each agent: index [B, k] into the pool, selected [B, k].

    Distance = closest valid point of the segment to the agent's origin; segments beyond
    `radius`, empty lane slots, and everything of an absent agent (`present` [B] False)
    are returned but not selected.
    """
    diff = lane_points[None, :, :, :2] - origin[:, None, None, :]  # [B, S, P, 2]
    distance = np.where(lane_valid[None], np.linalg.norm(diff, axis=-1), np.inf).min(axis=2)  # [B, S]
    index = np.argsort(distance, axis=1, kind="stable")[:, :k]  # [B, k]
    selected = (np.take_along_axis(distance, index, axis=1) <= radius) & present[:, None]
    return index, selected


def map_features(
    lane_points: np.ndarray,
    lane_valid: np.ndarray,
    index: np.ndarray,
    selected: np.ndarray,
    origin: np.ndarray,
    heading: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Each agent's k segments in its frame: points [B, k, P, 15], valid [B, k, P]."""
    points = lane_points[index].copy()  # [B, k, P, 15]
    valid = lane_valid[index] & selected[..., None]  # [B, k, P]
    points[..., 0:2] = to_frame(points[..., 0:2], origin, heading)
    points[..., 2:FRAME_DEPENDENT_ATTRIBUTES] = rotate_into(points[..., 2:FRAME_DEPENDENT_ATTRIBUTES], heading)
    return np.where(valid[..., None], points, 0.0), valid


def relative_motions(
    positions: np.ndarray, valid: np.ndarray, segment_xy: np.ndarray, segment_valid: np.ndarray, heading: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's phi: vector from the closest point of each segment to the agent, per step.

    positions [B, T, 2] and segment_xy [B, k, P, 2] in one common frame (the packing
    frame); valid [B, T]; segment_valid [B, k, P]. The vector is expressed in each agent's
    frame (`heading` [B]) as [dist, cos beta, sin beta]; returns it [B, k, T, 3] with its
    mask [B, k, T] (step observed and segment present).
    """
    diff = positions[:, None, :, None, :] - segment_xy[:, :, None, :, :]  # [B, k, T, P, 2]
    distance = np.where(segment_valid[:, :, None, :], np.linalg.norm(diff, axis=-1), np.inf)  # [B, k, T, P]
    closest = np.argmin(distance, axis=-1)  # [B, k, T]
    vector = np.take_along_axis(diff, closest[..., None, None], axis=3)[..., 0, :]  # [B, k, T, 2]
    vector = rotate_into(vector, heading)
    length = np.linalg.norm(vector, axis=-1)  # [B, k, T]
    safe = np.maximum(length, 1e-9)
    direction = np.where(length[..., None] > 1e-9, vector / safe[..., None], np.array([1.0, 0.0]))
    mask = valid[:, None, :] & segment_valid.any(axis=-1)[:, :, None]  # [B, k, T]
    out = np.concatenate([length[..., None], direction], axis=-1)
    return np.where(mask[..., None], out, 0.0), mask


def agent_centric_features(
    agent_history: np.ndarray, agent_valid: np.ndarray, lane_points: np.ndarray, lane_valid: np.ndarray
) -> dict:
    """Everything the encoder sees, from the four scene inputs of the graph (see contract.input_specs)."""
    origin, heading = agent_frames(agent_history, agent_valid)
    present = agent_valid.any(axis=1)  # [B]
    index, selected = select_segments(lane_points, lane_valid, origin, present)
    map_points, map_valid = map_features(lane_points, lane_valid, index, selected, origin, heading)
    segment_xy = lane_points[index][..., :2]  # [B, k, P, 2] packing frame
    relative, relative_valid = relative_motions(agent_history[..., :2], agent_valid, segment_xy, map_valid, heading)
    return {
        "origin": origin,  # [B, 2]
        "heading": heading,  # [B]
        "context_agents": context_agents(origin, present),  # [B, A]
        "motion": agent_motion(agent_history, agent_valid, origin, heading),  # [B, A, h, 5]
        "segment_index": index,  # [B, k]
        "map_points": map_points,  # [B, k, P, 15]
        "map_valid": map_valid,  # [B, k, P]
        "relative_motion": relative,  # [B, k, h, 3]
        "relative_valid": relative_valid,  # [B, k, h]
    }
