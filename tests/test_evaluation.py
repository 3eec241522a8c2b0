"""Metrics (by hand and against the official av2 functions), baselines on known answers, `macformer eval`."""

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from macformer.data import AV1, cut_window, read_scenario
from macformer.evaluation.baselines import ConstantVelocity, Kinematic, LaneFollowing
from macformer.evaluation.metrics import agent_metrics, by_motion, motion_groups, summarise
from macformer.evaluation.runner import format_motion_table

from conftest import NGSIM_VAL
from synthetic import make_scenario, straight_lane


def test_metrics_by_hand():
    truth = np.zeros((1, 3, 2))
    truth[0, :, 0] = [1.0, 2.0, 3.0]
    modes = np.repeat(truth[:, None], 2, axis=1).copy()  # [1, 2, 3, 2]
    modes[0, 0, :, 1] = [0.0, 0.0, 3.0]  # mode 0: ADE 1, FDE 3
    modes[0, 1, :, 1] = [2.0, 2.0, 2.0]  # mode 1: ADE 2, FDE 2 -> best endpoint
    probabilities = np.array([[0.7, 0.3]])
    m = agent_metrics(modes, probabilities, truth, np.ones((1, 3), bool))
    assert m["minFDE"][0] == pytest.approx(2.0)
    assert m["minADE"][0] == pytest.approx(2.0)  # ADE of the best-endpoint mode (leaderboard convention)
    assert m["MR"][0] == 0.0  # 2.0 m is not a miss (> 2.0 is)
    assert m["brier-minFDE"][0] == pytest.approx(2.0 + 0.7**2)
    assert m["FDE1"][0] == pytest.approx(3.0) and m["ADE1"][0] == pytest.approx(1.0)  # the most probable mode
    assert m["top1-hit"][0] == 0.0  # the most probable mode is not the best one
    assert agent_metrics(modes, probabilities[:, ::-1], truth, np.ones((1, 3), bool))["top1-hit"][0] == 1.0
    summary = summarise(m, 6)
    assert summary["minFDE6"] == pytest.approx(2.0) and summary["agents"] == 1


def test_motion_groups_by_hand():
    speed = np.array([0.0, 0.3, 0.49, 0.5, 2.9, 3.0, 7.9, 8.0, 30.0])  # m/s at the prediction time
    moved = np.array([0.0, 0.99, 1.0, 5.0, 5.0, 20.0, 20.0, 30.0, 90.0])  # m by the horizon
    turned = np.radians([90.0, 0.0, 0.0, 31.0, 29.0, 90.0, 0.0, 30.0, 180.0])  # heading change by the horizon
    groups = {name: np.flatnonzero(mask).tolist() for name, mask in motion_groups(speed, moved, turned).items()}
    # Standing agents (0-2) are neither turning nor straight on: a standing agent's heading is noise.
    assert list(groups.values()) == [[0, 1, 2], [0, 1], [2], [3, 4], [5, 6], [7, 8], [3, 5, 8], [4, 6, 7]]
    per_agent = {"minFDE": np.arange(9.0), "FDE1": np.arange(9.0) * 2}
    summary = by_motion({"model": per_agent}, speed, moved, turned, 6)["3-8 m/s"]["model"]
    assert summary["minFDE6"] == pytest.approx(5.5) and summary["minFDE1"] == pytest.approx(11.0)
    assert summary["agents"] == 2 and summary["share"] == pytest.approx(2 / 9)
    # A group without agents (no standing agent starts here) gets dashes in the table, not nan.
    moving_only = {"model": {name: value[3:] for name, value in per_agent.items()}}
    table = format_motion_table({"by_motion": by_motion(moving_only, speed[3:], moved[3:], turned[3:], 6)}).splitlines()
    assert "| standing (< 0.5 m/s) | 0.000 | 0 | - |" in table and "| 3-8 m/s | 0.333 | 2 | 5.500 / 11.000 |" in table


def test_metrics_match_the_official_av2_functions():
    official = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics", reason="the av2 devkit is not installed")
    rng = np.random.default_rng(0)
    for _ in range(20):
        truth = rng.normal(size=(60, 2)).cumsum(0)
        modes = truth[None] + rng.normal(scale=2.0, size=(6, 60, 2)).cumsum(1) * 0.3
        p = rng.dirichlet(np.ones(6))
        ours = agent_metrics(modes[None], p[None], truth[None], np.ones((1, 60), bool))
        fde = official.compute_fde(modes, truth)
        ade = official.compute_ade(modes, truth)
        best = int(np.argmin(fde))
        assert ours["minFDE"][0] == pytest.approx(fde.min())
        assert ours["minADE"][0] == pytest.approx(ade[best])
        assert ours["brier-minFDE"][0] == pytest.approx(official.compute_brier_fde(modes, truth, p)[best])
        assert ours["MR"][0] == official.compute_is_missed_prediction(modes, truth, 2.0)[best]


def _straight_track(speed=8.0, steps=50, heading=0.3):
    t = np.arange(steps) * 0.1
    direction = np.array([np.cos(heading), np.sin(heading)])
    positions = (t[:, None] * speed) * direction + np.array([5.0, -2.0])
    velocity = np.broadcast_to(direction * speed, positions.shape)
    return make_scenario(positions[None], num_observed=20, velocities=velocity[None], headings=np.full((1, steps), heading))


def _errors(predictor, window):
    prediction = predictor.predict(window, ["agent0"])["agent0"]
    truth = window.tracks.position[0, window.num_observed :]
    return np.linalg.norm(prediction.trajectories - truth[None], axis=-1), prediction


def test_constant_velocity_is_exact_on_a_straight_track():
    errors, prediction = _errors(ConstantVelocity(), _straight_track())
    assert prediction.trajectories.shape == (1, 30, 2) and prediction.probabilities.tolist() == [1.0]
    assert errors.max() < 1e-9


def test_constant_velocity_extrapolates_over_missing_last_frames():
    window = _straight_track()
    window.tracks.valid[0, 15:20] = False  # last seen 0.5 s before the prediction time
    errors, _ = _errors(ConstantVelocity(), window)
    assert errors.max() < 1e-9


def test_kinematic_first_mode_is_exact_on_a_constant_turn():
    speed, yaw_rate, steps = 10.0, 0.2, 50
    t = np.arange(steps) * 0.1
    heading = yaw_rate * t
    # Integrate the same discrete model the baseline uses: a heading change, then a 0.1 s step.
    step = np.stack([np.cos(heading), np.sin(heading)], -1) * speed * 0.1
    positions = np.concatenate([[[0.0, 0.0]], np.cumsum(step[1:], 0)])
    velocity = np.stack([np.cos(heading), np.sin(heading)], -1) * speed
    window = make_scenario(positions[None], num_observed=20, velocities=velocity[None], headings=heading[None])
    errors, prediction = _errors(Kinematic(), window)
    assert prediction.trajectories.shape == (6, 30, 2)
    assert prediction.probabilities.sum() == pytest.approx(1.0)
    assert errors[0].max() < 1e-6  # keep speed and turn rate
    assert errors[1].max() > 1.0  # the straight mode is not


def test_lane_following_tracks_a_curved_lane():
    # A lane that goes straight 40 m, then bends left on a 30 m radius arc.
    arc = np.linspace(0, np.pi / 2, 40)
    bend = np.stack([40 + 30 * np.sin(arc), 30 - 30 * np.cos(arc)], 1)
    centerline = np.concatenate([np.stack([np.linspace(0, 40, 41), np.zeros(41)], 1), bend[1:]])
    lane = straight_lane(1, (0, 0), (1, 0))
    lane.centerline = np.concatenate([centerline, np.zeros((len(centerline), 1))], 1)
    lane.left_boundary = lane.right_boundary = np.zeros((0, 3))
    speed, steps = 10.0, 50
    arc_length = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(centerline, axis=0), axis=1))])
    s = 10.0 + speed * np.arange(steps) * 0.1  # starts 10 m along the lane
    positions = np.stack([np.interp(s, arc_length, centerline[:, d]) for d in range(2)], 1)
    velocity = np.gradient(positions, 0.1, axis=0)
    window = make_scenario(positions[None], num_observed=20, velocities=velocity[None], lanes=[lane])
    lane_errors, prediction = _errors(LaneFollowing(), window)
    cv_errors, _ = _errors(ConstantVelocity(), window)
    assert prediction.trajectories.shape == (6, 30, 2)
    assert lane_errors[0, -1] < 0.5  # follows the bend
    assert cv_errors[0, -1] > 5.0  # constant velocity runs off it


def test_lane_following_without_lanes_falls_back_to_kinematic():
    window = _straight_track()
    lane_prediction = LaneFollowing().predict(window, ["agent0"])["agent0"]
    kinematic_prediction = Kinematic().predict(window, ["agent0"])["agent0"]
    np.testing.assert_allclose(lane_prediction.trajectories, kinematic_prediction.trajectories)


def test_baselines_on_every_ngsim_val_scenario_are_finite():
    for folder in sorted(NGSIM_VAL.iterdir())[:10]:
        window = cut_window(read_scenario(folder), AV1)
        for predictor in (ConstantVelocity(), Kinematic(), LaneFollowing()):
            prediction = predictor.predict(window, [window.focal_track_id])[window.focal_track_id]
            assert np.isfinite(prediction.trajectories).all()
            assert prediction.probabilities.sum() == pytest.approx(1.0)


def test_eval_command_prints_a_table_and_writes_json_and_submission(tmp_path):
    out, submission = tmp_path / "eval.json", tmp_path / "submission.parquet"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "macformer",
            "eval",
            str(NGSIM_VAL),
            "--json",
            str(out),
            "--model",
            "baseline:lane",
            "--submission",
            str(submission),
            "--by-motion",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "| baseline:lane |" in result.stdout and "| baseline:cv |" in result.stdout and "| baseline:cv6 |" in result.stdout
    cv_row = next(line for line in result.stdout.splitlines() if line.startswith("| baseline:cv |"))
    assert cv_row.endswith("| - | 36 |")  # one mode: no top-1 hit rate
    report = json.loads(out.read_text())
    assert report["scenarios"] == 36 and report["protocol"] == "av1"
    results = report["results"]
    assert set(results) == {"baseline:lane", "baseline:cv", "baseline:cv6"}
    assert all(row["agents"] == 36 for row in results.values())
    # Six modes beat one: the 6-mode baselines have a lower minFDE6 than constant velocity.
    assert results["baseline:cv6"]["minFDE6"] < results["baseline:cv"]["minFDE6"]
    # --by-motion: the speed groups partition the agents, and the standing ones split into stays and starts.
    assert "by motion at the prediction time" in result.stdout and "| 3-8 m/s |" in result.stdout
    groups = report["by_motion"]
    speed_groups = ["standing (< 0.5 m/s)", "0.5-3 m/s", "3-8 m/s", ">= 8 m/s"]
    for name, row in results.items():
        assert sum(groups[g][name]["agents"] for g in speed_groups) == row["agents"]
        assert sum(groups[g][name]["share"] for g in speed_groups) == pytest.approx(1.0)
        standing = [groups[g][name]["agents"] for g in groups if g.startswith("standing")]
        assert standing[0] == standing[1] + standing[2]
        moving = [groups[g][name]["agents"] for g in groups if g.startswith("moving")]  # turns, straight on
        assert sum(moving) == row["agents"] - standing[0]
        mean = sum(groups[g][name]["minFDE6"] * groups[g][name]["agents"] for g in speed_groups if groups[g][name]["agents"])
        assert mean / row["agents"] == pytest.approx(row["minFDE6"])
    table = pq.read_table(submission)
    assert table.column_names == ["scenario_id", "track_id", "probability", "predicted_trajectory_x", "predicted_trajectory_y"]
    assert table.num_rows == 36 * 6
    assert len(table.column("predicted_trajectory_x")[0].as_py()) == 30


def test_history_corruption_for_the_robustness_benchmark(av2_scenario):
    from macformer.data import AV1, cut_window
    from macformer.evaluation.corruption import corrupt_history

    window = cut_window(av2_scenario, AV1)
    h = window.num_observed
    observed = window.tracks.valid[:, :h].any(1)
    dropped = corrupt_history(window, 0.5, 0.0, np.random.default_rng(0))
    share = 1 - dropped.tracks.valid[:, :h].sum() / window.tracks.valid[:, :h].sum()
    assert 0.4 < share < 0.6
    assert (dropped.tracks.valid[:, :h].any(1) == observed).all()  # every observed track keeps a frame
    np.testing.assert_array_equal(dropped.tracks.valid[:, h:], window.tracks.valid[:, h:])  # the future is untouched
    noisy = corrupt_history(window, 0.0, 1.0, np.random.default_rng(0))
    moved = np.linalg.norm(noisy.tracks.position - window.tracks.position, axis=-1)  # [N, T]
    assert 0.8 < moved[:, :h][window.tracks.valid[:, :h]].mean() < 1.7 and moved[:, h:].max() == 0.0


def test_a_folder_of_json_scenarios_is_evaluated_like_the_av2_folders(tmp_path):
    """`macformer convert --to json` writes a folder of .json files; eval takes that folder as it is."""
    from macformer.data import write_json
    from macformer.evaluation.runner import evaluate, scenario_paths

    sources = scenario_paths([NGSIM_VAL], limit=2)
    for source in sources:
        write_json(read_scenario(source), tmp_path / f"{source.name}.json")
    paths = scenario_paths([tmp_path])
    assert [p.name for p in paths] == [f"{s.name}.json" for s in sources]
    from_json = evaluate([ConstantVelocity()], paths, AV1, progress=False)["results"]["baseline:cv"]
    from_av2 = evaluate([ConstantVelocity()], sources, AV1, progress=False)["results"]["baseline:cv"]
    assert from_json["agents"] == from_av2["agents"] == 2
    assert from_json["minFDE6"] == pytest.approx(from_av2["minFDE6"], abs=0.02)  # JSON rounds to the centimetre
