"""Named subsets of scenarios split by recording, so that no recording is on both sides.

`us101-heldout`: 7 of the 26 NGSIM US-101 recordings in ../shared/data/ngsim/train (18 of
its 64 windows), kept out of training and validated on beside Lankershim. The rule was
fixed before any model was scored on them: recordings whose number is 2 mod 4. A window's
recording is its scenario id without the focal vehicle and start step:
`ngsim-us101-22_1_t-1-632-000` is recording `ngsim-us101-22_1_t-1`, number 22.
"""

from __future__ import annotations

import re
from pathlib import Path

_US101 = re.compile(r"^ngsim-us101-(\d+)_\d+_t-\d+-\d+-\d+$")


def _us101_heldout(scenario_id: str) -> bool:
    match = _US101.match(scenario_id)
    return bool(match) and int(match.group(1)) % 4 == 2


SPLITS = {"us101-heldout": _us101_heldout}


def in_split(path: Path, split: str) -> bool:
    """Whether the scenario at path (an AV2 folder or a .json file, named by its scenario id) is in the split."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {sorted(SPLITS)}")
    return SPLITS[split](path.stem if path.suffix == ".json" else path.name)


def select(paths: list[Path], only: str | None = None, exclude: str | None = None) -> list[Path]:
    """The paths in split `only` (if given) and not in split `exclude` (if given)."""
    return [p for p in paths if (only is None or in_split(p, only)) and (exclude is None or not in_split(p, exclude))]
