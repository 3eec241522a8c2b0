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


def test_predict_sample_runs_on_the_bundled_scene_and_names_the_model_as_the_api_does(tmp_path):
    out = tmp_path / "prediction.json"
    result = macformer("predict", "--sample", "--out", str(out))
    assert result.returncode == 0, result.stderr
    document = json.loads(out.read_text())
    assert document["model"] == {"name": "macformer-s-av1", "version": "0.1.0", "protocol": "av1"}
    assert document["scenario_id"] == "ngsim-lankershim-1_2_t-1-1432-000" and len(document["predictions"]) > 20
    both = macformer("predict", "--sample", str(AV2_FIXTURE))
    assert both.returncode == 2 and "or --sample" in both.stderr


def test_the_bundled_sample_is_small_and_says_where_it_comes_from():
    from macformer.data import SAMPLE_SCENARIO

    assert SAMPLE_SCENARIO.stat().st_size <= 200_000
    assert read_json(SAMPLE_SCENARIO).scenario_id.startswith("ngsim-lankershim")
    provenance = (SAMPLE_SCENARIO.parent / "PROVENANCE.md").read_text()
    assert "NGSIM" in provenance and "public data" in provenance


def test_predict_on_a_dataset_folder_names_the_scenarios_inside():
    result = macformer("predict", str(NGSIM_VAL))
    assert result.returncode == 2 and "is a dataset folder of 36 scenarios" in result.stderr
    assert "ngsim-lankershim-" in result.stderr and "give one of them" in result.stderr


def test_serve_on_a_port_in_use_fails_in_one_line_before_starting():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = macformer("serve", "--port", str(port))
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [f"error: --port: cannot listen on 127.0.0.1:{port}: Address already in use"]


def test_train_help_works_without_torch_and_shows_the_defaults():
    block = "import sys\nsys.modules['torch'] = None\nfrom macformer.cli import main\nsys.exit(main(['train', '--help']))"
    result = subprocess.run([sys.executable, "-c", block], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "(default: deploy)" in result.stdout and "--stay-mode, --no-stay-mode" in result.stdout
    untrained = subprocess.run(
        [sys.executable, "-c", block.replace("'--help'", "'--data', 'd', '--val', 'v', '--out', 'o'")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert untrained.returncode == 1 and "training needs torch: pip install -e '.[train]'" in untrained.stderr


def test_serve_refuses_an_empty_token_in_one_line():
    import os

    result = subprocess.run(
        [sys.executable, "-m", "macformer", "serve"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "MACFORMER_TOKEN": ""},
    )
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [
        "error: setting token: MACFORMER_TOKEN is set but empty: give it a token, or unset it to serve without auth"
    ]
