"""A rolling history on the model's 10 Hz grid, kept from timestamped frames of tracked objects.

A tracker publishes the objects of each frame about 10 times a second, with time stamps that jitter. The
history holds the frames of the last `history` grid steps. It answers with a Scenario on the grid that ends at
the newest frame:

- A grid time that a frame hits (within HIT_S) takes that frame's states. An agent absent from it has a missing
  step there, exactly as a scenario with a gap.
- Any other grid time is interpolated between the two frames around it, if both hold the agent and lie at most
  MAX_BRACKET_S apart. Otherwise the step is missing.
- An agent seen in no frame of the window is not in the scenario. So an id unseen for longer than the history
  is dropped, and if it comes back it starts a new history.

Numpy only: the service keeps one per stream.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from macformer.data.protocol import Protocol
from macformer.data.scenario import TIMESTEP_S, LaneMap, Scenario, Tracks

HIT_S = 1e-3  # a frame this close to a grid time is taken as that step's
MAX_BRACKET_S = 2 * TIMESTEP_S  # frames farther apart than this are a gap, not something to interpolate across
STATE = ("x", "y", "heading", "vx", "vy")


@dataclass(frozen=True)
class Frame:
    timestamp_s: float
    states: dict[str, np.ndarray]  # agent id -> [x, y, heading, vx, vy]
    object_types: dict[str, str]


class StaleFrame(ValueError):
    """A frame that is not newer than the last one."""


class FrameHistory:
    def __init__(self, protocol: Protocol):
        self.steps = protocol.history
        self.frames: list[Frame] = []  # oldest first; those that can still reach the window

    @property
    def last_timestamp_s(self) -> float | None:
        return self.frames[-1].timestamp_s if self.frames else None

    def check(self, timestamp_s: float) -> None:
        """Refuse a frame that is not newer than the last one (nothing is changed)."""
        last = self.last_timestamp_s
        if last is not None and timestamp_s <= last:
            raise StaleFrame(f"timestamp_s {timestamp_s!r} is not after the stream's last frame, at {last!r}")

    def add(self, frame: Frame) -> None:
        self.check(frame.timestamp_s)
        self.frames.append(frame)
        start = frame.timestamp_s - (self.steps - 1) * TIMESTEP_S  # the window's first grid time
        while len(self.frames) > 1 and self.frames[1].timestamp_s <= start - HIT_S:
            self.frames.pop(0)  # the frame before the window start stays: it may be interpolated from

    def agent_ids(self) -> list[str]:
        """Every agent id of the kept frames, in order of first appearance."""
        return list(dict.fromkeys(agent for frame in self.frames for agent in frame.states))

    def scenario(self, lane_map: LaneMap, scenario_id: str = "stream") -> Scenario:
        """The history as a Scenario of `steps` observed steps, the last at the newest frame's time."""
        grid = self.frames[-1].timestamp_s - TIMESTEP_S * np.arange(self.steps - 1, -1, -1)  # [h] seconds
        sources = [self._source(time_s) for time_s in grid]  # where each grid step comes from, once for all agents
        ids = self.agent_ids()
        states = np.zeros((len(ids), self.steps, len(STATE)))
        valid = np.zeros((len(ids), self.steps), dtype=bool)
        for row, agent in enumerate(ids):
            for step, source in enumerate(sources):
                state = None if source is None else self._state(agent, *source)
                if state is not None:
                    states[row, step], valid[row, step] = state, True
        seen = valid.any(axis=1)  # agents only in the frame before the window have no step in it
        ids = [agent for agent, keep in zip(ids, seen) if keep]
        types = {agent: kind for frame in self.frames for agent, kind in frame.object_types.items()}  # the newest
        tracks = Tracks(
            ids,
            [types[agent] for agent in ids],
            np.ones(len(ids), dtype=np.int64),  # unscored: a stream's targets are named, not categorised
            states[seen, :, :2],
            states[seen, :, 2],
            states[seen, :, 3:],
            valid[seen],
        )
        return Scenario(scenario_id, tracks, self.steps, lane_map)

    def _source(self, time_s: float) -> tuple[Frame, Frame | None, float] | None:
        """Where the grid time `time_s` takes its states: (the frame that hits it, None, 0), (the frames around it,
        the weight of the later one), or None where no frame hits it and none brackets it closely enough."""
        times = [frame.timestamp_s for frame in self.frames]
        after = int(np.searchsorted(times, time_s - HIT_S))  # the first frame at or after time_s (within HIT_S)
        if after < len(times) and abs(times[after] - time_s) <= HIT_S:
            return self.frames[after], None, 0.0
        if after == 0 or after == len(times) or times[after] - times[after - 1] > MAX_BRACKET_S:
            return None
        return self.frames[after - 1], self.frames[after], (time_s - times[after - 1]) / (times[after] - times[after - 1])

    @staticmethod
    def _state(agent: str, early: Frame, late: Frame | None, weight: float) -> np.ndarray | None:
        """[x, y, heading, vx, vy] of `agent` from its source frames, or None where the grid step is missing."""
        if late is None:
            return early.states.get(agent)
        if agent not in early.states or agent not in late.states:
            return None
        a, b = early.states[agent], late.states[agent]
        state = a + weight * (b - a)
        turn = np.arctan2(np.sin(b[2] - a[2]), np.cos(b[2] - a[2]))  # the shorter way round
        state[2] = a[2] + weight * turn
        return state


def scenario_frames(scenario: Scenario, steps) -> list[dict]:
    """A recorded scenario as stream frames (the service's FrameRequest JSON), one per step: the agents observed at
    it, time stamps 0.1 s apart. `macformer replay`, the streams benchmark and the tests send these."""
    tracks = scenario.tracks
    frames = []
    for step in steps:
        agents = [
            {
                "id": tracks.ids[i],
                "x": float(tracks.position[i, step, 0]),
                "y": float(tracks.position[i, step, 1]),
                "heading": float(tracks.heading[i, step]),
                "vx": float(tracks.velocity[i, step, 0]),
                "vy": float(tracks.velocity[i, step, 1]),
                "object_type": tracks.object_types[i],
            }
            for i in np.flatnonzero(tracks.valid[:, step])
        ]
        frames.append({"timestamp_s": round(TIMESTEP_S * step, 6), "agents": agents})
    return frames
