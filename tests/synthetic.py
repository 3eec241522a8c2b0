"""Small hand-made scenarios whose features are known exactly."""

import numpy as np

from macformer.data.scenario import LaneMap, LaneSegment, Scenario, Tracks


def straight_lane(lane_id, start, end, **attributes):
    start, end = np.asarray(start, float), np.asarray(end, float)
    normal = np.array([-(end - start)[1], (end - start)[0]]) / np.linalg.norm(end - start) * 1.75
    centerline = np.array([[*start, 0.0], [*end, 0.0]])
    left = np.array([[*(start + normal), 0.0], [*(end + normal), 0.0]])
    right = np.array([[*(start - normal), 0.0], [*(end - normal), 0.0]])
    return LaneSegment(lane_id, centerline, left, right, **attributes)


def make_scenario(positions, valid=None, num_observed=None, lanes=(), velocities=None, headings=None, categories=None):
    """positions: [N, T, 2]; by default every step is valid and the first half observed."""
    positions = np.asarray(positions, float)
    n, t, _ = positions.shape
    valid = np.ones((n, t), bool) if valid is None else np.asarray(valid, bool)
    if velocities is None:
        velocities = np.gradient(positions, 0.1, axis=1) if t > 1 else np.zeros_like(positions)
    if headings is None:
        headings = np.arctan2(velocities[..., 1], velocities[..., 0])
    tracks = Tracks(
        ids=[f"agent{i}" for i in range(n)],
        object_types=["vehicle"] * n,
        categories=np.array(categories if categories is not None else [3] + [2] * (n - 1), dtype=np.int64),
        position=np.where(valid[..., None], positions, 0.0),
        heading=np.where(valid, headings, 0.0),
        velocity=np.where(valid[..., None], velocities, 0.0),
        valid=valid,
    )
    lane_map = LaneMap({lane.id: lane for lane in lanes})
    return Scenario("synthetic", tracks, num_observed or t // 2, lane_map, focal_track_id="agent0").validate()


def transformed(scenario, angle, shift):
    """The same scenario rotated by `angle` about the origin and then moved by `shift`."""
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, -s], [s, c]])
    shift = np.asarray(shift, float)

    def move(points):  # [..., 2] or [..., 3]
        out = points.copy()
        out[..., :2] = points[..., :2] @ rotation.T + shift
        return out

    tracks = scenario.tracks
    valid = tracks.valid
    new_tracks = Tracks(
        list(tracks.ids),
        list(tracks.object_types),
        tracks.categories.copy(),
        np.where(valid[..., None], move(tracks.position), 0.0),
        np.where(valid, tracks.heading + angle, 0.0),
        np.where(valid[..., None], tracks.velocity @ rotation.T, 0.0),
        valid.copy(),
    )
    lanes = {}
    for lane_id, lane in scenario.lane_map.lanes.items():
        lanes[lane_id] = LaneSegment(
            lane.id,
            move(lane.centerline),
            move(lane.left_boundary),
            move(lane.right_boundary),
            lane.lane_type,
            lane.is_intersection,
            lane.predecessors,
            lane.successors,
            lane.left_neighbor_id,
            lane.right_neighbor_id,
            lane.left_mark_type,
            lane.right_mark_type,
        )
    return Scenario(scenario.scenario_id, new_tracks, scenario.num_observed, LaneMap(lanes), scenario.focal_track_id)


def realism_statistics(num_agents, **values):
    """Per-agent statistics as `sim.statistics.agent_statistics` returns them for `num_agents` vehicles: zero, and
    none turning through a junction (NaN junction offsets), with the arrays in `values` in place of those."""
    from macformer.sim.statistics import AGENT_STATISTICS

    stats = {key: np.full(num_agents, np.nan if key.startswith("junction_") else 0.0) for key in AGENT_STATISTICS}
    return stats | {key: np.asarray(value, float) for key, value in values.items()}
