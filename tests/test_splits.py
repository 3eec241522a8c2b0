"""Splits by recording: the held-out US-101 recordings never meet training."""

import pytest

from macformer.data.splits import in_split, select
from macformer.evaluation.runner import scenario_paths

from conftest import NGSIM_TRAIN, NGSIM_VAL


def test_us101_heldout_holds_whole_recordings():
    every = scenario_paths([NGSIM_TRAIN])
    held = scenario_paths([NGSIM_TRAIN], split="us101-heldout")
    kept = scenario_paths([NGSIM_TRAIN], exclude_split="us101-heldout")
    assert len(held) == 18 and len(kept) == 46 and sorted(held + kept) == sorted(every)

    def recording(path):
        return path.name.rsplit("-", 2)[0]

    assert len({recording(p) for p in held}) == 7
    assert not {recording(p) for p in held} & {recording(p) for p in kept}
    assert not select(scenario_paths([NGSIM_VAL]), only="us101-heldout")  # Lankershim is not US-101


def test_unknown_split_is_named():
    with pytest.raises(ValueError, match="unknown split 'nope'"):
        in_split(NGSIM_TRAIN, "nope")
