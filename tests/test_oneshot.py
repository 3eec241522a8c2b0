"""The one-shot GPU bundle: pack here, unpack, cache and train there (run on the CPU here, a few steps)."""

import json
import re
import shlex
import subprocess
from pathlib import Path

import pytest
import torch

from macformer.model import oneshot

from conftest import NGSIM_TRAIN, NGSIM_VAL

TRAIN = [
    "--device",
    "cpu",
    "--precision",
    "fp32",
    "--dim",
    "16",
    "--batch-size",
    "4",
    "--targets",
    "scored",
    "--epochs",
    "1",
    "--max-steps",
    "2",
    "--warmup-steps",
    "1",
    "--val-limit",
    "2",
    "--cache-workers",
    "1",
]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("oneshot") / "bundle"
    manifest = oneshot.pack([NGSIM_TRAIN], [2], NGSIM_VAL, 2, out, budget_mib=5, wheels=())
    return out, manifest


def test_pack_writes_the_first_scenarios_of_each_folder(bundle):
    out, manifest = bundle
    assert [entry["scenarios"] for entry in manifest["data"]] == [2] and manifest["val"]["scenarios"] == 2
    assert json.loads((out / "manifest.json").read_text()) == manifest
    assert sorted(p.name for p in out.glob("*.tar.xz")) == ["data0-train.tar.xz", "val.tar.xz"]
    assert 0 < manifest["mib"] < 5


def test_pack_refuses_a_bundle_over_its_budget_a_used_folder_and_limits_that_do_not_match(tmp_path):
    with pytest.raises(ValueError, match="after .*train's 1 scenarios, over --budget-mib 0.001"):  # at the first folder
        oneshot.pack([NGSIM_TRAIN, NGSIM_VAL], [1, 1], NGSIM_VAL, 1, tmp_path / "big", budget_mib=0.001, wheels=())
    assert not (tmp_path / "big").exists()  # nothing half-written is left to refuse the next try
    assert oneshot.pack([NGSIM_TRAIN], [1], NGSIM_VAL, 1, tmp_path / "big", budget_mib=5, wheels=())["mib"] < 5
    with pytest.raises(ValueError, match="one count per --data folder"):
        oneshot.pack([NGSIM_TRAIN], [1, 1], NGSIM_VAL, 1, tmp_path / "other", budget_mib=5, wheels=())
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "manifest.json").write_text("{}")
    with pytest.raises(ValueError, match="is not empty"):
        oneshot.pack([NGSIM_TRAIN], [1], NGSIM_VAL, 1, tmp_path / "used", budget_mib=5, wheels=())


def test_wheels_are_the_installed_versions_for_the_gpu_images_python(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(subprocess, "run", lambda command, check: calls.append(command))
    oneshot._download_wheels(("pydantic",), tmp_path)
    command = calls[0]
    assert command[command.index("--python-version") + 1] == "3.12" and "--only-binary=:all:" in command
    assert f"pydantic=={oneshot.importlib.metadata.version('pydantic')}" in command


def test_run_unpacks_caches_and_trains_within_the_minutes(bundle, tmp_path):
    out, _ = bundle
    oneshot.main(
        [
            "run",
            "--bundle",
            str(out),
            "--out",
            str(tmp_path / "out"),
            "--minutes",
            "5",
            "--work",
            str(tmp_path / "work"),
            "--",
            *TRAIN,
        ]
    )
    run = tmp_path / "out" / "run"
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 2
    args = json.loads((run / "config.json").read_text())["args"]
    assert args["device"] == "cpu" and args["dim"] == 16  # the arguments given override the GPU defaults
    assert 0 < args["time_budget"] < 4  # 5 minutes less the unpacking, the caching and the loading reserve
    assert len(args["data"]) == 1 and (tmp_path / "work" / "data0-train").is_dir()
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / "manifest.json").write_text(json.dumps({"version": 0}))
    with pytest.raises(SystemExit, match="bundle version 0, this code reads 1: pack it again"):
        oneshot.main(["run", "--bundle", str(stale), "--out", str(tmp_path / "stale-out"), "--work", str(tmp_path / "w0")])
    with pytest.raises(SystemExit, match="took the whole --minutes"):
        oneshot.main(
            [
                "run",
                "--bundle",
                str(out),
                "--out",
                str(tmp_path / "late"),
                "--minutes",
                "0.5",
                "--work",
                str(tmp_path / "work2"),
                "--",
                *TRAIN,
            ]
        )


def test_the_readme_commands_parse():
    """docs/training.md's pack and run commands are accepted by the oneshot parser, and what follows -- by train's."""
    from macformer.model.train_options import build_parser as train_parser

    readme = (Path(__file__).resolve().parents[1] / "docs" / "training.md").read_text()
    block = next(b for b in re.findall(r"```bash\n(.*?)\n```", readme, re.S) if "macformer.model.oneshot pack" in b)
    lines = [line.split("#")[0] for line in block.replace("\\\n", " ").splitlines()]
    words = [shlex.split(line) for line in lines if "macformer.model.oneshot" in line]
    pack_words, run_words = (w[w.index("macformer.model.oneshot") + 1 :] for w in words)
    assert oneshot.build_parser().parse_args(pack_words).command == "pack"
    parsed = oneshot.build_parser().parse_args(run_words)
    assert parsed.command == "run" and parsed.train[0] == "--"
    train = train_parser().parse_args(["--data", "d", "--val", "v", "--out", "o", *parsed.train[1:]])
    assert train.recipe == "deploy" and train.init == "model/checkpoints/macformer-s-av1-kinematic.pt"
