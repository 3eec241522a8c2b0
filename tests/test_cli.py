"""The `macformer` command line, run as a user would (a subprocess per command)."""

import json
import subprocess
import sys

import numpy as np

from macformer.data import read_json, read_scenario, scenario_to_dict

from conftest import AV2_FIXTURE, NGSIM_VAL
from scenario_equality import assert_scenarios_equal


def macformer(*args):
    return subprocess.run([sys.executable, "-m", "macformer", *map(str, args)], capture_output=True, text=True, timeout=120)


def test_schema_command_prints_the_schema(tmp_path):
    result = macformer("schema")
    assert result.returncode == 0, result.stderr
    schema = json.loads(result.stdout)
    assert schema["$id"] == "macformer.scenario/1" and "tracks" in schema["properties"]
    assert macformer("schema", "--out", tmp_path / "s.json").returncode == 0
    assert json.loads((tmp_path / "s.json").read_text()) == schema


def test_convert_av2_to_json_and_back(tmp_path):
    result = macformer("convert", AV2_FIXTURE, tmp_path / "scene.json")
    assert result.returncode == 0, result.stderr
    assert macformer("convert", tmp_path / "scene.json", tmp_path / "av2").returncode == 0
    back = read_scenario(tmp_path / "av2" / AV2_FIXTURE.name)
    assert_scenarios_equal(back, read_scenario(AV2_FIXTURE))


def test_convert_a_dataset_folder(tmp_path):
    result = macformer("convert", NGSIM_VAL, tmp_path / "val_json")
    assert result.returncode == 0, result.stderr
    files = sorted((tmp_path / "val_json").glob("*.json"))
    assert len(files) == 36
    assert_scenarios_equal(read_json(files[0]), read_scenario(NGSIM_VAL / files[0].stem))


def test_plot_writes_a_picture_with_content(tmp_path):
    out = tmp_path / "scene.png"
    result = macformer("plot", AV2_FIXTURE, "--out", out, "--protocol", "av1")
    assert result.returncode == 0, result.stderr
    import matplotlib.image

    image = matplotlib.image.imread(out)  # [H, W, 4]
    rgb = image[..., :3]
    assert image.shape[0] > 500
    red = (rgb[..., 0] > 0.8) & (rgb[..., 1] < 0.2) & (rgb[..., 2] < 0.2)  # future ground truth
    black = rgb.max(-1) < 0.1  # history (and text)
    assert red.sum() > 20 and black.sum() > 200 and np.isclose(rgb, 1.0).mean() > 0.5


def test_bad_input_exits_2_with_one_clear_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"num_timesteps": 2, "num_observed": 1, "tracks": []}))
    result = macformer("convert", bad, tmp_path / "out")
    assert result.returncode == 2
    assert result.stderr.strip().startswith("error:") and "tracks" in result.stderr
    assert not (tmp_path / "out").exists()
    missing = macformer("plot", tmp_path / "nowhere", "--out", tmp_path / "x.png")
    assert missing.returncode == 2 and "nowhere" in missing.stderr
    share = macformer("generate", "--out", tmp_path / "sim", "--scenarios", "1", "--freeway-share", "1.5")
    assert share.returncode == 2 and share.stderr.strip() == "error: --freeway-share: must be between 0 and 1, got 1.5"
    windows = macformer("generate", "--out", tmp_path / "sim", "--scenarios", "1", "--windows-per-simulation", "0")
    assert windows.returncode == 2 and windows.stderr.strip() == "error: --windows-per-simulation: must be at least 1, got 0"
    assert not (tmp_path / "sim").exists()


def test_output_folders_are_made_or_refused_before_the_work(tmp_path):
    result = macformer("schema", "--out", tmp_path / "new" / "deeper" / "schema.json")
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "new" / "deeper" / "schema.json").read_text())["title"]
    result = macformer("plot", AV2_FIXTURE, "--out", tmp_path / "pictures" / "x.png")
    assert result.returncode == 0 and (tmp_path / "pictures" / "x.png").stat().st_size > 10_000, result.stderr
    refused = macformer("convert", AV2_FIXTURE, "/proc/macformer-test.json")
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert (
        refused.stderr.startswith("error: destination:") and "/proc" in refused.stderr and len(refused.stderr.splitlines()) == 1
    )


def test_messages_name_the_real_place_and_the_reason(tmp_path):
    (tmp_path / "empty.parquet").write_bytes(b"")
    empty = subprocess.run(
        [sys.executable, "-m", "macformer", "predict", "empty.parquet"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert empty.returncode == 2 and empty.stderr.startswith(f"error: {tmp_path}: expected one log_map_archive_*.json"), (
        empty.stderr
    )
    missing = macformer("predict", tmp_path / "nowhere")
    assert missing.returncode == 2 and missing.stderr.strip() == f"error: {tmp_path / 'nowhere'}: does not exist"
    fallback = macformer("predict", AV2_FIXTURE, "--provider", "cuda", "--out", tmp_path / "p.json")
    assert fallback.returncode == 0, fallback.stderr
    warning = [line for line in fallback.stderr.splitlines() if "CUDAExecutionProvider" in line]
    assert len(warning) == 1 and warning[0].startswith("warning: --provider cuda:") and "cli.py" not in fallback.stderr


def test_eval_refuses_scenes_with_nothing_to_score(tmp_path):
    """A scene cut at the prediction time (no future) has no agent to score: one clear line, exit 2, no table of nan."""
    document = scenario_to_dict(read_scenario(AV2_FIXTURE))
    document["num_timesteps"] = document["num_observed"]
    for track in document["tracks"]:
        keep = [i for i, t in enumerate(track["timesteps"]) if t < document["num_observed"]]
        for key in ("timesteps", "x", "y", "heading", "vx", "vy"):
            track[key] = [track[key][i] for i in keep]
    document["tracks"] = [t for t in document["tracks"] if t["timesteps"]]
    (tmp_path / "now.json").write_text(json.dumps(document))
    result = macformer("eval", tmp_path / "now.json", "--no-baselines")
    assert result.returncode == 2 and "nan" not in result.stdout
    last = result.stderr.strip().splitlines()[-1]  # after the progress bar
    assert last.startswith("error:") and "nothing to score" in last and "Traceback" not in result.stderr


def test_bench_vs_torch_checks_its_arguments_before_the_run():
    result = macformer("bench", "--vs", "torch", "--runs", "50")
    assert result.returncode == 2 and "--checkpoint" in result.stderr.strip().splitlines()[-1]
    assert result.stdout == ""  # refused before the onnxruntime run, which prints its table
