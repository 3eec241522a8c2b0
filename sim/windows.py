"""Cutting one simulation into scenario windows in the AV2 layout.

A window is `protocol.num_timesteps` steps (5 s for av1, 11 s for av2). Its focal agent is
a vehicle (car or bus) present for the whole window that moves more than 2 m. A vehicle
may be focal in several windows, never overlapping ones. Windows whose focal turns (the
heading changes by more than 30 degrees) are preferred up to half of the quota, so the
set is not dominated by straight driving. Other agents get AV2 categories as in the real
data: 2 (scored) for agents present at every step, 1 for the one renamed "AV" (the nearest
fully present vehicle, as loaders expect an AV track), 0 for partial tracks.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from macformer.data.protocol import Protocol
from macformer.data.scenario import FOCAL_CATEGORY, SCORED_CATEGORY, LaneMap, Scenario, Tracks
from macformer.sim.convert import SimTracks
from macformer.thresholds import TURN_DEG

WARMUP_S = 30.0  # let traffic fill the network first
FREEWAY_WARMUP_S = 300.0  # a freeway's queues form at its bottleneck only after minutes of dense inflow
MIN_FOCAL_DISPLACEMENT_M = 2.0
TURN_THRESHOLD_RAD = np.radians(TURN_DEG)
AGENT_RADIUS_M = 100.0  # agents ever this close to the focal's current position are kept
MAP_RADIUS_M = 150.0  # lanes within this distance of the focal track are kept
FOCAL_TYPES = ("vehicle", "bus")


@dataclass(frozen=True)
class Window:
    focal: int  # row in SimTracks
    start: int  # first step
    turning: bool


def choose_windows(
    tracks: SimTracks, protocol: Protocol, quota: int, rng: np.random.Generator, warmup_s: float = WARMUP_S
) -> list[Window]:
    t = protocol.num_timesteps
    n, steps = tracks.valid.shape
    if steps < t:
        return []
    present = np.concatenate([np.zeros((n, 1), np.int64), np.cumsum(tracks.valid, axis=1)], axis=1)  # [N, S+1]
    starts = np.arange(steps - t + 1)
    full = (present[:, starts + t] - present[:, starts]) == t  # [N, S-T+1]
    moved = np.linalg.norm(tracks.position[:, starts + t - 1] - tracks.position[:, starts], axis=-1) > MIN_FOCAL_DISPLACEMENT_M
    phase = rng.integers(0, t, size=n)  # per-track offset of its window grid: windows of one track never overlap
    on_grid = (starts[None] - phase[:, None]) % t == 0
    eligible = np.array([o in FOCAL_TYPES for o in tracks.object_types])[:, None]
    candidate = full & moved & on_grid & eligible & (starts[None] >= int(warmup_s / 0.1))
    rows, cols = np.nonzero(candidate)
    turn = np.abs(np.angle(np.exp(1j * (tracks.heading[rows, starts[cols] + t - 1] - tracks.heading[rows, starts[cols]]))))
    turning = turn > TURN_THRESHOLD_RAD
    order = rng.permutation(len(rows))
    preferred = order[turning[order]][: quota // 2]  # turning windows first, up to half the quota
    chosen = np.concatenate([preferred, order[~np.isin(order, preferred)]])[:quota]
    chosen = chosen[np.lexsort((rows[chosen], starts[cols[chosen]]))]  # deterministic file order: by time, then track
    return [Window(int(rows[i]), int(starts[cols[i]]), bool(turning[i])) for i in chosen]


def lane_boxes(lane_map: LaneMap) -> tuple[np.ndarray, np.ndarray]:
    """Lane ids [L] and centerline bounding boxes [L, 4] (min x, min y, max x, max y), for fast cropping."""
    ids = np.array(list(lane_map.lanes))
    boxes = np.array([[*lane.centerline[:, :2].min(0), *lane.centerline[:, :2].max(0)] for lane in lane_map.lanes.values()])
    return ids, boxes


def crop_map(lane_map: LaneMap, boxes: tuple[np.ndarray, np.ndarray], focal_xy: np.ndarray) -> LaneMap:
    """Lanes whose bounding box comes within MAP_RADIUS_M of the focal track; references kept inside."""
    ids, box = boxes
    low, high = focal_xy.min(0) - MAP_RADIUS_M, focal_xy.max(0) + MAP_RADIUS_M
    keep = set(ids[(box[:, 0] <= high[0]) & (box[:, 2] >= low[0]) & (box[:, 1] <= high[1]) & (box[:, 3] >= low[1])].tolist())
    lanes = {}
    for lane_id in sorted(keep):
        lane = lane_map.lanes[lane_id]
        lanes[lane_id] = replace(
            lane,
            predecessors=tuple(p for p in lane.predecessors if p in keep),
            successors=tuple(s for s in lane.successors if s in keep),
            left_neighbor_id=lane.left_neighbor_id if lane.left_neighbor_id in keep else None,
            right_neighbor_id=lane.right_neighbor_id if lane.right_neighbor_id in keep else None,
        )
    return LaneMap(lanes)


def window_scenario(
    tracks: SimTracks, lane_map: LaneMap, boxes, window: Window, protocol: Protocol, scenario_id: str, city: str, map_id: int
) -> Scenario:
    t, h = protocol.num_timesteps, protocol.history
    steps = slice(window.start, window.start + t)
    valid = tracks.valid[:, steps]  # [N, T]
    current = tracks.position[window.focal, window.start + h - 1]
    distance = np.where(valid, np.linalg.norm(tracks.position[:, steps] - current, axis=-1), np.inf).min(1)
    observed = valid[:, :h].any(1)
    rows = np.flatnonzero(observed & (distance <= AGENT_RADIUS_M))
    rows = np.concatenate([[window.focal], rows[rows != window.focal]])
    full = valid[rows].all(1)
    categories = np.where(full, SCORED_CATEGORY, 0)
    categories[0] = FOCAL_CATEGORY
    ids = [tracks.ids[r] for r in rows]
    vehicles = np.array([tracks.object_types[r] in FOCAL_TYPES for r in rows]) & full
    vehicles[0] = False
    if vehicles.any():  # the nearest fully present vehicle plays the AV, as AV2 loaders expect one
        at_current = np.linalg.norm(tracks.position[rows, window.start + h - 1] - current, axis=-1)
        av = int(np.flatnonzero(vehicles)[np.argmin(at_current[vehicles])])
        ids[av], categories[av] = "AV", 1
    v = valid[rows]
    scenario_tracks = Tracks(
        ids=ids,
        object_types=[tracks.object_types[r] for r in rows],
        categories=categories.astype(np.int64),
        position=np.where(v[..., None], tracks.position[rows, steps], 0.0),
        heading=np.where(v, tracks.heading[rows, steps], 0.0),
        velocity=np.where(v[..., None], tracks.velocity[rows, steps], 0.0),
        valid=v,
    )
    focal_xy = tracks.position[window.focal, steps]
    return Scenario(
        scenario_id=scenario_id,
        tracks=scenario_tracks,
        num_observed=h,
        lane_map=crop_map(lane_map, boxes, focal_xy),
        focal_track_id=ids[0],
        city=city,
        map_id=map_id,
        slice_id=scenario_id.rsplit("-", 1)[0],
        start_timestamp_ns=window.start * 1e8,
    )
