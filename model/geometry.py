"""The agent-centric geometry in torch, inside the model (and so inside the ONNX graph).

A port of `macformer.runtime.reference_geometry` (the numpy reference; tests compare the two) with
one more leading axis G for a batch of scenes: the numpy reference's [B, ...] is
[G, B, ...] here (G = 1 in the exported graph). Only ops that export to ONNX and run in
onnxruntime: TopK, Gather, ArgMin, arithmetic.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from macformer.data.scenario import TIMESTEP_S
from macformer.evaluation.baselines import KINEMATIC_MODES
from macformer.runtime.contract import FRAME_DEPENDENT_ATTRIBUTES, MAP_RADIUS_M, POINT_ATTRIBUTE_INDEX
from macformer.thresholds import STANDING_SPEED_MPS


def _lead(values: Tensor, ndim: int) -> Tensor:
    """values [G, B] (or [G, B, 2]: pass the vector axis along) shaped to broadcast over ndim dims."""
    if values.dim() == 2:
        return values.reshape(values.shape + (1,) * (ndim - 3))
    return values.reshape(values.shape[:2] + (1,) * (ndim - 3) + (values.shape[2],))


def latest_state(agent_history: Tensor, agent_valid: Tensor) -> tuple[Tensor, Tensor]:
    """Each agent's last observed step [G, B] (-1 if never observed) and its state there [G, B, 5]
    (step 0's if never observed), from agent_history [G, B, h, 5] and agent_valid [G, B, h]."""
    steps = torch.arange(agent_valid.shape[-1], device=agent_valid.device)
    last = torch.where(agent_valid, steps, -1).max(dim=-1).values  # [G, B]
    index = last.clamp(min=0)[..., None, None].expand(-1, -1, 1, agent_history.shape[-1])
    return last, torch.gather(agent_history, 2, index)[:, :, 0]


def agent_frames(agent_history: Tensor, agent_valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """origin [G, B, 2], heading [G, B], present [G, B] from agent_history [G, B, h, 5], agent_valid [G, B, h]."""
    last, state = latest_state(agent_history, agent_valid)  # [G, B], [G, B, 5]
    present = last >= 0
    origin = state[..., :2].masked_fill(~present[..., None], 0.0)
    heading = state[..., 2].masked_fill(~present, 0.0)
    return origin, heading, present


def rotate_into(vectors: Tensor, heading: Tensor) -> Tensor:
    """Vectors [G, B, ..., 2] in the frames rotated by heading [G, B]."""
    c, s = _lead(torch.cos(heading), vectors.dim()), _lead(torch.sin(heading), vectors.dim())
    x, y = vectors[..., 0], vectors[..., 1]
    return torch.stack([c * x + s * y, -s * x + c * y], dim=-1)


def to_frame(points: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    return rotate_into(points - _lead(origin, points.dim()), heading)


def from_frame(points: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    c, s = _lead(torch.cos(heading), points.dim()), _lead(torch.sin(heading), points.dim())
    x, y = points[..., 0], points[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], dim=-1) + _lead(origin, points.dim())


def agent_motion(agent_history: Tensor, agent_valid: Tensor, origin: Tensor, heading: Tensor, present: Tensor) -> Tensor:
    """[G, B, A, h, 5] motion [x, y, cos a, sin a, v] of every agent a in every agent b's frame."""
    num = origin.shape[1]
    xy = agent_history[:, None, :, :, :2].expand(-1, num, -1, -1, -1)  # [G, B, A, h, 2]
    xy = to_frame(xy, origin, heading)
    relative_heading = agent_history[:, None, :, :, 2] - heading[:, :, None, None]  # [G, B, A, h]
    speed = torch.linalg.vector_norm(agent_history[..., 3:5], dim=-1)[:, None].expand_as(relative_heading)
    motion = torch.cat(
        [xy, torch.cos(relative_heading)[..., None], torch.sin(relative_heading)[..., None], speed[..., None]], dim=-1
    )
    mask = agent_valid[:, None, :, :, None] & present[:, :, None, None, None]
    return motion.masked_fill(~mask, 0.0)


def context_agents(origin: Tensor, present: Tensor, target_origin: Tensor, radius: float = MAP_RADIUS_M) -> Tensor:
    """[G, Bt, A] the agents each target attends to: observed and within `radius` of it.

    origin [G, A, 2], present [G, A] of every agent; target_origin [G, Bt, 2].
    """
    distance = torch.linalg.vector_norm(origin[:, None, :, :] - target_origin[:, :, None, :], dim=-1)  # [G, Bt, A]
    return present[:, None, :] & (distance <= radius)


def select_segments(
    lane_points: Tensor, lane_valid: Tensor, origin: Tensor, present: Tensor, k: int, radius: float = MAP_RADIUS_M
) -> tuple[Tensor, Tensor]:
    """index [G, B, k] of each agent's k nearest pool segments, and selected [G, B, k].

    lane_points [G, S, P, 15], lane_valid [G, S, P], origin [G, B, 2], present [G, B].
    """
    diff = lane_points[:, None, :, :, :2] - origin[:, :, None, None, :]  # [G, B, S, P, 2]
    distance = torch.linalg.vector_norm(diff, dim=-1).masked_fill(~lane_valid[:, None], float("inf")).amin(dim=-1)  # [G, B, S]
    k = min(k, distance.shape[-1])  # a trimmed pool (training batches) may hold fewer than k slots
    nearest, index = torch.topk(distance, k, dim=-1, largest=False, sorted=True)  # [G, B, k]
    return index, (nearest <= radius) & present[..., None]


def gather_segments(lane_points: Tensor, lane_valid: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
    """points [G, B, k, P, 15] and valid [G, B, k, P] of the pool slots in index [G, B, k]."""
    g, s = lane_points.shape[:2]
    flat = index + (torch.arange(g, device=index.device) * s)[:, None, None]  # slot in the flattened pools
    return lane_points.reshape((g * s,) + lane_points.shape[2:])[flat], lane_valid.reshape(g * s, -1)[flat]


def map_features(
    lane_points: Tensor, lane_valid: Tensor, index: Tensor, selected: Tensor, origin: Tensor, heading: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """points [G, B, k, P, 15] in each agent's frame, valid [G, B, k, P], xy [G, B, k, P, 2] packing frame."""
    points, valid = gather_segments(lane_points, lane_valid, index)
    valid = valid & selected[..., None]
    xy = points[..., 0:2]
    local = torch.cat(
        [
            to_frame(xy, origin, heading),
            rotate_into(points[..., 2:FRAME_DEPENDENT_ATTRIBUTES], heading),
            points[..., FRAME_DEPENDENT_ATTRIBUTES:],
        ],
        dim=-1,
    )
    return local.masked_fill(~valid[..., None], 0.0), valid, xy


def relative_motions(
    positions: Tensor, valid: Tensor, segment_xy: Tensor, segment_valid: Tensor, heading: Tensor
) -> tuple[Tensor, Tensor]:
    """The paper's phi: [G, B, k, T, 3] = [dist, cos beta, sin beta] and its mask [G, B, k, T].

    positions [G, B, T, 2], segment_xy [G, B, k, P, 2] in the packing frame; the vector from
    each segment's closest point to the agent is expressed in the agent's frame.
    """
    diff = positions[:, :, None, :, None, :] - segment_xy[:, :, :, None, :, :]  # [G, B, k, T, P, 2]
    distance = torch.linalg.vector_norm(diff, dim=-1).masked_fill(
        ~segment_valid[:, :, :, None, :], float("inf")
    )  # [G, B, k, T, P]
    closest = distance.argmin(dim=-1)  # [G, B, k, T]
    vector = torch.gather(diff, 4, closest[..., None, None].expand(-1, -1, -1, -1, 1, 2))[..., 0, :]  # [G, B, k, T, 2]
    vector = rotate_into(vector, heading)
    length = torch.linalg.vector_norm(vector, dim=-1)  # [G, B, k, T]
    unit_x = torch.tensor([1.0, 0.0], dtype=vector.dtype, device=vector.device)
    direction = torch.where(length[..., None] > 1e-9, vector / length.clamp(min=1e-9)[..., None], unit_x)
    mask = valid[:, :, None, :] & segment_valid.any(dim=-1)[..., None]
    out = torch.cat([length[..., None], direction], dim=-1)
    return out.masked_fill(~mask[..., None], 0.0), mask


# Yaw rate as baseline:cv6 measures it: the heading change over the last second of observed
# frames, zero below 1 m/s, clipped to 0.5 rad/s.
YAW_RATE_WINDOW_STEPS, YAW_RATE_MIN_SPEED_MPS, MAX_YAW_RATE = 10, 1.0, 0.5


def kinematic_rollouts(
    target_history: Tensor, target_valid: Tensor, heading: Tensor, modes: tuple, future: int, timestep_s: float
) -> tuple[Tensor, Tensor]:
    """Each target's kinematic rollouts [G, B, M, f, 2] and velocity [G, B, 2], in its own frame.

    target_history [G, B, h, 5] (packing frame: x, y, heading, vx, vy), target_valid [G, B, h],
    heading [G, B] of each target's frame; modes: M tuples (acceleration m/s^2, yaw-rate
    offset rad/s, whether to add the observed yaw rate), as baseline:cv6's. Mode (0, 0,
    False) is constant velocity, exactly baseline:cv. Rollouts start at the last observed
    step, so a target last seen before the prediction time is extrapolated over the gap.
    A target never observed gets zeros.
    """
    h = target_valid.shape[-1]
    steps = torch.arange(h, device=target_valid.device)
    last, state = latest_state(target_history, target_valid)  # [G, B], [G, B, 5]
    velocity = rotate_into(state[..., 3:5], heading)  # [G, B, 2] in the target's frame
    speed = torch.linalg.vector_norm(velocity, dim=-1)  # [G, B]
    direction = torch.where(speed > STANDING_SPEED_MPS, torch.atan2(velocity[..., 1], velocity[..., 0]), torch.zeros_like(speed))
    # Observed yaw rate: from the oldest observed frame within the last second.
    recent = target_valid & (steps >= (last - YAW_RATE_WINDOW_STEPS)[..., None])  # [G, B, h]
    first = torch.argmax(recent.to(torch.int32), dim=-1)  # [G, B]
    turned = state[..., 2] - torch.gather(target_history[..., 2], 2, first[..., None])[..., 0]
    turned = torch.atan2(torch.sin(turned), torch.cos(turned))
    elapsed = (last - first).to(speed.dtype) * timestep_s
    yaw_rate = torch.where(elapsed > 0, turned / elapsed.clamp(min=1e-9), torch.zeros_like(speed))
    yaw_rate = torch.where(speed > YAW_RATE_MIN_SPEED_MPS, yaw_rate.clamp(-MAX_YAW_RATE, MAX_YAW_RATE), torch.zeros_like(speed))
    acceleration, yaw_offset, observed_yaw = (
        torch.tensor([m[i] for m in modes], dtype=speed.dtype, device=speed.device) for i in range(3)
    )  # [M] each
    mode_yaw = yaw_rate[..., None] * observed_yaw + yaw_offset  # [G, B, M]
    # Integrated on one grid of timesteps from the earliest possible last observation (step 0)
    # to the horizon, then read at each target's own future steps: exact over any gap.
    fine = torch.arange(1, h + future, device=speed.device, dtype=speed.dtype) * timestep_s  # [F = h - 1 + f]
    mode_speed = (speed[..., None, None] + acceleration[:, None] * fine).clamp(min=0.0)  # [G, B, M, F]
    mode_heading = direction[..., None, None] + mode_yaw[..., None] * fine  # [G, B, M, F]
    moves = torch.stack([torch.cos(mode_heading), torch.sin(mode_heading)], dim=-1) * (mode_speed * timestep_s)[..., None]
    paths = torch.cumsum(moves, dim=-2)  # [G, B, M, F, 2]
    index = (h - 1 - last.clamp(min=0))[..., None] + torch.arange(future, device=speed.device)  # [G, B, f] into the grid
    index = index[:, :, None, :, None].expand(-1, -1, paths.shape[2], -1, 2)
    unseen = (last < 0)[..., None]
    return torch.gather(paths, 3, index).masked_fill(unseen[..., None, None], 0.0), velocity.masked_fill(unseen, 0.0)


# Lane-snapped turn anchors: a rollout steers along the lane points near it (Gaussian weights, SNAP_SIGMA_M) that run
# within SNAP_MAX_ANGLE_RAD of its heading; pure pursuit closes the cross-track error over SNAP_LOOKAHEAD_M. Every
# weight is continuous in the inputs, so float rounding (PyTorch against onnxruntime) cannot flip which lane is followed.
SNAP_SIGMA_M, SNAP_MAX_ANGLE_RAD, SNAP_LOOKAHEAD_M = 2.0, np.pi / 4, 5.0
SNAP_HALF_WEIGHT = 0.1  # the summed point weight at which the lanes and the kinematic turn count equally


GAUSSIAN_CUTOFF = 80.0  # exp(-80) ~ 2e-35: beyond it a lane point's weight is exactly 0


def _gaussian(scaled_squared: Tensor) -> Tensor:
    """exp(-x), exactly 0 beyond GAUSSIAN_CUTOFF: points that far count for nothing either way, and the float32
    denormals of exp's tail make every product with them many times slower on a CPU."""
    return torch.where(scaled_squared < GAUSSIAN_CUTOFF, torch.exp(-scaled_squared), torch.zeros_like(scaled_squared))


def _steps(paths: Tensor) -> tuple[Tensor, Tensor]:
    """Each step's length and heading [..., f] along paths [..., f, 2] that start at the origin."""
    previous = torch.cat([torch.zeros_like(paths[..., :1, :]), paths[..., :-1, :]], dim=-2)
    step = paths - previous  # [..., f, 2]
    return torch.linalg.vector_norm(step, dim=-1), torch.atan2(step[..., 1], step[..., 0])


def _alignment_weight(cos_angle: Tensor) -> Tensor:
    """A lane point's weight for its angle to a heading: 1 running along it, falling to 0 at SNAP_MAX_ANGLE_RAD."""
    min_alignment = float(np.cos(SNAP_MAX_ANGLE_RAD))
    return torch.clamp((cos_angle - min_alignment) / (1 - min_alignment), min=0.0)


# Junction kind "turning" (junction_turns' keep mode with keep_turn_lanes): a rollout whose heading turns left (right) at
# this rate or more takes a junction's left (right) turn lanes, one turning less its straight-on lanes, with a linear
# blend between (continuous in the inputs, as every snapping weight). Lane keeping on an arterial's bends turns at up to
# ~0.05 rad/s; a junction turn at 0.3-0.5 rad/s.
TURNING_YAW_RATE_RAMP = (0.05, 0.15)  # rad/s: the blend starts at the first and is complete at the second


def rollout_yaw_rate(paths: Tensor) -> Tensor:
    """The mean yaw rate [...] in rad/s (left > 0) of rollouts [..., f, 2] that start at the origin."""
    _, step_heading = _steps(paths)  # [..., f]
    turned = step_heading[..., -1] - step_heading[..., 0]
    return torch.atan2(torch.sin(turned), torch.cos(turned)) / (max(paths.shape[-2] - 1, 1) * TIMESTEP_S)


def turning_sides(yaw_rate: Tensor) -> tuple[Tensor, Tensor]:
    """How far a rollout turning at yaw_rate (rad/s, left > 0) counts as turning left and as turning right, each in
    [0, 1] along TURNING_YAW_RATE_RAMP (both 0 for one going straight on); the same shape as yaw_rate each."""
    low, high = TURNING_YAW_RATE_RAMP
    return (torch.clamp((yaw_rate - low) / (high - low), 0.0, 1.0), torch.clamp((-yaw_rate - low) / (high - low), 0.0, 1.0))


def _junction_kind_weights(points: Tensor, kinds: tuple[str, ...], yaw_rate: Tensor) -> Tensor:
    """How much each lane point [G, B, R, MP] of points [G, B, 1, MP, 15] counts inside a junction for rollout r of
    kind `kinds[r]`: "turns_left", "turns_right", "straight" (turning neither way), or "turning" (the kind toward
    which the rollout's own heading turns; yaw_rate [G, B, R] in rad/s, left > 0)."""
    left, right = (points[..., POINT_ATTRIBUTE_INDEX[name]] > 0.5 for name in ("turns_left", "turns_right"))  # [G, B, 1, MP]
    fixed = {"turns_left": left, "turns_right": right, "straight": ~(left | right)}
    fixed = {kind: lanes.to(yaw_rate.dtype) for kind, lanes in fixed.items()}
    columns = []
    for r, kind in enumerate(kinds):
        if kind != "turning":
            columns.append(fixed[kind])
            continue
        toward_left, toward_right = turning_sides(yaw_rate[:, :, r : r + 1, None])  # [G, B, 1, 1] each
        columns.append(
            toward_left * fixed["turns_left"]
            + toward_right * fixed["turns_right"]
            + (1 - toward_left - toward_right) * fixed["straight"]
        )
    return torch.cat(columns, dim=2)


def lane_snapped(
    anchors: Tensor, map_points: Tensor, map_valid: Tensor, junction_lanes: tuple[str, ...]
) -> tuple[Tensor, Tensor]:
    """R kinematic rollouts per target [G, B, R, f, 2] made to follow the target's lanes (the same shape), and how far
    each took a junction lane [G, B, R] (0 never near one, -> 1 on one).

    Steps as long as the rollout's own (its speed profile and any observation gap are kept). At each
    step the heading is that of the lane points (map_points [G, B, M, P, 15] in the target's frame,
    map_valid [G, B, M, P]) near the rollout and running within SNAP_MAX_ANGLE_RAD of its heading,
    steered toward them; inside a junction only lanes of rollout r's `junction_lanes[r]` kind
    ("turns_left", "turns_right", "straight", or "turning": the way the rollout itself turns, _junction_kind_weights)
    count, so the rollout takes that turn where the map has one.
    Far from any such point (off the map, an empty map) the step turns as the kinematic rollout does.
    """
    g, b, r, f = anchors.shape[:4]
    points = map_points.reshape(g, b, 1, -1, map_points.shape[-1])  # [G, B, 1, MP, 15]
    xy, direction = points[..., 0:2], points[..., 2:4]  # [G, B, 1, MP, 2] each
    step_length, step_heading = _steps(anchors)  # [G, B, R, f] each
    yaw_rate = rollout_yaw_rate(anchors)  # [G, B, R]
    inside = (points[..., POINT_ATTRIBUTE_INDEX["is_intersection"]] > 0.5).to(anchors.dtype)  # [G, B, 1, MP]
    of_kind = _junction_kind_weights(points, junction_lanes, yaw_rate)  # [G, B, R, MP]
    allowed = map_valid.reshape(g, b, 1, -1).to(anchors.dtype) * (1 - inside + inside * of_kind)  # [G, B, R, MP]
    in_junction = allowed * inside  # [G, B, R, MP]
    # The kinematic turn of each step (the first step's heading is its own), applied where no lane is near.
    turn = torch.cat([step_heading[..., :1], step_heading[..., 1:] - step_heading[..., :-1]], dim=-1)  # [G, B, R, f]
    position = torch.zeros_like(anchors[..., 0, :])  # [G, B, R, 2]
    heading = torch.zeros_like(step_length[..., 0])  # [G, B, R]
    junction_share = torch.zeros_like(heading)  # [G, B, R]: the most any step was steered by junction lanes
    path = []
    for t in range(f):
        kinematic = heading + turn[..., t]
        ahead = torch.stack([torch.cos(kinematic), torch.sin(kinematic)], dim=-1)  # [G, B, R, 2]
        alignment = torch.sum(direction * ahead[..., None, :], dim=-1)  # [G, B, R, MP]: cos of the angle between them
        offset = xy - position[..., None, :]  # [G, B, R, MP, 2]: rollout -> lane point
        closeness = _gaussian(torch.sum(offset * offset, dim=-1) / SNAP_SIGMA_M**2)  # [G, B, R, MP]
        weight = allowed * closeness * _alignment_weight(alignment)
        total = torch.sum(weight, dim=-1)  # [G, B, R]
        along = torch.sum(weight[..., None] * direction, dim=-2)  # [G, B, R, 2]: the lanes' mean direction
        cross = direction[..., 0] * offset[..., 1] - direction[..., 1] * offset[..., 0]  # [G, B, R, MP]: lane to the left > 0
        cross_track = torch.sum(weight * cross, dim=-1) / torch.clamp(total, min=1e-6)  # [G, B, R]
        pursuit = torch.atan2(cross_track, torch.full_like(total, SNAP_LOOKAHEAD_M))  # [G, B, R]: toward the lanes
        lane_heading = torch.atan2(along[..., 1], along[..., 0]) + pursuit
        share = total / (total + SNAP_HALF_WEIGHT)  # [G, B, R]: 0 far from every lane, -> 1 on one
        junction_share = torch.maximum(junction_share, torch.sum(weight * in_junction, dim=-1) / (total + SNAP_HALF_WEIGHT))
        on_lane = torch.stack([torch.cos(lane_heading), torch.sin(lane_heading)], dim=-1)  # [G, B, R, 2]
        steered = share[..., None] * on_lane + (1 - share[..., None]) * ahead
        heading = torch.atan2(steered[..., 1], steered[..., 0])
        position = position + step_length[..., t, None] * torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
        path.append(position)
    return torch.stack(path, dim=-2), junction_share


KEEP_MODE = next(i for i, mode in enumerate(KINEMATIC_MODES) if mode == (0.0, 0.0, True))  # keep speed and turn rate
BRAKING_MODE = next(i for i, (acceleration, _, _) in enumerate(KINEMATIC_MODES) if acceleration < 0)
LEFT_MODE = next(i for i, (_, yaw_offset, _) in enumerate(KINEMATIC_MODES) if yaw_offset > 0)
RIGHT_MODE = next(i for i, (_, yaw_offset, _) in enumerate(KINEMATIC_MODES) if yaw_offset < 0)


JUNCTION_TAKEN_SHARE = 0.5  # junction_turns: a rollout steered at least this much by a junction's lanes at a step took it


def with_lane_turns(
    anchors: Tensor,
    map_points: Tensor,
    map_valid: Tensor,
    junction_turns: bool = False,
    keep_turn_lanes: bool = False,
    distinct_turn_modes: bool = False,
) -> Tensor:
    """The kinematic anchors [G, B, K, f, 2] with the turn-left and turn-right modes snapped onto the lanes.

    With `junction_turns` a turn mode follows the lanes only as far as it takes a junction's turn lane: where its
    lane-following path never reaches one it is the kinematic turn (blended by lane_snapped's junction share), and
    lane keeping is the keep-speed-and-turn-rate mode's instead (straight on through a junction), so on a road
    without a junction ahead the turn modes are not two more copies of lane keeping. With `keep_turn_lanes` that
    mode keeps to the junction's lanes of the way it already turns (kind "turning") rather than straight on, so a
    target in the middle of a turn keeps turning; with `distinct_turn_modes` as well, the turn mode on the side the
    keep mode turns stays the kinematic turn (blended along TURNING_YAW_RATE_RAMP), not a second copy of the keep
    mode on the same turn lanes.
    """
    turns = (LEFT_MODE, RIGHT_MODE)
    kinematic_turns = anchors[:, :, list(turns)]  # [G, B, 2, f, 2]
    # Every mode that follows the lanes is snapped in one pass over the f steps (the loop is most of the graph).
    snapped_modes, kinds = list(turns), ("turns_left", "turns_right")
    if junction_turns:
        snapped_modes, kinds = snapped_modes + [KEEP_MODE], kinds + ("turning" if keep_turn_lanes else "straight",)
    paths, took_junction = lane_snapped(anchors[:, :, snapped_modes], map_points, map_valid, kinds)  # [G, B, 2 or 3, ...]
    taken = torch.clamp(took_junction / JUNCTION_TAKEN_SHARE, max=1.0)  # [G, B, 2 or 3]: how far each took a junction
    snapped = paths[:, :, :2]  # [G, B, 2, f, 2]: the turn modes, left and right
    replaced = {}
    if junction_turns:
        replaced[KEEP_MODE] = paths[:, :, 2]  # [G, B, f, 2]
        share = taken[:, :, :2]  # [G, B, 2]: left, right
        if distinct_turn_modes:  # the keep mode already takes the turn lanes of the side it turns
            share = share * (1 - torch.stack(turning_sides(rollout_yaw_rate(anchors[:, :, KEEP_MODE])), dim=-1))
        share = share[..., None, None]  # [G, B, 2, 1, 1]
        snapped = share * snapped + (1 - share) * kinematic_turns
    replaced.update({k: snapped[:, :, turns.index(k)] for k in turns})
    return torch.stack([replaced.get(k, anchors[:, :, k]) for k in range(anchors.shape[2])], dim=2)


def stay_gate(speed: Tensor, num_modes: int) -> Tensor:
    """[G, B, K, 1, 1]: 0 for the braking mode of a standing target (speed [G, B] <= STANDING_SPEED_MPS), 1 elsewhere.

    Multiplied into the offsets from the kinematic anchors, it makes that mode the braking rollout itself: standing still.
    """
    braking = torch.arange(num_modes, device=speed.device) == BRAKING_MODE  # [K]
    standing = speed <= STANDING_SPEED_MPS  # [G, B]
    return (~(standing[..., None] & braking)).to(speed.dtype)[..., None, None]
