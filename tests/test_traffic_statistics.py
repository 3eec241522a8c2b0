"""Traffic statistics of scenario sets (macformer.sim.statistics), on hand-made and real scenes."""

import numpy as np
import pytest

from conftest import AV2_FIXTURE, SHARED_DATA


def test_distance_to_lane_centerlines_is_exact():
    from macformer.sim.statistics import distance_to_segments

    segments = np.array([[[0.0, 0.0], [10.0, 0.0]], [[10.0, 0.0], [10.0, 10.0]]])  # an L-shaped centerline
    points = np.array([[5.0, 0.3], [10.4, 5.0], [-3.0, 4.0], [12.0, 12.0]])
    np.testing.assert_allclose(distance_to_segments(points, segments), [0.3, 0.4, 5.0, np.hypot(2, 2)])
    assert np.isinf(distance_to_segments(points, np.zeros((0, 2, 2)))).all()


def _quarter_turn(radius: float, side: float, steps: int = 50, speed: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """A car at `speed` m/s: straight on along +x until x = 0 (step 19), then a quarter circle of `radius` about
    (0, side * 15), side +1 left, -1 right; positions [steps, 2] and headings [steps]."""
    travel = speed * 0.1 * (np.arange(steps) - 19)  # [steps] m past x = 0
    angle = np.clip(travel, 0, None) / radius  # [steps] rad turned
    x = np.where(travel < 0, travel, radius * np.sin(angle))
    y = side * np.where(travel < 0, 15 - radius, 15 - radius * np.cos(angle))
    return np.stack([x, y], -1), side * angle


def test_traffic_statistics_measures_how_far_turning_cars_drive_inside_a_junction_lanes_arc():
    """A junction lane turns left on a quarter circle of 15 m, its mirror image right; one car on each turns on a
    circle of 14 m, 1 m inside the lane's arc (it cuts the corner), and a third drives straight on: both turning cars
    are 1 m from their junction lane and 1 m inward, on either side; the straight one is not a turning car."""
    from macformer.data.scenario import LaneMap, LaneSegment
    from macformer.sim.statistics import centerline_pieces, junction_turn_offsets

    arc = np.linspace(0, np.pi / 2, 46)
    none = np.zeros((0, 3))
    lanes = [LaneSegment(1, np.array([[-40.0, 0, 0], [0, 0, 0]]), none, none)]
    for lane_id, side in ((2, 1.0), (3, -1.0)):  # left and right turn lanes from the end of lane 1
        lanes.append(
            LaneSegment(
                lane_id,
                np.stack([15 * np.sin(arc), side * (15 - 15 * np.cos(arc)), 0 * arc], -1),
                none,
                none,
                is_intersection=True,
            )
        )
    pieces, in_junction = centerline_pieces(LaneMap({lane.id: lane for lane in lanes}))
    assert in_junction.sum() == 90 and len(pieces) == 91
    (left, left_heading), (right, right_heading) = _quarter_turn(14.0, 1.0), _quarter_turn(14.0, -1.0)
    straight = np.stack([np.linspace(-30, 0, 50), np.zeros(50)], -1)
    position = np.stack([left, right, straight])  # [3, 50, 2]
    heading = np.stack([left_heading, right_heading, np.zeros(50)])
    distance, inward = junction_turn_offsets(position, heading, np.full((3, 50), 5.0), 19, pieces, in_junction)
    np.testing.assert_allclose(distance[:2], 1.0, atol=0.01)  # the chords of the 2-degree polyline lie within 1 cm
    np.testing.assert_allclose(inward[:2], 1.0, atol=0.01)
    assert np.isnan(distance[2]) and np.isnan(inward[2])
    # Driving the lane's own arc: no offset either way.
    on_lane, on_heading = _quarter_turn(15.0, 1.0)
    distance, inward = junction_turn_offsets(on_lane[None], on_heading[None], np.full((1, 50), 5.0), 19, pieces, in_junction)
    assert distance[0] == pytest.approx(0.0, abs=0.01) and inward[0] == pytest.approx(0.0, abs=0.01)


def test_traffic_statistics_counts_standing_vehicles_that_start():
    from macformer.sim.statistics import summarize

    from synthetic import realism_statistics

    # four vehicles: two stand and stay, one stands and starts (2 m), one drives
    stats = realism_statistics(4, speed_mps=[0.0, 0.3, 0.1, 12.0], travel_m=[0.05, 0.9, 2.0, 36.0], lateral_m=np.full(4, 0.2))
    summary = summarize(stats)
    assert summary["standing_share"] == 0.75
    assert summary["standing_that_start_share"] == pytest.approx(1 / 3)
    assert summarize(stats | {"speed_mps": np.full(4, 10.0)})["standing_that_start_share"] is None


def test_traffic_statistics_keeps_the_sign_of_speed_changes(tmp_path):
    """One car speeds up, one brakes: the speed gain and constant velocity's along-track error keep their signs."""
    from macformer.data.av2 import write_scenario
    from macformer.sim.statistics import agent_statistics, summarize

    from synthetic import make_scenario

    t = np.arange(50) * 0.1  # AV1: 20 observed steps, 30 future ones
    accelerates = 10.0 * t + 0.5 * np.maximum(t - 1.9, 0) ** 2  # 10 m/s, then +1 m/s^2 from the prediction time
    brakes = 10.0 * t - 0.5 * np.maximum(t - 1.9, 0) ** 2
    positions = np.stack([np.stack([x, np.full(50, y)], -1) for x, y in ((accelerates, 0.0), (brakes, 20.0))])  # [2, 50, 2]
    write_scenario(make_scenario(positions, num_observed=20), tmp_path)
    stats = agent_statistics(tmp_path, history=20, future=30, limit=1)
    np.testing.assert_allclose(stats["speed_change_mps"], [3.0, -3.0], atol=0.1)  # 1 m/s^2 over 3 s
    # a t^2 / 2 = 4.5 m: constant velocity ends behind the faster car and ahead of the braking one
    np.testing.assert_allclose(stats["cv_along_m"], [-4.5, 4.5], atol=0.1)
    summary = summarize(stats)
    assert summary["mean_speed_gain_3s_by_speed_mps"]["8-11"] == pytest.approx(0.0, abs=0.05)
    assert summary["speed_change_3s_mps"]["p50"] == pytest.approx(3.0, abs=0.1)  # the magnitude, as before
    assert summarize({k: v[:1] for k, v in stats.items()})["cv_ahead_along_3s_moving_m"]["mean"] == pytest.approx(-4.5, abs=0.1)


def test_traffic_statistics_compares_sets_side_by_side(tmp_path):
    import json

    from macformer.sim import statistics

    out = tmp_path / "statistics.json"
    statistics.main(
        ["real=" + str(SHARED_DATA / "ngsim" / "val"), "fixture=" + str(AV2_FIXTURE.parent), "--limit", "2", "--json", str(out)]
    )
    sets = json.loads(out.read_text())["sets"]
    assert set(sets) == {"real", "fixture"}
    real = sets["real"]
    assert real["agents"] > 20 and 0 <= real["standing_share"] <= 1
    assert 0 < real["lateral_offset_moving_m"]["p50"] < 2 and real["jitter_m"]["p50"] < 0.05
    # Lankershim's first two windows hold cars turning through a junction, within a lane's width of its lanes
    assert real["junction_turning_vehicles"] > 0 and 0 < real["junction_lane_offset_turning_m"]["p50"] < 3.5
    assert sets["fixture"]["junction_turning_vehicles"] == 0 and sets["fixture"]["junction_inward_turning_m"] is None
    with pytest.raises(SystemExit):
        statistics.main(["no-equals-sign", "--json", str(out)])
