"""Prediction protocols and cutting a scenario to a protocol's window."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from macformer.data.errors import ScenarioError
from macformer.data.scenario import Scenario, Tracks


@dataclass(frozen=True)
class Protocol:
    """`history` observed steps (the last one is the prediction time) and `future` steps, 10 Hz."""

    name: str
    history: int
    future: int

    @property
    def num_timesteps(self) -> int:
        return self.history + self.future


AV1 = Protocol("av1", history=20, future=30)  # Argoverse 1: 2 s observed, 3 s predicted
AV2 = Protocol("av2", history=50, future=60)  # Argoverse 2: 5 s observed, 6 s predicted
PROTOCOLS = {p.name: p for p in (AV1, AV2)}


def get_protocol(name: str) -> Protocol:
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise ScenarioError("protocol", f"unknown protocol {name!r}; expected one of {sorted(PROTOCOLS)}") from None


def cut_window(scenario: Scenario, protocol: Protocol, current_step: int | None = None) -> Scenario:
    """The scenario seen through `protocol`, with `current_step` as the prediction time.

    The result has exactly ``protocol.num_timesteps`` steps: history steps
    ``current_step - history + 1 .. current_step`` and the ``future`` steps after them.
    Steps outside the source scenario are padding (``valid`` False), so a short scenario
    (or a track with one frame) still gives a window. Default prediction time: the
    scenario's last observed step.
    """
    if current_step is None:
        current_step = scenario.num_observed - 1
    if not 0 <= current_step < scenario.num_timesteps:
        raise ScenarioError("current_step", f"{current_step} is outside the scenario's steps 0..{scenario.num_timesteps - 1}")
    source_steps = np.arange(current_step - protocol.history + 1, current_step + protocol.future + 1)  # [T_w]
    inside = (source_steps >= 0) & (source_steps < scenario.num_timesteps)
    clipped = np.clip(source_steps, 0, scenario.num_timesteps - 1)
    tracks = scenario.tracks
    valid = tracks.valid[:, clipped] & inside  # [N, T_w]
    window_tracks = Tracks(
        ids=list(tracks.ids),
        object_types=list(tracks.object_types),
        categories=tracks.categories.copy(),
        position=np.where(valid[..., None], tracks.position[:, clipped], 0.0),
        heading=np.where(valid, tracks.heading[:, clipped], 0.0),
        velocity=np.where(valid[..., None], tracks.velocity[:, clipped], 0.0),
        valid=valid,
    )
    shift_ns = float(source_steps[0]) * 1e8
    return replace(
        scenario,
        tracks=window_tracks,
        num_observed=protocol.history,
        start_timestamp_ns=scenario.start_timestamp_ns + shift_ns,
    )
