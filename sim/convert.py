"""SUMO network and floating-car data -> the project's lane map and dense tracks.

Geometry conventions: SUMO's vehicle x, y is the *front bumper*; we move it back by half
the vehicle length to the centre, as AV2 positions are centres. SUMO's angle is degrees
clockwise from north; yaw = radians(90 - angle), counter-clockwise from +x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow.parquet as pq

from macformer.data.scenario import LaneMap, LaneSegment
from macformer.sim.traffic import OBJECT_TYPE

TIMESTEP_S = 0.1
TELEPORT_JUMP_M = 8.0  # a jump larger than this (beyond what the speed explains) splits a track


def yaw_from_sumo_angle(angle_deg: np.ndarray) -> np.ndarray:
    return np.radians(90.0 - angle_deg)


def front_to_centre(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return x - 0.5 * length * np.cos(yaw), y - 0.5 * length * np.sin(yaw)


# --- map ------------------------------------------------------------------------------


def offset_polyline(points: np.ndarray, distance: float) -> np.ndarray:
    """The polyline [P, 2] moved sideways by `distance` (positive = left of the driving direction)."""
    direction = np.gradient(points, axis=0)
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    direction = np.where(norm > 1e-9, direction / np.maximum(norm, 1e-9), np.array([1.0, 0.0]))
    normal = np.stack([-direction[:, 1], direction[:, 0]], axis=1)
    return points + distance * normal


def _lane_type(lane) -> str | None:
    if lane.allows("passenger"):
        return "VEHICLE"
    if lane.allows("bus"):
        return "BUS"
    if lane.allows("bicycle"):
        return "BIKE"
    return None  # sidewalks and other lanes no modelled road user drives on


def lane_map_from_net(net_path) -> tuple[LaneMap, dict[str, int]]:
    """All drivable lanes (internal junction lanes included) and the SUMO lane id -> int id map."""
    import sumolib

    net = sumolib.net.readNet(str(net_path), withInternal=True)
    lanes, types = {}, {}
    for edge in net.getEdges(withInternal=True):
        if edge.getFunction() in ("crossing", "walkingarea"):
            continue
        for lane in edge.getLanes():
            lane_type = _lane_type(lane)
            if lane_type is not None:
                lanes[lane.getID()] = lane
                types[lane.getID()] = lane_type
    ids = {sumo_id: i + 1 for i, sumo_id in enumerate(sorted(lanes))}
    successors: dict[str, list[str]] = {sumo_id: [] for sumo_id in lanes}
    for sumo_id, lane in lanes.items():
        for connection in lane.getOutgoing():
            target = connection.getViaLaneID() or connection.getToLane().getID()
            if target in lanes and target not in successors[sumo_id]:
                successors[sumo_id].append(target)
    predecessors: dict[str, list[str]] = {sumo_id: [] for sumo_id in lanes}
    for sumo_id, targets in successors.items():
        for target in targets:
            predecessors[target].append(sumo_id)

    segments = {}
    for sumo_id, lane in lanes.items():
        edge = lane.getEdge()
        internal = edge.getFunction() == "internal"
        centerline = np.array(lane.getShape(), dtype=np.float64)[:, :2]
        half = lane.getWidth() / 2
        siblings = {other.getIndex(): other.getID() for other in edge.getLanes() if other.getID() in lanes}
        same_type = lambda other: other is not None and types[other] == types[sumo_id]  # noqa: E731
        left = siblings.get(lane.getIndex() + 1)  # SUMO lane 0 is the rightmost
        right = siblings.get(lane.getIndex() - 1)
        left, right = (left if same_type(left) else None), (right if same_type(right) else None)
        if internal:
            marks = ("NONE", "NONE")
        else:
            opposite = any(e.getToNode() == edge.getFromNode() for e in edge.getToNode().getOutgoing())
            marks = (
                "DASHED_WHITE" if left else ("DOUBLE_SOLID_YELLOW" if opposite else "SOLID_YELLOW"),
                "DASHED_WHITE" if right else "SOLID_WHITE",
            )
        junction = edge.getToNode() if internal else None  # internal edges start and end at their junction
        at_junction = (
            internal
            and len(
                {n.getID() for e in (*junction.getIncoming(), *junction.getOutgoing()) for n in (e.getFromNode(), e.getToNode())}
                - {junction.getID()}
            )
            >= 3
        )
        zeros = np.zeros((len(centerline), 1))
        segments[ids[sumo_id]] = LaneSegment(
            id=ids[sumo_id],
            centerline=np.hstack([centerline, zeros]),
            left_boundary=np.hstack([offset_polyline(centerline, half), zeros]),
            right_boundary=np.hstack([offset_polyline(centerline, -half), zeros]),
            lane_type=types[sumo_id],
            is_intersection=bool(at_junction),
            predecessors=tuple(ids[p] for p in predecessors[sumo_id]),
            successors=tuple(ids[s] for s in successors[sumo_id]),
            left_neighbor_id=ids[left] if left else None,
            right_neighbor_id=ids[right] if right else None,
            left_mark_type=marks[0],
            right_mark_type=marks[1],
        )
    return LaneMap(segments), ids


# --- tracks ---------------------------------------------------------------------------


@dataclass
class SimTracks:
    """Every track of one simulation on its full step grid (dense, like `Tracks`)."""

    ids: list[str]  # [N]; a track split at a teleport continues as "<id>#1", ...
    object_types: list[str]  # [N] AV2 object types
    position: np.ndarray  # [N, S, 2] centre of the road user
    heading: np.ndarray  # [N, S]
    velocity: np.ndarray  # [N, S, 2]
    valid: np.ndarray  # [N, S]


def _rows(table, prefix: str, lengths: dict | None) -> dict[str, np.ndarray]:
    step = np.round(table.column("timestep_time").to_numpy() / TIMESTEP_S).astype(np.int64)
    x = table.column(f"{prefix}_x").to_numpy().astype(np.float64)
    y = table.column(f"{prefix}_y").to_numpy().astype(np.float64)
    yaw = yaw_from_sumo_angle(table.column(f"{prefix}_angle").to_numpy().astype(np.float64))
    speed = table.column(f"{prefix}_speed").to_numpy().astype(np.float64)
    types = table.column(f"{prefix}_type").to_numpy(zero_copy_only=False).astype(str)
    if lengths is not None:
        unique_types, type_index = np.unique(types, return_inverse=True)
        length = np.array([lengths[t] for t in unique_types])[type_index]
        x, y = front_to_centre(x, y, yaw, length)
        object_type = np.array([OBJECT_TYPE[t] for t in unique_types])[type_index]
    else:
        object_type = np.full(len(x), "pedestrian")
    ids = table.column(f"{prefix}_id").to_numpy(zero_copy_only=False).astype(str)
    return {"id": ids, "step": step, "x": x, "y": y, "yaw": yaw, "speed": speed, "object_type": object_type}


def tracks_from_fcd(vehicle_fcd, person_fcd, lengths: dict) -> SimTracks:
    """Dense tracks from SUMO's parquet floating-car data (vehicles and persons)."""
    parts = [_rows(pq.read_table(vehicle_fcd), "vehicle", lengths)]
    persons = pq.read_table(person_fcd)
    if "person_id" in persons.column_names:  # without pedestrians (a freeway) SUMO writes time steps only
        parts.append(_rows(persons, "person", None))
    rows = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    order = np.lexsort((rows["step"], rows["id"]))
    rows = {key: value[order] for key, value in rows.items()}
    # A new track starts at a new id, after a gap in time, or at a jump (teleport).
    same = rows["id"][1:] == rows["id"][:-1]
    gap = np.diff(rows["step"]) != 1
    jump = np.hypot(np.diff(rows["x"]), np.diff(rows["y"])) > TELEPORT_JUMP_M + rows["speed"][1:] * TIMESTEP_S
    new_track = np.concatenate([[True], ~same | gap | jump])
    track = np.cumsum(new_track) - 1
    starts = np.flatnonzero(new_track)
    sumo_ids = rows["id"][starts]
    first_of_id = np.concatenate([[True], sumo_ids[1:] != sumo_ids[:-1]])
    piece = np.arange(len(starts)) - np.maximum.accumulate(np.where(first_of_id, np.arange(len(starts)), 0))
    ids = [str(i) if p == 0 else f"{i}#{p}" for i, p in zip(sumo_ids, piece)]
    n, steps = len(starts), int(rows["step"].max()) + 1
    position = np.zeros((n, steps, 2))
    heading = np.zeros((n, steps))
    velocity = np.zeros((n, steps, 2))
    valid = np.zeros((n, steps), bool)
    position[track, rows["step"]] = np.stack([rows["x"], rows["y"]], axis=1)
    heading[track, rows["step"]] = rows["yaw"]
    velocity[track, rows["step"]] = rows["speed"][:, None] * np.stack([np.cos(rows["yaw"]), np.sin(rows["yaw"])], axis=1)
    valid[track, rows["step"]] = True
    return SimTracks(ids, rows["object_type"][starts].tolist(), position, heading, velocity, valid)
