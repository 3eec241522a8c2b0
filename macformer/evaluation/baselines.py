"""Baselines the model must beat: constant velocity, a 6-mode kinematic model, lane following.

All start from each target's last observed state (position, velocity, heading) and
predict the window's future steps; a target last seen before the prediction time is
extrapolated over the gap too. Parameters are fixed physical guesses, not tuned on any
evaluation set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from macformer.data.prediction import Prediction
from macformer.data.scenario import TIMESTEP_S, Scenario
from macformer.runtime.lanes import resample_polylines
from macformer.runtime.reference_geometry import latest_observed_step

# Kinematic modes: (acceleration m/s^2, yaw-rate offset rad/s, use the observed yaw rate).
KINEMATIC_MODES = (
    (0.0, 0.0, True),  # keep speed and turn rate
    (0.0, 0.0, False),  # straight on at constant velocity
    (0.0, +0.15, True),  # turn more to the left
    (0.0, -0.15, True),  # turn more to the right
    (-2.0, 0.0, True),  # brake
    (+1.0, 0.0, True),  # speed up
)
KINEMATIC_PRIOR = np.array([0.3, 0.2, 0.125, 0.125, 0.125, 0.125])
YAW_RATE_WINDOW_STEPS = 10  # heading change over the last 1 s of observed frames
MAX_YAW_RATE = 0.5  # rad/s


@dataclass
class TargetState:
    """Last observed kinematic state of each target, [N] arrays."""

    position: np.ndarray  # [N, 2]
    speed: np.ndarray  # [N]
    direction: np.ndarray  # [N] travel direction, rad
    yaw_rate: np.ndarray  # [N] rad/s
    times: np.ndarray  # [N, f] seconds from the last observation to each future step


def target_states(window: Scenario, targets: list[str]) -> TargetState:
    tracks = window.tracks
    h, f = window.num_observed, window.num_timesteps - window.num_observed
    rows = np.array([tracks.index(t) for t in targets])
    valid = tracks.valid[rows, :h]  # [N, h]
    last = latest_observed_step(valid)
    position = tracks.position[rows, last]
    velocity = tracks.velocity[rows, last]
    heading = tracks.heading[rows, last]
    speed = np.linalg.norm(velocity, axis=1)
    # Travel direction: the velocity where the agent moves, else its heading.
    direction = np.where(speed > 0.5, np.arctan2(velocity[:, 1], velocity[:, 0]), heading)
    # Yaw rate from the oldest observed frame within the last second.
    steps = np.arange(h)
    window_valid = valid & (steps[None] >= (last - YAW_RATE_WINDOW_STEPS)[:, None])
    first = np.argmax(window_valid, axis=1)
    elapsed = (last - first) * TIMESTEP_S
    turned = np.angle(np.exp(1j * (heading - tracks.heading[rows, first])))
    yaw_rate = np.where(elapsed > 0, turned / np.maximum(elapsed, 1e-9), 0.0)
    yaw_rate = np.where(speed > 1.0, np.clip(yaw_rate, -MAX_YAW_RATE, MAX_YAW_RATE), 0.0)
    times = ((h - 1 - last)[:, None] + np.arange(1, f + 1)[None]) * TIMESTEP_S
    return TargetState(position, speed, direction, yaw_rate, times)


def rollout(state: TargetState, acceleration: np.ndarray, yaw_rate: np.ndarray) -> np.ndarray:
    """Integrate speed/heading at TIMESTEP_S: [N, M] accelerations and yaw rates -> [N, M, f, 2]."""
    gap = state.times[:, 0] - TIMESTEP_S  # [N] time already elapsed before the first future step
    f = state.times.shape[1]
    fine = np.arange(1, int(round(gap.max() / TIMESTEP_S)) + f + 1) * TIMESTEP_S  # [F] common time grid
    speed = np.maximum(state.speed[:, None, None] + acceleration[..., None] * fine, 0.0)  # [N, M, F]
    heading = state.direction[:, None, None] + yaw_rate[..., None] * fine
    step = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * speed[..., None] * TIMESTEP_S
    path = state.position[:, None, None] + np.cumsum(step, axis=2)  # [N, M, F, 2]
    index = np.round(state.times / TIMESTEP_S).astype(int) - 1  # [N, f] into the fine grid
    return np.take_along_axis(path, index[:, None, :, None], axis=2)


class ConstantVelocity:
    """One mode: the last observed velocity, held."""

    name = "baseline:cv"
    num_modes = 1

    def predict(self, window: Scenario, targets: list[str]) -> dict[str, Prediction]:
        state = target_states(window, targets)
        velocity = state.speed[:, None] * np.stack([np.cos(state.direction), np.sin(state.direction)], axis=1)  # [N, 2]
        paths = state.position[:, None] + velocity[:, None] * state.times[..., None]  # [N, f, 2]
        return {t: Prediction(paths[i][None], np.ones(1)) for i, t in enumerate(targets)}


class Kinematic:
    """Six modes from speed and yaw-rate variations (constant turn rate and acceleration)."""

    name = "baseline:cv6"
    num_modes = len(KINEMATIC_MODES)

    def predict(self, window: Scenario, targets: list[str]) -> dict[str, Prediction]:
        state = target_states(window, targets)
        paths = self.paths(state)
        return {t: Prediction(paths[i], KINEMATIC_PRIOR.copy()) for i, t in enumerate(targets)}

    @staticmethod
    def paths(state: TargetState) -> np.ndarray:
        acceleration = np.array([m[0] for m in KINEMATIC_MODES])[None].repeat(len(state.speed), 0)  # [N, 6]
        uses_observed = np.array([m[2] for m in KINEMATIC_MODES], dtype=float)
        yaw = state.yaw_rate[:, None] * uses_observed[None] + np.array([m[1] for m in KINEMATIC_MODES])[None]
        return rollout(state, acceleration, yaw)  # [N, 6, f, 2]


class LaneFollowing:
    """Six modes that follow candidate lane paths of the map graph at the current speed.

    Start lanes: centerlines within 4 m whose direction is within 45 degrees of the
    agent's; paths: successors, depth first, until they are long enough. The agent's
    lateral offset from the lane fades out over the horizon. Free modes are filled with
    slower/faster copies of the best path, then with kinematic modes; an agent far from
    every lane gets the kinematic baseline.
    """

    name = "baseline:lane"
    num_modes = 6
    SEARCH_RADIUS_M = 4.0
    MAX_ANGLE_RAD = np.pi / 4
    MAX_DEPTH = 8

    def predict(self, window: Scenario, targets: list[str]) -> dict[str, Prediction]:
        state = target_states(window, targets)
        kinematic = Kinematic.paths(state)
        lanes = list(window.lane_map.lanes.values())
        dense = self._dense_centerlines(lanes)
        out = {}
        for i, track_id in enumerate(targets):
            lines = self._candidate_lines(
                window, lanes, dense, state.position[i], state.direction[i], state.speed[i] * state.times[i, -1]
            )
            out[track_id] = self._modes(lines, state, i, kinematic[i])
        return out

    @staticmethod
    def _dense_centerlines(lanes) -> dict[int, np.ndarray]:
        if not lanes:
            return {}
        lines = [lane.centerline[:, :2] for lane in lanes]
        lengths = np.array([np.linalg.norm(np.diff(line, axis=0), axis=1).sum() for line in lines])
        counts = np.maximum(2, np.ceil(lengths).astype(int) + 1)  # <= 1 m spacing
        points = resample_polylines(lines, counts)
        ends = np.cumsum(counts)
        return {lane.id: points[end - n : end] for lane, n, end in zip(lanes, counts, ends)}

    def _candidate_lines(self, window, lanes, dense, position, direction, distance_needed) -> list[np.ndarray]:
        """Polylines from the agent's projection on each start lane along successor paths, best first."""
        starts = []
        for lane in lanes:
            line = dense[lane.id]
            distance = np.linalg.norm(line - position, axis=1)
            j = int(distance.argmin())
            tangent = line[min(j + 1, len(line) - 1)] - line[max(j - 1, 0)]
            angle = abs(np.angle(np.exp(1j * (np.arctan2(tangent[1], tangent[0]) - direction))))
            if distance[j] <= self.SEARCH_RADIUS_M and angle <= self.MAX_ANGLE_RAD:
                starts.append((distance[j] + 2.0 * angle, lane.id, j))
        starts.sort()
        lines = []
        for _, lane_id, j in starts[:3]:
            for sequence in self._successor_paths(window, lane_id, dense, distance_needed + 5.0 + j):
                lines.append(np.concatenate([dense[sequence[0]][j:]] + [dense[k][1:] for k in sequence[1:]]))
        return lines

    def _modes(self, lines: list[np.ndarray], state: TargetState, i: int, kinematic: np.ndarray) -> Prediction:
        if not lines:
            return Prediction(kinematic, KINEMATIC_PRIOR.copy())
        position, speed, times = state.position[i], state.speed[i], state.times[i]
        modes = self._distinct([self._follow(line, position, speed, times) for line in lines])[: self.num_modes]
        weights = [1.0] * len(modes)
        fill = [self._follow(lines[0], position, speed * factor, times) for factor in (0.7, 1.3)]  # slower / faster
        for path in fill + list(kinematic):
            if len(modes) == self.num_modes:
                break
            modes.append(path)
            weights.append(0.5)
        weights = np.array(weights)
        return Prediction(np.stack(modes), weights / weights.sum())

    def _successor_paths(self, window, lane_id, dense, needed) -> list[list[int]]:
        """Lane-id sequences starting at lane_id that reach `needed` metres (or end)."""
        finished, stack = [], [([lane_id], len(dense[lane_id]) - 1.0)]
        while stack:
            sequence, length = stack.pop()
            successors = [s for s in window.lane_map.lanes[sequence[-1]].successors if s in dense and s not in sequence]
            if length >= needed or not successors or len(sequence) >= self.MAX_DEPTH:
                finished.append(sequence)
                continue
            stack.extend((sequence + [s], length + len(dense[s]) - 1.0) for s in successors)
        return finished

    @staticmethod
    def _follow(line: np.ndarray, position: np.ndarray, speed: float, times: np.ndarray) -> np.ndarray:
        """Travel along `line` at `speed`; the initial lateral offset fades out linearly."""
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
        travelled = np.minimum(speed * times, arc[-1]) if arc[-1] > 0 else np.zeros_like(times)
        on_lane = np.stack([np.interp(travelled, arc, line[:, d]) for d in range(2)], axis=1)  # [f, 2]
        offset = position - line[0]
        fade = 1.0 - times / times[-1]
        return on_lane + offset[None] * fade[:, None]

    @staticmethod
    def _distinct(paths: list[np.ndarray], tolerance_m: float = 1.0) -> list[np.ndarray]:
        kept = []
        for path in paths:
            if all(np.linalg.norm(path[-1] - other[-1]) > tolerance_m for other in kept):
                kept.append(path)
        return kept


BASELINES = {cls.name: cls for cls in (ConstantVelocity, Kinematic, LaneFollowing)}
