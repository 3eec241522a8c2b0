"""The feature pipeline: lane segments, packing, masks, and the agent-centric geometry."""

import numpy as np
import pytest

from macformer.data import AV1, AV2, cut_window, read_scenario
from macformer.runtime.contract import (
    LANE_RESAMPLE_STEP_M,
    MAP_RADIUS_M,
    NUM_AGENTS,
    POINT_ATTRIBUTE_INDEX,
    POINT_ATTRIBUTES,
    POINTS_PER_SEGMENT,
    SEGMENTS_PER_AGENT,
    input_specs,
)
from macformer.runtime.lanes import resample_polylines, segment_lanes
from macformer.runtime.packing import default_targets, last_observed_position, pack_batches
from macformer.runtime.reference_geometry import agent_centric_features, from_frame, relative_motions, to_frame

from conftest import NGSIM_VAL
from synthetic import make_scenario, straight_lane, transformed


def _features(window, dtype=np.float64, targets=None):
    batches = pack_batches(window, targets=targets, dtype=dtype)
    return batches, [agent_centric_features(**b.scene_inputs()) for b in batches]


# --- protocols ------------------------------------------------------------------------


def test_av2_scenario_cut_to_av1_window(av2_scenario):
    window = cut_window(av2_scenario, AV1)
    assert window.num_timesteps == 50 and window.num_observed == 20
    focal = window.tracks.index("138951")
    np.testing.assert_array_equal(window.tracks.position[focal], av2_scenario.tracks.position[focal, 30:80])


def test_window_at_an_early_step_pads_the_history(av2_scenario):
    window = cut_window(av2_scenario, AV2, current_step=9)
    focal = window.tracks.index("138951")
    assert not window.tracks.valid[focal, :40].any() and window.tracks.valid[focal, 40:].all()
    np.testing.assert_array_equal(window.tracks.position[focal, 40:], av2_scenario.tracks.position[focal, :70])


def test_window_past_the_scenario_end_has_no_future(av2_scenario):
    window = cut_window(av2_scenario, AV1, current_step=109)
    assert not window.tracks.valid[:, 20:].any()


# --- lane segments --------------------------------------------------------------------


def test_resampling_keeps_points_on_the_polyline_at_equal_steps():
    polyline = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 5.0]])  # with a repeated point
    points = resample_polylines([polyline, polyline[:2]], np.array([16, 3]))
    np.testing.assert_allclose(np.linalg.norm(np.diff(points[:16], axis=0), axis=1), 1.0)
    np.testing.assert_allclose(points[[0, 10, 15]], [[0, 0], [10, 0], [10, 5]], atol=1e-12)
    np.testing.assert_allclose(points[16:], [[0, 0], [5, 0], [10, 0]], atol=1e-12)


def test_lane_segments_of_the_real_map(av2_scenario):
    segments = segment_lanes(av2_scenario.lane_map)
    counts = segments.valid.sum(1)
    assert segments.points.shape[1:] == (POINTS_PER_SEGMENT, len(POINT_ATTRIBUTES))
    assert counts.min() >= 2 and counts.max() <= POINTS_PER_SEGMENT
    assert set(segments.lane_ids.tolist()) == set(av2_scenario.lane_map.lanes)
    for s in range(segments.num_segments):
        xy = segments.points[s, : counts[s], :2]
        assert np.linalg.norm(np.diff(xy, axis=0), axis=1).max() <= LANE_RESAMPLE_STEP_M + 1e-9
        tangent = segments.points[s, : counts[s], 2:4]
        np.testing.assert_allclose(np.linalg.norm(tangent, axis=1), 1.0)
        types = slice(POINT_ATTRIBUTE_INDEX["is_vehicle_lane"], POINT_ATTRIBUTE_INDEX["is_bus_lane"] + 1)
        one_hot = segments.points[s, : counts[s], types]
        np.testing.assert_array_equal(one_hot.sum(1), 1.0)
    assert (segments.points[~segments.valid] == 0).all()
    # Consecutive segments of one lane share their end point: no gap along the lane.
    for s in range(segments.num_segments - 1):
        if segments.lane_ids[s] == segments.lane_ids[s + 1]:
            np.testing.assert_allclose(segments.points[s, counts[s] - 1, :2], segments.points[s + 1, 0, :2])


def test_lane_attributes_of_a_hand_made_map():
    lanes = [
        straight_lane(1, (0, 0), (75, 0), successors=(2,), left_neighbor_id=3),
        straight_lane(2, (75, 0), (80, 0), predecessors=(1,), lane_type="BUS", is_intersection=True),
        straight_lane(3, (0, 3.5), (75, 3.5), lane_type="BIKE"),
    ]
    positions = np.zeros((1, 4, 2))
    segments = segment_lanes(make_scenario(positions, lanes=lanes).lane_map)
    assert segments.lane_ids.tolist() == [1, 1, 1, 2, 3, 3, 3]  # 75 m -> 76 points -> 3 segments of <= 31
    assert segments.valid.sum(1).tolist() == [31, 31, 16, 6, 31, 31, 16]
    first = segments.points[:, 0]
    np.testing.assert_allclose(first[:, POINT_ATTRIBUTE_INDEX["width"]], 3.5)
    assert first[0, POINT_ATTRIBUTE_INDEX["has_successor"]] == 1 and first[0, POINT_ATTRIBUTE_INDEX["has_predecessor"]] == 0
    assert first[0, POINT_ATTRIBUTE_INDEX["has_left_neighbor"]] == 1 and first[4, POINT_ATTRIBUTE_INDEX["has_left_neighbor"]] == 0
    assert first[3, POINT_ATTRIBUTE_INDEX["is_bus_lane"]] == 1 and first[3, POINT_ATTRIBUTE_INDEX["is_intersection"]] == 1
    assert first[4, POINT_ATTRIBUTE_INDEX["is_bike_lane"]] == 1
    assert (first[:, POINT_ATTRIBUTE_INDEX["turns_left"]] == 0).all()


def test_turn_flags_follow_the_lane_heading_change():
    left_turn = straight_lane(1, (0, 0), (10, 0))
    left_turn.centerline = np.array([[0, 0, 0], [10, 0, 0], [15, 5, 0], [15, 15, 0]], float)
    right_turn = straight_lane(2, (0, 0), (10, 0))
    right_turn.centerline = np.array([[0, 0, 0], [10, 0, 0], [15, -5, 0], [15, -15, 0]], float)
    segments = segment_lanes(make_scenario(np.zeros((1, 4, 2)), lanes=[left_turn, right_turn]).lane_map)
    by_lane = {lane: segments.points[segments.lane_ids == lane][0, 0] for lane in (1, 2)}
    assert by_lane[1][POINT_ATTRIBUTE_INDEX["turns_left"]] == 1 and by_lane[1][POINT_ATTRIBUTE_INDEX["turns_right"]] == 0
    assert by_lane[2][POINT_ATTRIBUTE_INDEX["turns_right"]] == 1 and by_lane[2][POINT_ATTRIBUTE_INDEX["turns_left"]] == 0


# --- packing, masks and padding ---------------------------------------------------------


def test_packed_batch_matches_the_contract_and_pads_with_masks(av2_scenario):
    window = cut_window(av2_scenario, AV1)
    (batch,) = pack_batches(window)
    for spec in input_specs(AV1):
        spec.check(batch.graph_inputs()[spec.name])
    real = batch.track_index >= 0
    assert window.tracks.ids[batch.track_index[0]] == "138951"  # the focal track comes first
    assert batch.is_target.sum() == len(default_targets(window))
    assert not batch.agent_valid[~real].any() and (batch.agent_history[~real] == 0).all()
    assert (batch.agent_history[~batch.agent_valid] == 0).all()
    assert (batch.lane_points[~batch.lane_valid] == 0).all()
    np.testing.assert_allclose(batch.agent_history[0, -1, :2], 0.0)  # packing frame: first target at the origin
    # Context agents come nearest (to any target) first, all within the map radius.
    current = last_observed_position(window)[batch.track_index[real]]
    targets = batch.is_target[real]
    distance = np.linalg.norm(current[~targets][:, None] - current[targets][None], axis=-1).min(1)
    assert (np.diff(distance) >= 0).all() and distance.max() <= MAP_RADIUS_M


def test_missing_frames_and_one_frame_tracks():
    t = np.arange(10) * 0.1
    positions = np.stack([np.stack([10 * t, 0 * t], 1), np.stack([10 * t, 0 * t + 3], 1), np.stack([t * 0 + 5, t * 0 - 3], 1)])
    valid = np.ones((3, 10), bool)
    valid[0, 4] = False  # a missing frame of the target
    valid[1, 5:] = False  # last seen at step 4, not at the prediction time
    valid[2, :4] = False  # a new track with one observed frame (step 4)
    valid[2, 5:] = False
    window = make_scenario(positions, valid=valid, num_observed=5, lanes=[straight_lane(1, (0, 0), (50, 0))])
    batches, (features,) = _features(window)
    batch = batches[0]
    assert batch.agent_valid[:3].sum(1).tolist() == [4, 5, 1]
    assert (features["motion"][:, 0, 4] == 0).all()  # the missing frame is zero for every viewer
    # Frames from each agent's last observed step, in the packing frame whose origin is the
    # first target's last observed position (step 3, as step 4 is missing): x = 3.0.
    np.testing.assert_allclose(features["origin"][:3], [[0.0, 0.0], [4.0 - 3.0, 3.0], [5.0 - 3.0, -3.0]], atol=1e-12)
    assert features["relative_valid"][0, :, 4].sum() == 0


def test_empty_map_gives_masked_map_features():
    window = make_scenario(np.random.default_rng(0).normal(size=(3, 10, 2)), num_observed=5)
    (batch,), (features,) = _features(window)
    assert not batch.lane_valid.any()
    assert not features["map_valid"].any() and (features["relative_motion"] == 0).all()
    assert features["map_points"].shape == (NUM_AGENTS, SEGMENTS_PER_AGENT, POINTS_PER_SEGMENT, len(POINT_ATTRIBUTES))


def test_more_than_32_targets_make_several_batches():
    rng = np.random.default_rng(1)
    positions = rng.uniform(-40, 40, size=(45, 1, 2)) + np.arange(6)[None, :, None] * np.array([1.0, 0.0])
    window = make_scenario(positions, num_observed=3)
    targets = [f"agent{i}" for i in range(40)]
    batches = pack_batches(window, targets=targets)
    assert len(batches) == 2
    assert batches[0].is_target.sum() == 32 and batches[1].is_target.sum() == 8
    predicted = [window.tracks.ids[i] for b in batches for i in b.track_index[b.is_target]]
    assert predicted == targets  # each target predicted once, in order
    assert (batches[1].track_index >= 0).sum() > 8  # free slots filled with context agents


def test_unknown_or_unobserved_target_is_a_clear_error():
    from macformer.data import ScenarioError

    valid = np.ones((2, 6), bool)
    valid[1, :3] = False
    window = make_scenario(np.zeros((2, 6, 2)), valid=valid, num_observed=3)
    with pytest.raises(ScenarioError, match="targets: 'ghost' is not a track of the scenario"):
        pack_batches(window, targets=["ghost"])
    with pytest.raises(ScenarioError, match="targets: 'agent1' has no observed step"):
        pack_batches(window, targets=["agent1"])


# --- agent-centric geometry ---------------------------------------------------------------


def test_relative_motion_by_hand():
    segment = np.stack([np.arange(31.0), np.zeros(31)], axis=1)[None, None]  # [1, 1, 31, 2] along +x
    positions = np.array([[[5.2, 2.0], [40.0, -3.0]]])  # [1, 2, 2]
    valid = np.ones((1, 2), bool)
    seg_valid = np.ones((1, 1, 31), bool)
    out, mask = relative_motions(positions, valid, segment, seg_valid, heading=np.array([0.0]))
    np.testing.assert_allclose(out[0, 0, 0], [np.hypot(0.2, 2.0), 0.2 / np.hypot(0.2, 2.0), 2.0 / np.hypot(0.2, 2.0)])
    np.testing.assert_allclose(out[0, 0, 1], [np.hypot(10, 3), 10 / np.hypot(10, 3), -3 / np.hypot(10, 3)])
    turned, _ = relative_motions(positions, valid, segment, seg_valid, heading=np.array([np.pi / 2]))
    np.testing.assert_allclose(turned[0, 0, 0, 1:], [out[0, 0, 0, 2], -out[0, 0, 0, 1]], atol=1e-12)
    assert mask.all()


def test_frames_round_trip():
    rng = np.random.default_rng(2)
    points = rng.normal(size=(4, 6, 2)) * 30
    origin, heading = rng.normal(size=(4, 2)), rng.uniform(-np.pi, np.pi, 4)
    np.testing.assert_allclose(from_frame(to_frame(points, origin, heading), origin, heading), points, atol=1e-9)
    local = to_frame(origin[:, None, :], origin, heading)
    np.testing.assert_allclose(local, 0.0, atol=1e-12)


KEYS = ("motion", "map_points", "map_valid", "relative_motion", "relative_valid")


@pytest.mark.parametrize("angle, shift", [(0.0, (1500.0, -2300.0)), (2.1, (0.0, 0.0)), (-0.7, (4.0e4, 3.0e4))])
def test_agent_centric_features_are_invariant_to_moving_the_scene(av2_scenario, angle, shift):
    window = cut_window(av2_scenario, AV1)
    _, (reference,) = _features(window)
    _, (moved,) = _features(transformed(window, angle, shift))
    for key in KEYS:
        np.testing.assert_allclose(moved[key], reference[key], atol=1e-5, err_msg=key)


def test_float32_packing_stays_close_to_float64():
    scenario = read_scenario(sorted(NGSIM_VAL.iterdir())[0])
    window = cut_window(scenario, AV1)
    _, exact = _features(transformed(window, 0.3, (3.0e4, -2.0e4)), dtype=np.float64)
    _, single = _features(transformed(window, 0.3, (3.0e4, -2.0e4)), dtype=np.float32)
    assert len(single) == len(exact) > 1  # NGSIM scenes have more than 32 scored tracks
    for batch_exact, batch_single in zip(exact, single):
        for key in ("motion", "map_points", "relative_motion"):
            np.testing.assert_allclose(batch_single[key], batch_exact[key], atol=2e-4, err_msg=key)
