"""Field-by-field equality of two scenarios, for round-trip tests."""

import numpy as np


def assert_scenarios_equal(a, b):
    for name in ("scenario_id", "num_observed", "focal_track_id", "city", "map_id", "slice_id", "start_timestamp_ns"):
        assert getattr(a, name) == getattr(b, name), name
    assert a.tracks.ids == b.tracks.ids
    assert a.tracks.object_types == b.tracks.object_types
    for name in ("categories", "position", "heading", "velocity", "valid"):
        np.testing.assert_array_equal(getattr(a.tracks, name), getattr(b.tracks, name), err_msg=name)
    assert a.lane_map.lanes.keys() == b.lane_map.lanes.keys()
    for lane_id, lane in a.lane_map.lanes.items():
        other = b.lane_map.lanes[lane_id]
        for name in ("centerline", "left_boundary", "right_boundary"):
            np.testing.assert_array_equal(getattr(lane, name), getattr(other, name), err_msg=f"lane {lane_id} {name}")
        for name in (
            "lane_type",
            "is_intersection",
            "predecessors",
            "successors",
            "left_neighbor_id",
            "right_neighbor_id",
            "left_mark_type",
            "right_mark_type",
        ):
            assert getattr(lane, name) == getattr(other, name), f"lane {lane_id} {name}"
    assert len(a.lane_map.drivable_areas) == len(b.lane_map.drivable_areas)
    for x, y in zip(a.lane_map.drivable_areas, b.lane_map.drivable_areas):
        assert x.id == y.id
        np.testing.assert_array_equal(x.points, y.points)
    assert len(a.lane_map.pedestrian_crossings) == len(b.lane_map.pedestrian_crossings)
    for x, y in zip(a.lane_map.pedestrian_crossings, b.lane_map.pedestrian_crossings):
        assert x.id == y.id
        np.testing.assert_array_equal(x.edge1, y.edge1)
        np.testing.assert_array_equal(x.edge2, y.edge2)
