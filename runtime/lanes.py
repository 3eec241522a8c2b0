"""Lane map -> fixed-size lane segments with 15 point attributes (vectorised numpy).

Every centerline is resampled at equal arc-length steps of at most
`LANE_RESAMPLE_STEP_M` (1 m) and cut into segments of at most `POINTS_PER_SEGMENT` (31)
points, i.e. at most 30 m; consecutive segments of one lane share their end point so no
gap opens. The result for a whole map (`LaneSegments`) depends only on the map, so a
service can compute it once per map and reuse it for every request.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from macformer.data.scenario import LaneMap
from macformer.runtime.contract import (
    DEFAULT_LANE_WIDTH_M,
    LANE_RESAMPLE_STEP_M,
    NUM_LANE_SLOTS,
    NUM_POINT_ATTRIBUTES,
    POINT_ATTRIBUTE_INDEX,
    POINTS_PER_SEGMENT,
    TURN_THRESHOLD_RAD,
)

_LANE_TYPE_ATTRIBUTE = {"VEHICLE": "is_vehicle_lane", "BIKE": "is_bike_lane", "BUS": "is_bus_lane"}


@dataclass
class LaneSegments:
    """All segments of one map, world frame."""

    points: np.ndarray  # [N_seg, P_m, 15] float64, POINT_ATTRIBUTES, zeros where invalid
    valid: np.ndarray  # [N_seg, P_m] bool
    lane_ids: np.ndarray  # [N_seg] int64: the map lane each segment comes from
    center: np.ndarray  # [N_seg, 2] float64: mean of the valid points
    radius: np.ndarray  # [N_seg] float64: max distance of a valid point from `center`

    @property
    def num_segments(self) -> int:
        return len(self.lane_ids)


def resample_polylines(polylines: list[np.ndarray], counts: np.ndarray) -> np.ndarray:
    """Resample each polyline to `counts[i]` points at equal arc-length steps.

    polylines: list of [P_i, 2] arrays (P_i >= 1); counts: [L] ints >= 2.
    Returns [sum(counts), 2], the polylines one after another. One np.interp call for all:
    each polyline's arc length is shifted by the total length of the ones before it.
    """
    lengths_in = np.array([len(p) for p in polylines])
    points = np.concatenate(polylines, axis=0)  # [M, 2]
    line_of_point = np.repeat(np.arange(len(polylines)), lengths_in)  # [M]
    step = np.zeros(len(points))
    step[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1)
    first = np.concatenate([[0], np.cumsum(lengths_in)[:-1]])
    step[first] = 0.0
    keep = step > 1e-9
    keep[first] = True  # drop repeated points, they would make the arc length non-increasing
    points, line_of_point, step = points[keep], line_of_point[keep], step[keep]
    arc = np.cumsum(step)  # [M'] running over all lines
    line_start = np.searchsorted(line_of_point, np.arange(len(polylines)))  # first point of each line
    line_end = np.concatenate([line_start[1:], [len(points)]]) - 1
    arc_start = arc[line_start]
    line_length = arc[line_end] - arc_start  # [L]
    # Place line i on [offset_i, offset_i + length_i] with a gap of 1 m to the next one.
    offset = np.concatenate([[0.0], np.cumsum(line_length + 1.0)[:-1]])
    global_arc = arc - arc_start[line_of_point] + offset[line_of_point]
    line_of_query = np.repeat(np.arange(len(polylines)), counts)
    first_query = np.concatenate([[0], np.cumsum(counts)[:-1]])
    fraction = (np.arange(counts.sum()) - first_query[line_of_query]) / (counts[line_of_query] - 1)
    query = offset[line_of_query] + fraction * line_length[line_of_query]
    return np.stack([np.interp(query, global_arc, points[:, d]) for d in range(2)], axis=1)


def _polyline_lengths(polylines: list[np.ndarray]) -> np.ndarray:
    return np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in polylines])


def segment_lanes(lane_map: LaneMap) -> LaneSegments:
    """Cut every lane of `lane_map` into <= 31-point segments with their attributes."""
    lanes = list(lane_map.lanes.values())
    p_m = POINTS_PER_SEGMENT
    if not lanes:
        return LaneSegments(
            np.zeros((0, p_m, NUM_POINT_ATTRIBUTES)),
            np.zeros((0, p_m), bool),
            np.zeros(0, np.int64),
            np.zeros((0, 2)),
            np.zeros(0),
        )
    centerlines = [lane.centerline[:, :2] for lane in lanes]
    counts = np.maximum(2, np.ceil(_polyline_lengths(centerlines) / LANE_RESAMPLE_STEP_M).astype(np.int64) + 1)  # [L]
    points = resample_polylines(centerlines, counts)  # [Q, 2], Q = sum(counts)
    lane_of_point = np.repeat(np.arange(len(lanes)), counts)  # [Q]
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])  # [L]
    last = first + counts - 1

    # Tangent: central difference inside a lane, one-sided at its ends.
    ahead = np.minimum(np.arange(len(points)) + 1, last[lane_of_point])
    behind = np.maximum(np.arange(len(points)) - 1, first[lane_of_point])
    tangent = points[ahead] - points[behind]
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = np.where(norm > 1e-9, tangent / np.maximum(norm, 1e-9), np.array([1.0, 0.0]))  # [Q, 2]

    # Width: both boundaries resampled to the centerline's point count, then their distance.
    width = np.full(len(points), DEFAULT_LANE_WIDTH_M)
    with_bounds = np.array([len(lane.left_boundary) >= 2 and len(lane.right_boundary) >= 2 for lane in lanes])
    if with_bounds.any():
        chosen = np.flatnonzero(with_bounds)
        left = resample_polylines([lanes[i].left_boundary[:, :2] for i in chosen], counts[chosen])
        right = resample_polylines([lanes[i].right_boundary[:, :2] for i in chosen], counts[chosen])
        width[with_bounds[lane_of_point]] = np.linalg.norm(left - right, axis=1)

    # Per-lane attributes, broadcast to the lane's points.
    lane_attributes = np.zeros((len(lanes), NUM_POINT_ATTRIBUTES))
    for i, lane in enumerate(lanes):
        lane_attributes[i, POINT_ATTRIBUTE_INDEX[_LANE_TYPE_ATTRIBUTE[lane.lane_type]]] = 1.0
        lane_attributes[i, POINT_ATTRIBUTE_INDEX["is_intersection"]] = float(lane.is_intersection)
        lane_attributes[i, POINT_ATTRIBUTE_INDEX["has_left_neighbor"]] = float(lane.left_neighbor_id is not None)
        lane_attributes[i, POINT_ATTRIBUTE_INDEX["has_right_neighbor"]] = float(lane.right_neighbor_id is not None)
        lane_attributes[i, POINT_ATTRIBUTE_INDEX["has_predecessor"]] = float(bool(lane.predecessors))
        lane_attributes[i, POINT_ATTRIBUTE_INDEX["has_successor"]] = float(bool(lane.successors))
    start_angle = np.arctan2(tangent[first, 1], tangent[first, 0])
    end_angle = np.arctan2(tangent[last, 1], tangent[last, 0])
    turn = np.angle(np.exp(1j * (end_angle - start_angle)))  # wrapped to (-pi, pi]
    lane_attributes[:, POINT_ATTRIBUTE_INDEX["turns_left"]] = turn > TURN_THRESHOLD_RAD
    lane_attributes[:, POINT_ATTRIBUTE_INDEX["turns_right"]] = turn < -TURN_THRESHOLD_RAD

    point_attributes = lane_attributes[lane_of_point]  # [Q, 15]
    point_attributes[:, POINT_ATTRIBUTE_INDEX["x"]] = points[:, 0]
    point_attributes[:, POINT_ATTRIBUTE_INDEX["y"]] = points[:, 1]
    point_attributes[:, POINT_ATTRIBUTE_INDEX["dir_cos"]] = tangent[:, 0]
    point_attributes[:, POINT_ATTRIBUTE_INDEX["dir_sin"]] = tangent[:, 1]
    point_attributes[:, POINT_ATTRIBUTE_INDEX["width"]] = width

    # Split: a lane of n points gives ceil((n-1)/(P_m-1)) segments; segment j of a lane
    # takes the lane's points (P_m-1)*j .. (P_m-1)*j + P_m-1 (shared end point).
    pieces = np.ceil((counts - 1) / (p_m - 1)).astype(np.int64)  # [L]
    lane_of_segment = np.repeat(np.arange(len(lanes)), pieces)  # [N_seg]
    piece_index = np.arange(pieces.sum()) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    local = piece_index[:, None] * (p_m - 1) + np.arange(p_m)[None, :]  # [N_seg, P_m]
    valid = local < counts[lane_of_segment][:, None]
    gather = np.where(valid, first[lane_of_segment][:, None] + local, 0)
    seg_points = np.where(valid[..., None], point_attributes[gather], 0.0)  # [N_seg, P_m, 15]

    xy = seg_points[..., :2]
    center = (xy * valid[..., None]).sum(1) / valid.sum(1, keepdims=True)
    radius = np.where(valid, np.linalg.norm(xy - center[:, None], axis=-1), 0.0).max(1)
    lane_ids = np.array([lane.id for lane in lanes], dtype=np.int64)[lane_of_segment]
    return LaneSegments(seg_points, valid, lane_ids, center, radius)


def select_pool(segments: LaneSegments, anchors: np.ndarray, radius: float, max_slots: int = NUM_LANE_SLOTS) -> np.ndarray:
    """Indices of the segments within `radius` of any anchor, nearest first, at most `max_slots`.

    anchors: [A, 2] positions (the agents' current positions). A bounding-circle test
    discards far segments before the exact point distances are computed.
    """
    if segments.num_segments == 0 or len(anchors) == 0:
        return np.zeros(0, dtype=np.int64)
    center_distance = np.linalg.norm(segments.center[:, None, :] - anchors[None, :, :], axis=-1)  # [N_seg, A]
    near = np.flatnonzero((center_distance - segments.radius[:, None]).min(1) <= radius)
    xy = segments.points[near, :, :2]  # [n, P_m, 2]
    distance = np.linalg.norm(xy[:, :, None, :] - anchors[None, None, :, :], axis=-1)  # [n, P_m, A]
    distance = np.where(segments.valid[near][:, :, None], distance, np.inf).min(axis=(1, 2))  # [n]
    inside = distance <= radius
    near, distance = near[inside], distance[inside]
    order = np.argsort(distance, kind="stable")[:max_slots]
    return near[order]
