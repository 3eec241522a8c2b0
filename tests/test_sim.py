"""The SUMO training-data engine: AV2 round trip, geometry, determinism."""

import hashlib
import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("sumo", reason="the sim extra (eclipse-sumo) is not installed")

from macformer.data import AV1, iter_scenario_dirs, read_scenario  # noqa: E402
from macformer.sim.convert import front_to_centre, lane_map_from_net, tracks_from_fcd, yaw_from_sumo_angle  # noqa: E402
from macformer.sim.generate import generate  # noqa: E402
from macformer.sim.network import GREEN_STRETCH, SPEED_LIMIT_MPS, NetworkSpec, _randomise_tls_plans, build_network, random_spec  # noqa: E402
from macformer.sim.statistics import agent_statistics, centerline_segments, distance_to_segments, summarize  # noqa: E402
from macformer.sim.traffic import random_traffic, simulate  # noqa: E402
from macformer.sim.windows import FOCAL_TYPES, FREEWAY_WARMUP_S  # noqa: E402

from synthetic import realism_statistics  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("sumo") / "data"
    summary = generate(out, 8, seed=12, protocol=AV1, workers=1, progress=False)  # an urban network (seed 11 draws a freeway)
    return out, summary


@pytest.fixture(scope="module")
def simulation(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("sim")
    rng = np.random.default_rng(7)
    net = build_network(random_spec(rng), rng, workdir)
    traffic = random_traffic(rng, 80.0)
    vehicles, persons = simulate(net, traffic, workdir)
    return net, traffic, vehicles, persons


def test_generated_scenarios_round_trip_through_the_av2_reader(dataset):
    out, summary = dataset
    folders = list(iter_scenario_dirs(out))
    assert len(folders) == summary["scenarios"] == 8
    with_av = 0
    for folder in folders:
        scenario = read_scenario(folder)
        assert scenario.num_timesteps == 50 and scenario.num_observed == 20
        focal = scenario.tracks.index(scenario.focal_track_id)
        assert scenario.tracks.categories[focal] == 3 and scenario.tracks.valid[focal].all()
        moved = np.linalg.norm(scenario.tracks.position[focal, -1] - scenario.tracks.position[focal, 0])
        assert moved > 2.0
        # the nearest other vehicle present at every step plays the AV; a window may have none
        others = range(1, len(scenario.tracks.ids))
        full_vehicle = any(scenario.tracks.object_types[i] in FOCAL_TYPES and scenario.tracks.valid[i].all() for i in others)
        assert ("AV" in scenario.tracks.ids) == full_vehicle
        with_av += "AV" in scenario.tracks.ids
        assert set(scenario.tracks.object_types) <= {"vehicle", "bus", "cyclist", "pedestrian"}
        assert len(scenario.lane_map.lanes) > 0
        assert any(lane.is_intersection for lane in scenario.lane_map.lanes.values())
    assert with_av > 0 and 0.0 < summary["turning_share"] <= 1.0


def test_focal_tracks_lie_on_centerlines(dataset):
    out, _ = dataset
    distances = []
    for folder in iter_scenario_dirs(out):
        scenario = read_scenario(folder)
        focal = scenario.tracks.position[scenario.tracks.index(scenario.focal_track_id)]
        distances.append(distance_to_segments(focal, centerline_segments(scenario.lane_map)))
    median = float(np.median(np.concatenate(distances)))
    assert median < 0.5, median


def test_drivers_are_not_glued_to_the_centreline(dataset):
    """The sublane model with lcSigma: moving cars drift off the lane centre like real ones, by decimetres."""
    out, _ = dataset
    lateral = summarize(agent_statistics(out, AV1.history, AV1.future, limit=8))["lateral_offset_moving_m"]
    assert 0.05 < lateral["p50"] < 0.5, lateral  # 0.01 m without lcSigma


def test_each_network_has_its_own_speed_limit_on_every_road_lane(tmp_path):
    """Cars cruise at many speeds, not all near netgenerate's one default (13.89 m/s); sidewalks stay on fast networks."""
    import sumolib

    specs = {seed: random_spec(np.random.default_rng(seed)) for seed in range(40)}
    limits = {seed: spec.speed_limit_mps for seed, spec in specs.items() if spec.kind != "freeway"}
    assert all(SPEED_LIMIT_MPS[0] <= v <= SPEED_LIMIT_MPS[1] for v in limits.values()) and np.std(list(limits.values())) > 1.5
    assert 0 < sum(spec.kind == "freeway" for spec in specs.values()) < 20
    seed = max(limits, key=limits.get)  # the fastest urban one: netgenerate's sidewalk guess stops at 13.89 m/s by default
    assert limits[seed] > 13.89
    rng = np.random.default_rng(seed)
    spec = random_spec(rng)
    net = sumolib.net.readNet(str(build_network(spec, rng, tmp_path)))
    road = [lane for edge in net.getEdges() for lane in edge.getLanes() if lane.allows("passenger")]
    assert road and all(lane.getSpeed() == pytest.approx(spec.speed_limit_mps, abs=0.01) for lane in road)
    assert any(lane.allows("pedestrian") and not lane.allows("passenger") for edge in net.getEdges() for lane in edge.getLanes())


def test_urban_junctions_lie_as_far_apart_as_arterial_signals(tmp_path):
    """Blocks of 60-300 m kept fast cars braking for the next junction (median edge 56-149 m on seeds 0-11; now 179-391 m)."""
    import sumolib

    kinds = set()
    for seed in range(4):
        rng = np.random.default_rng(seed)
        spec = random_spec(rng, freeway_share=0.0)
        (workdir := tmp_path / str(seed)).mkdir()
        net = sumolib.net.readNet(str(build_network(spec, rng, workdir)))
        # edges between junctions; the few-metre edges that start turn lanes are left out
        blocks = [edge.getLength() for edge in net.getEdges() if edge.allows("passenger") and edge.getLength() > 20]
        assert np.median(blocks) > 150, (spec.kind, spec.options, np.median(blocks))
        kinds.add(spec.kind)
    assert len(kinds) >= 2, kinds


def test_a_freeway_has_an_on_ramp_a_lane_drop_and_no_pedestrians(tmp_path):
    import sumolib

    spec = NetworkSpec("freeway", 5, 4, 0, 29.0, ())
    net = sumolib.net.readNet(str(build_network(spec, np.random.default_rng(0), tmp_path)))
    lanes = {edge.getID(): edge.getLaneNumber() for edge in net.getEdges()}
    assert lanes["main0"] == 4 and lanes["main2"] == 2 and lanes["on_ramp"] == lanes["off_ramp"] == 1
    assert any("OnRamp" in edge for edge in lanes)  # netconvert's acceleration lane; at the off-ramp two lanes end instead
    assert all(lane.getSpeed() == pytest.approx(29.0) for lane in net.getEdge("main1").getLanes())
    assert not any(lane.allows("pedestrian") or lane.allows("bicycle") for edge in net.getEdges() for lane in edge.getLanes())


def test_freeway_simulations_give_dense_traffic_windows_after_their_longer_warm_up(tmp_path):
    """Vehicles enter at speed at the main line's start or the on-ramp; windows start after the queues had time to form."""
    summary = generate(tmp_path / "data", 4, seed=5, protocol=AV1, workers=1, progress=False, freeway_share=1.0)
    assert summary["scenarios"] == 4 and summary["networks"]["freeway"] == 1
    for folder in iter_scenario_dirs(tmp_path / "data"):
        scenario = read_scenario(folder)
        assert set(scenario.tracks.object_types) <= {"vehicle", "bus"}  # no cyclists or pedestrians on a freeway
        assert scenario.city == "sumo-freeway"
        assert scenario.start_timestamp_ns >= FREEWAY_WARMUP_S * 1e9


def test_cruising_share_by_speed_band():
    stats = realism_statistics(
        4,
        speed_mps=[0.0, 9.0, 10.0, 12.0],  # one standing, two at 8-11 m/s, one at 11-14
        speed_change_mps=[0.0, 0.5, 3.0, 0.2],
    )  # of the two at 8-11, one keeps its speed
    cruising = summarize(stats)["cruising_share_by_speed"]
    assert cruising == {"2-5": None, "5-8": None, "8-11": 0.5, "11-14": 1.0, "14-inf": None}


def test_fast_share_counts_moving_vehicles_only():
    stats = realism_statistics(5, speed_mps=[0.0, 1.0, 9.0, 17.0, 25.0])  # two not moving (< 2 m/s), two of three at >= 17 m/s
    summary = summarize(stats)
    assert summary["fast_share_of_moving"] == pytest.approx(2 / 3) and summary["speed_moving_mps"]["p50"] == 17.0
    assert summarize(stats | {"speed_mps": np.zeros(5)})["fast_share_of_moving"] is None


def digest(root: Path) -> dict[str, str]:
    """Each file under root, by relative path, to its SHA-256."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_same_seed_gives_byte_identical_files_whatever_the_workers(dataset, tmp_path):
    out, _ = dataset
    again = tmp_path / "again"
    generate(again, 8, seed=12, protocol=AV1, workers=2, progress=False)

    assert digest(again) == digest(out)
    other = tmp_path / "other"
    generate(other, 2, seed=13, protocol=AV1, workers=1, progress=False)
    assert set(digest(other).values()).isdisjoint(digest(out).values())


def test_a_local_ray_run_writes_the_same_bytes(dataset, tmp_path):
    """The simulations as Ray tasks on a local Ray instance (ray.init(num_cpus=2)): the same files, byte for byte."""
    pytest.importorskip("ray")
    out, _ = dataset
    on_ray = tmp_path / "ray"
    summary = generate(on_ray, 8, seed=12, protocol=AV1, workers=2, progress=False, ray="local")
    assert digest(on_ray) == digest(out) and summary["scenarios"] == 8


def test_a_crashed_simulation_is_skipped_and_its_quota_made_up(tmp_path, monkeypatch):
    import macformer.sim.generate as generate_module
    from macformer.sim.tools import SimulatorCrash

    def simulate_or_crash(net, traffic, workdir):
        if "sim0-" in str(workdir):  # the first simulation crashes, as SUMO's sublane model sometimes does
            raise SimulatorCrash("sumo was killed by signal 11")
        return simulate(net, traffic, workdir)

    monkeypatch.setattr(generate_module, "simulate", simulate_or_crash)
    # seed 9: a grid network makes up the quota (10 s; seed 11's random network took 40 s)
    summary = generate(tmp_path / "data", 3, seed=9, protocol=AV1, workers=1, progress=False)
    assert summary["scenarios"] == 3 and summary["crashed_simulations"] == 1 and summary["simulations"] == 2
    assert not any(path.name.startswith("sumo-9-00000") for path in (tmp_path / "data").iterdir())


def test_a_simulation_that_crashes_once_is_run_again_and_writes_what_a_clean_run_writes(tmp_path, monkeypatch):
    """SUMO's crashes are not repeatable (`--seed 25` skipped 1 simulation in one run, 2 in another): one retry
    makes the data a seed gives independent of whether SUMO crashed on the way."""
    import macformer.sim.generate as generate_module
    from macformer.sim.tools import SimulatorCrash

    # seed 12: one spider network, 4 s (seed 9's first network crashed SUMO for real, twice, in one run)
    clean = generate(tmp_path / "clean", 3, seed=12, protocol=AV1, workers=1, progress=False)
    calls = []

    def crash_first_try_of_sim0(net, traffic, workdir):
        calls.append(workdir)
        if "sim0-" in str(workdir) and len(calls) == 1:
            raise SimulatorCrash("sumo was killed by signal 11")
        return simulate(net, traffic, workdir)

    monkeypatch.setattr(generate_module, "simulate", crash_first_try_of_sim0)
    retried = generate(tmp_path / "retried", 3, seed=12, protocol=AV1, workers=1, progress=False)
    assert retried["crashed_simulations"] == 0 and retried["retried_simulations"] == 1
    assert retried["simulations"] == clean["simulations"] == 1
    clean_files = digest(tmp_path / "clean")
    assert len(clean_files) >= 3 and digest(tmp_path / "retried") == clean_files


def test_an_internal_sumo_error_mid_run_counts_as_a_crash(simulation, tmp_path, monkeypatch):
    """SUMO's sublane model sometimes quits with an error on a random network: skip it, do not stop the generation."""
    import macformer.sim.traffic as traffic_module
    from macformer.sim.tools import SimulatorCrash

    net, traffic, _, _ = simulation
    real_run = traffic_module.run

    def run_or_fail(command, cwd):
        if command[0].endswith("sumo"):
            raise RuntimeError("sumo failed: Error: Request lateral offset of vehicle 'car88' for invalid lane | Quitting.")
        return real_run(command, cwd)

    monkeypatch.setattr(traffic_module, "run", run_or_fail)
    with pytest.raises(SimulatorCrash, match="invalid lane"):
        simulate(net, traffic, tmp_path)


def test_traffic_light_plans_stretch_green_phases_only(tmp_path):
    tll = tmp_path / "plain.tll.xml"
    phases = [("GGrr", 31.0), ("yyrr", 3.0), ("rrGG", 31.0), ("rryy", 3.0), ("rrrr", 2.0)]
    logics = "".join(
        f'<tlLogic id="{name}" type="static" programID="0" offset="0">'
        + "".join(f'<phase duration="{d}" state="{state}"/>' for state, d in phases)
        + "</tlLogic>"
        for name in "ab"
    )
    tll.write_text(f"<tlLogics>{logics}</tlLogics>")
    _randomise_tls_plans(tll, np.random.default_rng(3))
    for logic in ET.parse(tll).getroot().iter("tlLogic"):
        durations = [float(phase.get("duration")) for phase in logic.iter("phase")]
        stretch = durations[0] / 31.0
        assert GREEN_STRETCH[0] <= stretch <= GREEN_STRETCH[1] and stretch != 1.0
        assert durations == pytest.approx([31.0 * stretch, 3.0, 31.0 * stretch, 3.0, 2.0], abs=0.05)  # yellow, all-red kept
        assert 0.0 <= float(logic.get("offset")) <= sum(durations)
    stretches = [float(phase.get("duration")) for phase in ET.parse(tll).getroot().iter("phase") if phase.get("state") == "GGrr"]
    assert stretches[0] == stretches[1]  # one factor per network: its signals keep a common cycle


def test_sumo_angle_and_front_bumper_conversion():
    yaw = yaw_from_sumo_angle(np.array([0.0, 90.0, 180.0, 270.0]))  # north, east, south, west
    np.testing.assert_allclose(np.cos(yaw), [0, 1, 0, -1], atol=1e-12)
    np.testing.assert_allclose(np.sin(yaw), [1, 0, -1, 0], atol=1e-12)
    x, y = front_to_centre(np.array([10.0]), np.array([20.0]), yaw[:1], np.array([5.0]))  # heading north
    np.testing.assert_allclose([x[0], y[0]], [10.0, 17.5])


def test_vehicle_centres_sit_half_a_length_behind_sumos_front_position(simulation):
    """On straight lanes, SUMO's `pos` (front bumper along the lane) = our centre's lane position + length/2 along the
    vehicle's heading: length/2 x cos(heading against the lane) along the lane (a slow vehicle moving sideways in the
    sublane model points off the lane's direction)."""
    import sumolib

    net_path, traffic, vehicles, persons = simulation
    net = sumolib.net.readNet(str(net_path), withInternal=True)
    tracks = tracks_from_fcd(vehicles, persons, traffic.lengths)
    rows = pq.read_table(vehicles).to_pydict()
    pieces: dict[str, list[int]] = {}  # SUMO id -> its tracks (a teleport starts a new piece, "<id>#1")
    for i, track_id in enumerate(tracks.ids):
        pieces.setdefault(track_id.split("#")[0], []).append(i)
    checked = 0
    for k in range(0, len(rows["vehicle_id"]), 37):
        lane = net.getLane(rows["vehicle_lane"][k])
        shape = np.array(lane.getShape())
        if len(shape) != 2 or lane.getEdge().getFunction() == "internal" or rows["vehicle_id"][k] not in pieces:
            continue
        length = traffic.lengths[rows["vehicle_type"][k]]
        front = rows["vehicle_pos"][k]
        if front < length + 1 or front > lane.getLength() - 1:
            continue  # the centre would lie on the previous lane
        step = round(rows["timestep_time"][k] / 0.1)
        track = next(i for i in pieces[rows["vehicle_id"][k]] if tracks.valid[i, step])
        centre = tracks.position[track, step]
        direction = (shape[1] - shape[0]) / np.linalg.norm(shape[1] - shape[0])
        along = float((centre - shape[0]) @ direction) * lane.getLength() / np.linalg.norm(shape[1] - shape[0])
        yaw = yaw_from_sumo_angle(rows["vehicle_angle"][k])
        heading_along_lane = float(np.array([np.cos(yaw), np.sin(yaw)]) @ direction)  # cos of the angle to the lane
        assert along == pytest.approx(front - length / 2 * heading_along_lane, abs=0.15)
        checked += 1
    assert checked > 20


def test_lane_map_of_a_network(simulation):
    net_path = simulation[0]
    lane_map, ids = lane_map_from_net(net_path)
    import sumolib

    lane_map.validate()  # every reference points to a lane in the map
    net = sumolib.net.readNet(str(net_path), withInternal=True)
    sidewalks = [lane.getID() for edge in net.getEdges() for lane in edge.getLanes() if lane.getPermissions() == {"pedestrian"}]
    assert sidewalks and not set(sidewalks) & set(ids)  # sidewalks are not lanes of the map
    internal = [lane_map.lanes[i] for sumo_id, i in ids.items() if sumo_id.startswith(":")]
    assert internal and all(lane.predecessors and lane.successors for lane in internal)
    widths = [np.linalg.norm(lane.left_boundary[0, :2] - lane.right_boundary[0, :2]) for lane in lane_map.lanes.values()]
    assert 2.0 < np.median(widths) < 4.5


def test_generate_command(tmp_path):
    summary_file = tmp_path / "summary.json"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "macformer",
            "generate",
            "--out",
            str(tmp_path / "d"),
            "--scenarios",
            "3",
            "--seed",
            "6",
            "--workers",
            "1",
            "--freeway-share",
            "0",
            "--windows-per-simulation",
            "2",
            "--summary",
            str(summary_file),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "wrote 3 av1 scenarios from 2 simulations" in result.stdout
    summary = json.loads(summary_file.read_text())
    assert summary["scenarios"] == 3 and summary["scenarios_per_cpu_minute"] > 0
    assert summary["networks"]["freeway"] == 0 and sum(summary["networks"].values()) == summary["simulations"]
    # Two windows from the first simulation, the third from the second: scenario ids sumo-SEED-SIMULATION-WINDOW.
    names = sorted(folder.name for folder in iter_scenario_dirs(tmp_path / "d"))
    assert names == ["sumo-6-00000-000", "sumo-6-00000-001", "sumo-6-00001-000"]


def test_generated_scenarios_load_with_the_official_av2_devkit(dataset):
    serialization = pytest.importorskip(
        "av2.datasets.motion_forecasting.scenario_serialization", reason="av2 devkit not installed"
    )
    map_api = pytest.importorskip("av2.map.map_api", reason="av2 devkit map API not installed")
    out, _ = dataset
    for folder in list(iter_scenario_dirs(out))[:3]:
        ours = read_scenario(folder)
        official = serialization.load_argoverse_scenario_parquet(folder / f"scenario_{folder.name}.parquet")
        assert official.focal_track_id == ours.focal_track_id and len(official.tracks) == ours.tracks.num_tracks
        static_map = map_api.ArgoverseStaticMap.from_json(folder / f"log_map_archive_{folder.name}.json")
        assert len(static_map.vector_lane_segments) == len(ours.lane_map.lanes)
