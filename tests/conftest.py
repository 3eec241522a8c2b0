"""Shared fixtures: the real scenarios in ../shared/data (never copied into the project)."""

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
