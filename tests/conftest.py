"""Shared fixtures: the real scenarios in ../shared/data (never copied into the project)."""

import shutil
from pathlib import Path

import pytest

from macformer.data import read_scenario

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
AV2_FIXTURE = SHARED_DATA / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
NGSIM_TRAIN = SHARED_DATA / "ngsim" / "train"
NGSIM_VAL = SHARED_DATA / "ngsim" / "val"


def pytest_sessionstart(session):
    if not AV2_FIXTURE.is_dir():
        raise pytest.UsageError(f"the shared scenarios are missing: expected {SHARED_DATA} beside the repository")


@pytest.fixture(scope="session")
def av2_scenario():
    return read_scenario(AV2_FIXTURE)


@pytest.fixture(scope="session")
def ngsim_val_dirs():
    return sorted(p for p in NGSIM_VAL.iterdir() if p.is_dir())


def tiny_deploy_model(**changes):
    """A small random-weight model of the shipped recipe (in-graph kinematic anchors, mode-state ranking head) with
    the ranking's lead-vehicle input: offsets large enough that the anchors alone would not pass, and a lead-vehicle
    input (and, with mode_comparison, a mode comparison) that changes the ranking; `changes` sets other config
    fields. The paper's graph is conftest's tiny_onnx."""
    import torch

    from macformer.model.config import RECIPES, MacFormerConfig
    from macformer.model.macformer import MacFormer

    torch.manual_seed(0)
    model = MacFormer(MacFormerConfig(dim=16, attention_dim=16, ffn_multiplier=2, **{**RECIPES["deploy"], **changes}))
    torch.nn.init.normal_(model.decoder_out.weight, std=0.3)
    if model.config.mode_comparison:  # zero at first: made to change the ranking
        torch.nn.init.normal_(model.mode_compare_out.weight)
    return model


@pytest.fixture(scope="session")
def tiny_export(tmp_path_factory):
    """tiny_deploy_model(num_segments=16) exported once per test process as a Triton model repository (root / "repo"),
    validated on two real scenes: (root, with the checkpoint root / "tiny.pt"; the ExportReport). For export checks and
    for runtime and server mechanics, never accuracy."""
    pytest.importorskip("torch")
    from macformer.export.onnx_export import export
    from macformer.model.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("export")
    save_checkpoint(root / "tiny.pt", tiny_deploy_model(num_segments=16))  # 16 of 128 segments: quicker service tests
    report = export(
        root / "tiny.pt", root / "repo", validate_on=[AV2_FIXTURE, sorted(NGSIM_VAL.iterdir())[0]], fmt="triton", name="macformer"
    )
    return root, report


@pytest.fixture(scope="session")
def tiny_onnx(tiny_export):
    """tiny_export's graph as a file of its own, root / "macformer-tiny.onnx" (the name a service gives the model)."""
    root, report = tiny_export
    return Path(shutil.copyfile(report.path, root / "macformer-tiny.onnx"))


@pytest.fixture(scope="session")
def tiny_predictor(tiny_onnx):
    from macformer.runtime.predictor import Predictor

    return Predictor(tiny_onnx, threads=1)
