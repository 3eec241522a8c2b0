"""Training: the cache, loss going down, exact resume, and DDP equal to one process."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from macformer.data import cut_window, get_protocol, load_scenario
from macformer.evaluation.metrics import heading_change, turning
from macformer.evaluation.runner import evaluation_targets
from macformer.model import dataset
from macformer.model import train as train_module
from macformer.model.checkpoint import load_checkpoint, load_model, release_checkpoint, save_mixture
from macformer.model.dataset import (
    Augmentation,
    SampleSet,
    bow_junction_lanes,
    build_cache,
    collate,
    repeat_turns,
    repeated_indices,
    samples_of_scenario,
    turning_targets,
)
from macformer.model.train import CALIBRATION_STEPS, Trainer, build_parser, model_config
from macformer.model.train import main as train_main
from macformer.runtime.contract import POINT_ATTRIBUTE_INDEX
from macformer.runtime.reference_geometry import latest_observed_step

from conftest import NGSIM_TRAIN, NGSIM_VAL

COMMON = [
    "--data",
    str(NGSIM_TRAIN),
    "--val",
    str(NGSIM_VAL),
    "--targets",
    "scored",
    "--limit",
    "2",
    "--dim",
    "16",
    "--batch-size",
    "4",
    "--log-every",
    "1",
    "--cache-workers",
    "1",
    "--warmup-steps",
    "1",
    "--val-every",
    "1000",
    "--val-limit",
    "4",
    "--recipe",
    "paper",
]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    build_cache([NGSIM_TRAIN], root / "train", "av1", "scored", workers=1, limit=2)
    build_cache([NGSIM_VAL], root / "val", "av1", "focal", workers=1)
    return root


def _log(run):
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def test_cache_round_trip(cache):
    samples = SampleSet.load(cache / "train")
    first_scenario = sorted(NGSIM_TRAIN.iterdir())[0]
    direct = samples_of_scenario(first_scenario, "av1", "scored")
    assert len(samples) >= len(direct) > 1
    for i, expected in enumerate(direct):
        for name, value in expected.items():
            np.testing.assert_array_equal(samples.sample(i)[name], value, err_msg=name)
    assert samples.sample(0)["agent_valid"][0].any()  # slot 0 is the target
    assert len(SampleSet.load(cache / "val")) == 36
    # A second build with the same settings reuses the cache; other settings are refused.
    assert build_cache([NGSIM_TRAIN], cache / "train", "av1", "scored", workers=1, limit=2)["samples"] == len(samples)
    with pytest.raises(ValueError, match="other settings"):
        build_cache([NGSIM_TRAIN], cache / "train", "av1", "focal", workers=1, limit=2)


def test_a_cache_of_a_regenerated_folder_is_refused(tmp_path):
    """The cache is keyed by folder path; a folder whose files changed since (regenerated) must not reuse it."""
    data = tmp_path / "data"
    shutil.copytree(sorted(NGSIM_TRAIN.iterdir())[0], data / "scenario")
    build_cache([data], tmp_path / "cache", "av1", "focal", workers=1)
    assert build_cache([data], tmp_path / "cache", "av1", "focal", workers=1)["scenarios"] == 1  # unchanged: reused
    scenario_file = next((data / "scenario").glob("scenario_*.parquet"))
    scenario_file.write_bytes(scenario_file.read_bytes() + b"\0")
    with pytest.raises(ValueError, match="regenerated or changed"):
        build_cache([data], tmp_path / "cache", "av1", "focal", workers=1)


def test_a_cache_of_many_shards_loads_every_sample_in_order(tmp_path, monkeypatch):
    monkeypatch.setattr(dataset, "SHARD_SIZE", 5)  # each scenario's samples fill a shard of their own
    scenarios = sorted(NGSIM_TRAIN.iterdir())[:2]
    manifest = build_cache(scenarios, tmp_path / "train", "av1", "scored", workers=1)
    assert len(manifest["shards"]) == 2
    direct = [sample for scenario in scenarios for sample in samples_of_scenario(scenario, "av1", "scored")]
    samples = SampleSet.load(tmp_path / "train")
    assert len(samples) == len(direct) == manifest["samples"]
    for i, expected in enumerate(direct):
        for name, value in expected.items():
            loaded = samples.sample(i)[name]
            assert loaded.dtype == value.dtype, name
            np.testing.assert_array_equal(loaded, value, err_msg=f"sample {i}: {name}")


def test_repeat_weights_each_data_folder(tmp_path):
    first, second = sorted(NGSIM_TRAIN.iterdir())[:2]  # two scenario folders as two --data folders
    manifest = build_cache([first, second], tmp_path / "train", "av1", "scored", workers=1)
    a, b = manifest["samples_per_folder"]
    assert a == len(samples_of_scenario(first, "av1", "scored")) and a + b == manifest["samples"]
    epoch = repeated_indices(manifest, [3, 1])
    np.testing.assert_array_equal(np.bincount(epoch, minlength=a + b), [3] * a + [1] * b)
    np.testing.assert_array_equal(repeated_indices(manifest, None), np.arange(a + b))
    with pytest.raises(ValueError, match="one per folder"):
        repeated_indices(manifest, [2])
    with pytest.raises(ValueError, match="predates"):
        repeated_indices({"samples": a + b}, [3, 1])


def test_turning_targets_are_the_evaluation_turns_and_repeat_in_the_epoch(cache, tmp_path):
    """A cached sample turns exactly when `macformer eval --by-motion` counts its agent as turning
    (from world tracks, before packing); --turn-repeat multiplies only those samples."""
    expected = []
    for folder in sorted(NGSIM_VAL.iterdir()):  # the val cache: the focal agent of each window, in this order
        window = cut_window(load_scenario(folder), get_protocol("av1"))
        rows = [window.tracks.index(t) for t in evaluation_targets(window, "focal")]
        latest = latest_observed_step(window.tracks.valid[rows, : window.num_observed])
        speed = np.linalg.norm(window.tracks.velocity[rows, latest], axis=-1)
        expected.extend(turning(speed, heading_change(window.tracks.heading[rows, latest], window.tracks.heading[rows, -1])))
    turns = turning_targets(SampleSet.load(cache / "val"))
    np.testing.assert_array_equal(turns, expected)
    assert 0 < turns.sum() < len(turns)  # Lankershim's focal agents: some turn at its junctions, most do not
    epoch = repeat_turns(np.arange(len(turns)), turns, 4)
    np.testing.assert_array_equal(np.bincount(epoch, minlength=len(turns)), np.where(turns, 4, 1))
    with pytest.raises(SystemExit, match="--turn-repeat must be at least 1, got 0"):
        train_main(COMMON + ["--cache", str(cache), "--out", str(tmp_path / "none"), "--turn-repeat", "0"])


def test_limit_applies_to_each_data_folder(tmp_path):
    train_folders, val_folders = sorted(NGSIM_TRAIN.iterdir()), sorted(NGSIM_VAL.iterdir())
    for name, folders in (("train", train_folders[:3]), ("val", val_folders[:3])):
        (tmp_path / name).mkdir()
        for folder in folders:
            (tmp_path / name / folder.name).symlink_to(folder)
    manifest = build_cache([tmp_path / "train", tmp_path / "val"], tmp_path / "cache", "av1", "focal", workers=1, limit=2)
    assert manifest["scenarios"] == 4 and manifest["samples_per_folder"] == [2, 2]  # two focal samples from each folder


def test_epoch_batches_group_similar_sizes_and_cover_every_sample():
    """Batches pad to their largest sample: bucketed batches hold few padded agent slots, and the epoch
    still holds every sample exactly once."""
    rng = np.random.default_rng(0)
    agents = rng.integers(1, 40, 3200)  # [n] agents per sample
    fake_set = SampleSet({}, np.concatenate([[0], np.cumsum(agents)]), np.zeros(3201, np.int64))
    args = build_parser().parse_args(["--data", "d", "--val", "v", "--out", "o", "--batch-size", "32", "--dim", "8"])
    batches = Trainer(args, model_config(args), fake_set, fake_set, rank=0, world=1)._epoch_batches(0)  # [100, 32]
    np.testing.assert_array_equal(np.sort(batches.ravel()), np.arange(3200))
    padded = lambda b: (agents[b].max(1) * b.shape[1]).sum() / agents[b].sum()
    mixed = np.random.default_rng(0).permutation(3200).reshape(100, 32)
    assert padded(batches) < 1.1 < 1.5 < padded(mixed)


def test_collate_pads_and_augmentation_keeps_targets_observed(cache):
    samples = SampleSet.load(cache / "train")
    batch = collate([samples.sample(0), samples.sample(1)])
    assert batch["agent_history"].shape[0] == 2 and batch["lane_points"].shape[2:] == (31, 15)
    heavy = Augmentation(drop_frames=0.95, position_noise_m=0.5)
    rng = np.random.default_rng(0)
    for i in range(10):
        augmented = heavy.apply(samples.sample(i), rng)
        original = samples.sample(i)
        assert (augmented["agent_valid"].any(1) == original["agent_valid"].any(1)).all()  # no agent vanishes
        assert augmented["agent_valid"].sum() < original["agent_valid"].sum()
        assert (augmented["agent_history"][~augmented["agent_valid"]] == 0).all()


def _tangent_alignment(path: np.ndarray) -> np.ndarray:
    """[V - 1] cosine between each chord of a segment's points [V, 15] and the mean tangent of its two ends."""
    x, y, cos, sin = (POINT_ATTRIBUTE_INDEX[n] for n in ("x", "y", "dir_cos", "dir_sin"))
    chords = np.diff(path[:, [x, y]], axis=0)  # [V - 1, 2]
    chords /= np.linalg.norm(chords, axis=1, keepdims=True)
    return np.sum(chords * (path[:-1, [cos, sin]] + path[1:, [cos, sin]]) / 2, axis=1)


def test_junction_bow_bends_only_junction_segments_and_keeps_their_ends(cache):
    """Lankershim samples (they have junctions): each junction segment moves by at most the bow, most at its middle,
    not at its ends; its tangents follow the bend; every other point and attribute stays as it was."""
    x, y, cos, sin, inside = (POINT_ATTRIBUTE_INDEX[n] for n in ("x", "y", "dir_cos", "dir_sin", "is_intersection"))
    samples, rng, bent_segments = SampleSet.load(cache / "val"), np.random.default_rng(0), 0
    for i in range(len(samples)):
        sample = samples.sample(i)
        points, valid = sample["lane_points"], sample["lane_valid"]  # [S, P, 15], [S, P]
        bent = bow_junction_lanes(points, valid, 1.5, rng)
        junction = ((points[..., inside] > 0.5) & valid).any(1)  # [S]
        moved = np.hypot(*(bent[..., [x, y]] - points[..., [x, y]]).transpose(2, 0, 1))  # [S, P] metres
        assert moved.max() <= 1.5 + 1e-4
        assert (bent[~junction] == points[~junction]).all() and (bent[~valid] == points[~valid]).all()
        assert (np.delete(bent, [x, y, cos, sin], axis=-1) == np.delete(points, [x, y, cos, sin], axis=-1)).all()
        for s in np.flatnonzero(junction):
            path = bent[s, valid[s]]  # [V, 15]
            if len(path) < 3 or moved[s].max() < 0.05:
                continue
            bent_segments += 1
            ends = moved[s, valid[s]][[0, -1]]
            assert ends.max() < 1e-4, ends  # it still meets the lanes before and after it
            # The tangents agree with the bent chords as well as the map's own agree with its chords (to 0.01).
            assert _tangent_alignment(path).min() > _tangent_alignment(points[s, valid[s]]).min() - 0.01
            assert np.allclose(np.hypot(path[:, cos], path[:, sin]), 1, atol=1e-5)
    assert bent_segments > 10
    # Through Augmentation: the lanes bent, the history as it was; with no bow, nothing changes.
    sample = samples.sample(0)
    augmented = Augmentation(junction_bow_m=1.5).apply(sample, rng)
    assert (augmented["agent_history"] == sample["agent_history"]).all()
    assert not np.array_equal(augmented["lane_points"], sample["lane_points"])
    assert Augmentation().apply(sample, rng) is sample
    with pytest.raises(SystemExit, match="--junction-bow must be"):
        train_main(["--data", "d", "--val", "v", "--out", "o", "--junction-bow", "-1"])


def test_a_few_steps_reduce_the_loss(tmp_path):
    """Four focal samples, batch 4: every step sees the same batch, so the loss must fall."""
    run = tmp_path / "run"
    args = [a if a != "scored" else "focal" for a in COMMON]
    args[args.index("--limit") + 1] = "4"
    train_main(args + ["--out", str(run), "--epochs", "30", "--lr", "3e-3", "--cache", str(tmp_path / "cache")])
    losses = [row["total"] for row in _log(run) if "total" in row]
    assert len(losses) == 30 and losses[-1] < 0.5 * losses[0], losses
    assert (run / "best.pt").exists() and (run / "last.pt").exists()


def test_resume_restores_the_exact_state(cache, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    args = COMMON + ["--cache", str(cache), "--epochs", "20", "--drop-frames", "0.2", "--position-noise", "0.1"]
    train_main(args + ["--out", str(straight), "--max-steps", "6"])
    train_main(args + ["--out", str(resumed), "--max-steps", "3", "--save-every", "3"])
    train_main(args + ["--out", str(resumed), "--max-steps", "6", "--resume"])
    a = torch.load(straight / "last.pt", weights_only=True)
    b = torch.load(resumed / "last.pt", weights_only=True)
    assert a["step"] == b["step"] == 6
    for key, value in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][key], value, rtol=0, atol=0, msg=key)
    assert [r["total"] for r in _log(straight) if "total" in r][3:] == [r["total"] for r in _log(resumed) if "total" in r][3:]


class FakeClock:
    """time.perf_counter for the trainer: `tick` seconds more at every reading (after `slow_after` readings, `slow_tick`)."""

    def __init__(self, tick: float, slow_after: int = 10**9, slow_tick: float = 0.0):
        self.now, self.readings, self.tick, self.slow_after, self.slow_tick = 0.0, 0, tick, slow_after, slow_tick

    def perf_counter(self) -> float:
        self.readings += 1
        self.now += self.tick if self.readings <= self.slow_after else self.slow_tick
        return self.now


def test_time_budget_cuts_the_schedule_and_a_resume_keeps_the_cut(cache, tmp_path, monkeypatch):
    """A schedule of 100,000 epochs under a 6 s budget: timed over the first steps, cut to what fits, decayed to its end."""
    run = tmp_path / "run"
    args = COMMON + ["--cache", str(cache), "--epochs", "100000", "--out", str(run), "--save-every", "1000"]
    monkeypatch.setattr(train_module, "time", FakeClock(0.1))  # two readings a step (budget and log): 0.2 s a step
    train_main(args + ["--time-budget", "0.1"])
    log = _log(run)
    cut = [row for row in log if "time_budget" in row]
    assert [row["step"] for row in cut] == [CALIBRATION_STEPS + 1]
    assert cut[0]["time_budget"]["seconds_per_step"] == pytest.approx(0.2)
    fitted = cut[0]["time_budget"]["schedule_steps"]
    planned = 100000 * len(SampleSet.load(cache / "train")) // 4
    # 6 s less the calibration's ~2.2 s, less the 10 % reserve, at 0.2 s a step
    assert fitted == pytest.approx(CALIBRATION_STEPS + 1 + (6 - 2.2) * 0.9 / 0.2, abs=2) and fitted < planned
    checkpoint = torch.load(run / "last.pt", weights_only=True)
    assert checkpoint["fitted_schedule_steps"] == checkpoint["step"] == fitted
    assert [row for row in log if "total" in row][-1]["lr"] == pytest.approx(0.01 * 1e-3)  # the cosine ran to its end
    assert "validation" in log[-1] and log[-1]["step"] == fitted
    # A resume keeps the cut schedule (no --time-budget needed); a fresh run has the arguments' schedule.
    config = model_config(build_parser().parse_args(args))
    train_set, val_set = SampleSet.load(cache / "train"), SampleSet.load(cache / "val")
    resumed = Trainer(build_parser().parse_args(args + ["--resume"]), config, train_set, val_set, rank=0, world=1)
    assert resumed.schedule_steps == resumed.total_steps == fitted == resumed.step
    assert Trainer(build_parser().parse_args(args), config, train_set, val_set, rank=0, world=1).schedule_steps == planned


def test_time_budget_stops_a_run_that_slows_down(cache, tmp_path, monkeypatch):
    """Steps 10x slower after the calibration: the run stops when the budget is spent, validated and saved."""
    run = tmp_path / "run"
    monkeypatch.setattr(train_module, "time", FakeClock(0.1, slow_after=2 * (CALIBRATION_STEPS + 2), slow_tick=1.0))
    train_main(COMMON + ["--cache", str(cache), "--epochs", "100000", "--out", str(run), "--time-budget", "0.1"])
    log = _log(run)
    fitted = next(row["time_budget"]["schedule_steps"] for row in log if "time_budget" in row)
    checkpoint = torch.load(run / "last.pt", weights_only=True)
    assert CALIBRATION_STEPS + 1 < checkpoint["step"] < fitted
    assert "validation" in log[-1] and log[-1]["step"] == checkpoint["step"]
    with pytest.raises(SystemExit, match="--time-budget must be a positive number of minutes, got 0.0"):
        train_main(COMMON + ["--cache", str(cache), "--out", str(tmp_path / "none"), "--time-budget", "0"])


def test_ddp_with_two_processes_matches_one_process(cache, tmp_path):
    args = COMMON + ["--cache", str(cache), "--epochs", "5", "--max-steps", "2", "--save-every", "1", "--threads", "1"]
    train_main(args + ["--out", str(tmp_path / "single")])
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            "29533",
            "-m",
            "macformer.model.train",
            *args,
            "--out",
            str(tmp_path / "ddp"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    single = [r["total"] for r in _log(tmp_path / "single") if "total" in r]
    ddp = [r["total"] for r in _log(tmp_path / "ddp") if "total" in r]
    np.testing.assert_allclose(ddp, single, rtol=1e-4)
    a = torch.load(tmp_path / "single" / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)["state_dict"]
    for key in a:
        torch.testing.assert_close(b[key], a[key], rtol=1e-3, atol=1e-5, msg=key)


@pytest.fixture(scope="module")
def ranking_start(tmp_path_factory):
    """(the command line's common arguments, their folder): a paper run and a deploy run from it (root/paper, root/deploy)
    on 4 focal scenarios, where the deploy recipe and a ranking re-trained alone start; the cache in root/cache."""
    root = tmp_path_factory.mktemp("ranking_start")
    args = [a if a != "scored" else "focal" for a in COMMON]
    args[args.index("--limit") + 1] = "4"
    args += ["--cache", str(root / "cache"), "--lr", "3e-3"]
    train_main(args + ["--out", str(root / "paper"), "--epochs", "1"])
    train_main(
        args + ["--out", str(root / "deploy"), "--recipe", "deploy", "--init", str(root / "paper" / "last.pt"), "--epochs", "2"]
    )
    return args, root


def test_deploy_recipe_fine_tunes_a_paper_checkpoint_and_learns_to_rank(tmp_path, ranking_start):
    """The shipped model's recipe (with its Euclidean regression loss): from a paper-recipe checkpoint, the loss,
    the regression and the ranking cross-entropy fall on a repeated batch (four focal samples, batch 4)."""
    args, root = ranking_start
    paper, deploy = root / "paper", tmp_path / "deploy"
    train_main(args + ["--out", str(deploy), "--recipe", "deploy", "--init", str(paper / "last.pt"), "--epochs", "30"])
    config = json.loads((deploy / "config.json").read_text())["model"]
    assert (config["anchor"], config["ranking_head"], config["losses"]) == ("kinematic", "mode_state", "balanced")
    assert (config["regression_loss"], config["stay_mode"]) == ("distance", True)
    rows = [row for row in _log(deploy) if "total" in row]
    assert {"regression", "attributes", "ranking", "couple", "capture"} <= set(rows[0])
    for term in ("total", "regression", "ranking"):
        assert rows[-1][term] < rows[0][term], (term, [r[term] for r in rows])


def test_trainable_ranking_head_changes_only_the_ranking(tmp_path, ranking_start):
    """`--trainable ranking_head` from a deploy checkpoint: the ranking
    loss falls, the ranking head's weights move and every other weight stays bit for bit what it was."""
    args, root = ranking_start
    deploy, ranking = root / "deploy", tmp_path / "ranking"
    unbuilt = ["--cache", str(tmp_path / "unbuilt")]  # argument errors come before any cache is built
    with pytest.raises(SystemExit, match="--init"):
        train_main(args + ["--out", str(ranking), "--recipe", "deploy", "--trainable", "ranking_head", *unbuilt])
    with pytest.raises(SystemExit, match="balanced losses"):
        train_main(args + ["--out", str(ranking), "--regression-loss", "distance", *unbuilt])  # paper recipe: a GMM
    with pytest.raises(SystemExit, match="stay_mode keeps the kinematic anchors"):
        train_main(args + ["--out", str(ranking), "--stay-mode", *unbuilt])
    with pytest.raises(SystemExit, match="lane_turns snaps the kinematic anchors' turn modes"):
        train_main(args + ["--out", str(ranking), "--lane-turns", *unbuilt])
    assert not (tmp_path / "unbuilt").exists()
    assert model_config(build_parser().parse_args(["--data", "d", "--val", "v", "--out", "o"])).stay_mode  # deploy
    assert not model_config(build_parser().parse_args(["--data", "d", "--val", "v", "--out", "o", "--no-stay-mode"])).stay_mode
    assert model_config(
        build_parser().parse_args(["--data", "d", "--val", "v", "--out", "o", "--recipe", "deploy", "--lane-turns"])
    ).lane_turns
    with pytest.raises(SystemExit, match="junction_turns keeps the lane-following turn modes"):
        model_config(build_parser().parse_args(["--data", "d", "--val", "v", "--out", "o", "--junction-turns"]))
    train_main(
        args
        + [
            "--out",
            str(ranking),
            "--recipe",
            "deploy",
            "--init",
            str(deploy / "last.pt"),
            "--epochs",
            "20",
            "--trainable",
            "ranking_head",
        ]
    )
    rows = [row for row in _log(ranking) if "total" in row]
    assert rows[-1]["ranking"] < rows[0]["ranking"], [r["ranking"] for r in rows]
    before = torch.load(deploy / "last.pt", weights_only=True)["state_dict"]
    after = torch.load(ranking / "last.pt", weights_only=True)["state_dict"]
    head = ("probability_head.", "mode_path_embed.")
    moved = [key for key in before if not torch.equal(before[key], after[key])]
    assert moved and all(key.startswith(head) for key in moved), moved


def test_ranking_passes_train_the_head_on_inputs_computed_once(tmp_path, ranking_start):
    """`--ranking-passes 3`: the first pass trains exactly as a ranking re-trained without it (the same batches and
    weights), the later passes train the head alone on the kept inputs, and only the ranking head moves."""
    args, root = ranking_start
    paper, deploy = root / "paper", root / "deploy"
    ranking = args + ["--recipe", "deploy", "--init", str(deploy / "last.pt"), "--trainable", "ranking_head"]
    unbuilt = ["--cache", str(tmp_path / "unbuilt"), "--out", str(tmp_path / "refused")]
    with pytest.raises(SystemExit, match="at least 1"):
        train_main(ranking + ["--ranking-passes", "0", *unbuilt])
    with pytest.raises(SystemExit, match="needs --trainable ranking_head"):
        train_main(args + ["--recipe", "deploy", "--ranking-passes", "2", *unbuilt])
    with pytest.raises(SystemExit, match="balanced losses"):
        train_main(args + ["--init", str(paper / "last.pt"), "--trainable", "ranking_head", "--ranking-passes", "2", *unbuilt])
    with pytest.raises(SystemExit, match="do not go together"):
        train_main(ranking + ["--ranking-passes", "2", "--time-budget", "1", *unbuilt])
    assert not (tmp_path / "unbuilt").exists()

    first_pass = 2 * (len(SampleSet.load(root / "cache" / "train")) // 4)  # steps of --epochs 2 at batch size 4
    # The same LR schedule (6 epochs' steps) cut after the first pass: the uncached run and the cached one.
    train_main(ranking + ["--epochs", "6", "--max-steps", str(first_pass), "--out", str(tmp_path / "uncached")])
    train_main(
        ranking + ["--epochs", "2", "--ranking-passes", "3", "--max-steps", str(first_pass), "--out", str(tmp_path / "cached")]
    )
    # Compared by what they rank, not weight by weight: Adam turns the float noise of gradients that are zero in
    # exact arithmetic (a bias shared by every mode's score, which the softmax ignores) into steps of the learning rate.
    samples = SampleSet.load(root / "cache" / "val")
    batch = train_module._to_tensors(collate([samples.sample(i) for i in range(8)]), "cpu")
    probabilities = {}
    for run, folder in (("deploy", deploy), ("uncached", tmp_path / "uncached"), ("cached", tmp_path / "cached")):
        model = load_checkpoint(folder / "last.pt")[0].eval()
        with torch.no_grad():
            probabilities[run] = train_module._predict_targets(model, batch)["probabilities"]
    assert (probabilities["uncached"] - probabilities["deploy"]).abs().max() > 1e-3  # the first pass did train
    torch.testing.assert_close(probabilities["cached"], probabilities["uncached"], atol=1e-4, rtol=0)

    train_main(ranking + ["--epochs", "2", "--ranking-passes", "3", "--out", str(tmp_path / "passes")])
    rows = [row for row in _log(tmp_path / "passes") if "total" in row]
    assert rows[-1]["step"] == 3 * first_pass and set(rows[0]) >= {"ranking", "total"}
    assert rows[-1]["ranking"] < rows[0]["ranking"], [r["ranking"] for r in rows]
    before = torch.load(deploy / "last.pt", weights_only=True)["state_dict"]
    after = torch.load(tmp_path / "passes" / "last.pt", weights_only=True)["state_dict"]
    moved = [key for key in before if not torch.equal(before[key], after[key])]
    assert moved and all(key.startswith(("probability_head.", "mode_path_embed.")) for key in moved), moved


def test_a_mixture_trains_its_pooled_ranking_alone_and_resumes_exactly(tmp_path, ranking_start):
    """`--init MIXTURE.pt`: the pooled ranking trains on both networks' kept outputs and its loss goes down; the
    networks and their heads stay exactly as they were; a run stopped and resumed ends where an unbroken one does."""
    args, root = ranking_start
    other = tmp_path / "other"
    train_main(
        args
        + ["--out", str(other), "--recipe", "deploy", "--init", str(root / "paper" / "last.pt"), "--epochs", "1", "--seed", "1"]
    )
    save_mixture([[root / "deploy" / "last.pt"], [other / "last.pt"]], tmp_path / "mixture.pt")
    pooled = args + ["--recipe", "deploy", "--init", str(tmp_path / "mixture.pt"), "--trainable", "ranking_head", "--epochs", "2"]
    with pytest.raises(SystemExit, match="is a mixture: only its pooled ranking trains"):
        train_main(pooled + ["--out", str(tmp_path / "refused"), "--cache", str(tmp_path / "unbuilt")])
    assert not (tmp_path / "unbuilt").exists()

    first_pass = 2 * (len(SampleSet.load(root / "cache" / "train")) // 4)
    train_main(pooled + ["--ranking-passes", "3", "--out", str(tmp_path / "whole")])
    rows = [row for row in _log(tmp_path / "whole") if "total" in row]
    assert rows[-1]["step"] == 3 * first_pass and rows[-1]["ranking"] < rows[0]["ranking"], [r["ranking"] for r in rows]
    trained, checkpoint = load_model(tmp_path / "whole" / "last.pt")
    start, _ = load_model(tmp_path / "mixture.pt")
    assert checkpoint["step"] == 3 * first_pass and trained.pooled_ranking is not None
    assert trained.pooled_ranking.correction.weight.abs().max() > 0  # it left the plain mixture
    networks = {k: v for k, v in trained.state_dict().items() if not k.startswith("pooled_ranking.")}
    assert networks.keys() == start.state_dict().keys()
    assert all(torch.equal(value, start.state_dict()[key]) for key, value in networks.items())
    release_checkpoint(tmp_path / "whole" / "last.pt", tmp_path / "released.pt")  # no optimizer state, the same model
    released, kept = load_model(tmp_path / "released.pt")
    assert "optimizer" not in kept and kept["step"] == 3 * first_pass
    assert all(torch.equal(value, trained.state_dict()[key]) for key, value in released.state_dict().items())

    train_main(pooled + ["--ranking-passes", "3", "--max-steps", str(first_pass + 1), "--out", str(tmp_path / "broken")])
    train_main(pooled + ["--ranking-passes", "3", "--resume", "--out", str(tmp_path / "broken")])
    resumed, _ = load_model(tmp_path / "broken" / "last.pt")
    for key, value in trained.pooled_ranking.state_dict().items():
        torch.testing.assert_close(resumed.pooled_ranking.state_dict()[key], value)
