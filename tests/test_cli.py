"""The `macformer` command line, run as a user would (a subprocess per command)."""

import json
import subprocess
import sys

import numpy as np

from conftest import AV2_FIXTURE, NGSIM_VAL
from macformer.data import read_json, read_scenario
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


def test_output_folders_are_made_or_refused_before_the_work(tmp_path):
    result = macformer("schema", "--out", tmp_path / "new" / "deeper" / "schema.json")
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "new" / "deeper" / "schema.json").read_text())["title"]
    result = macformer("plot", AV2_FIXTURE, "--out", tmp_path / "pictures" / "x.png")
    assert result.returncode == 0 and (tmp_path / "pictures" / "x.png").stat().st_size > 10_000, result.stderr
    refused = macformer("convert", AV2_FIXTURE, "/proc/macformer-test.json")
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert refused.stderr.startswith("error: destination:") and "/proc" in refused.stderr and len(refused.stderr.splitlines()) == 1
