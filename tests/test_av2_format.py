"""Reading and writing the Argoverse 2 format, on the real shared scenarios."""

import numpy as np
import pytest

from macformer.data import iter_scenario_dirs, read_scenario, write_scenario
from macformer.data.av2 import AV2_SCHEMA, scenario_files

from conftest import AV2_FIXTURE, NGSIM_TRAIN, NGSIM_VAL
from scenario_equality import assert_scenarios_equal


def test_av2_fixture_counts(av2_scenario):
    assert av2_scenario.tracks.num_tracks == 58
    assert av2_scenario.num_timesteps == 110
    assert av2_scenario.num_observed == 50
    assert av2_scenario.focal_track_id == "138951"
    assert len(av2_scenario.lane_map.lanes) == 71
    assert av2_scenario.city == "austin"
    focal = av2_scenario.tracks.index("138951")
    assert av2_scenario.tracks.categories[focal] == 3
    assert av2_scenario.tracks.valid[focal].all()  # the focal track is present at every step


def test_av2_fixture_values_match_the_parquet_rows(av2_scenario):
    import pyarrow.parquet as pq

    table = pq.read_table(scenario_files(AV2_FIXTURE)[0]).to_pydict()
    row = 1234
    i = av2_scenario.tracks.index(table["track_id"][row])
    t = table["timestep"][row]
    assert av2_scenario.tracks.valid[i, t]
    assert av2_scenario.tracks.position[i, t].tolist() == [table["position_x"][row], table["position_y"][row]]
    assert av2_scenario.tracks.heading[i, t] == table["heading"][row]
    assert av2_scenario.tracks.valid.sum() == len(table["track_id"])  # one valid cell per row


def test_av2_dangling_lane_references_are_dropped(av2_scenario):
    lanes = av2_scenario.lane_map.lanes
    for lane in lanes.values():
        for ref in (*lane.predecessors, *lane.successors, lane.left_neighbor_id, lane.right_neighbor_id):
            assert ref is None or ref in lanes


@pytest.mark.parametrize("root, count", [(NGSIM_TRAIN, 64), (NGSIM_VAL, 36)])
def test_every_ngsim_scenario_reads(root, count):
    folders = list(iter_scenario_dirs(root))
    assert len(folders) == count
    for folder in folders:
        scenario = read_scenario(folder)
        assert scenario.num_timesteps == 50 and scenario.num_observed == 20
        focal = scenario.tracks.index(scenario.focal_track_id)
        assert scenario.tracks.valid[focal].all()
        assert len(scenario.lane_map.lanes) > 0


def test_av2_write_read_round_trip(av2_scenario, tmp_path):
    folder = write_scenario(av2_scenario, tmp_path)
    assert_scenarios_equal(read_scenario(folder), av2_scenario)


def test_written_parquet_has_the_av2_schema(av2_scenario, tmp_path):
    import pyarrow.parquet as pq

    folder = write_scenario(av2_scenario, tmp_path)
    written = pq.read_table(scenario_files(folder)[0])
    original = pq.read_table(scenario_files(AV2_FIXTURE)[0])
    assert written.schema.remove_metadata() == AV2_SCHEMA
    assert [f.type for f in original.schema] == [f.type for f in AV2_SCHEMA]
    # Same rows in the same order (AV2 sorts by track, then timestep).
    for name in ("track_id", "timestep", "position_x", "observed"):
        assert written.column(name).to_pylist() == original.column(name).to_pylist()


def test_missing_frames_survive_the_round_trip(tmp_path):
    scenario = read_scenario(AV2_FIXTURE)
    scenario.tracks.valid[3, 10:15] = False  # a gap inside a track
    scenario.tracks.position[3, 10:15] = 0.0
    scenario.tracks.heading[3, 10:15] = 0.0
    scenario.tracks.velocity[3, 10:15] = 0.0
    back = read_scenario(write_scenario(scenario, tmp_path))
    assert not back.tracks.valid[3, 10:15].any()
    np.testing.assert_array_equal(back.tracks.valid, scenario.tracks.valid)


def test_written_files_load_with_the_official_av2_devkit(av2_scenario, tmp_path):
    serialization = pytest.importorskip(
        "av2.datasets.motion_forecasting.scenario_serialization", reason="av2 devkit not installed"
    )
    map_api = pytest.importorskip("av2.map.map_api", reason="av2 devkit map API not installed")
    folder = write_scenario(av2_scenario, tmp_path)
    parquet, map_json = scenario_files(folder)
    official = serialization.load_argoverse_scenario_parquet(parquet)
    assert official.focal_track_id == "138951" and len(official.tracks) == 58
    assert len(official.timestamps_ns) == 110
    focal = next(t for t in official.tracks if t.track_id == "138951")
    i = av2_scenario.tracks.index("138951")
    np.testing.assert_allclose([s.position for s in focal.object_states], av2_scenario.tracks.position[i])
    static_map = map_api.ArgoverseStaticMap.from_json(map_json)
    assert len(static_map.vector_lane_segments) == 71
