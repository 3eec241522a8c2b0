"""Streams: the server keeps each client's history, so that a client sends one frame of tracked objects at a
time, as an autonomy stack's tracker publishes them.

A stream holds its map (parsed, and its lane segments cut once at creation) and a FrameHistory. Streams live in
memory only: a restart ends them all. They are bounded in number (max_streams), in time (a TTL since the last
frame) and in memory (the history keeps only the frames of its window, of at most max_agents agents each).
"""

from __future__ import annotations

import asyncio
import secrets
import time
from dataclasses import dataclass, field

import numpy as np

from macformer.data.scenario import LaneMap
from macformer.runtime.frames import Frame, FrameHistory
from macformer.runtime.lanes import LaneSegments


@dataclass
class Stream:
    stream_id: str
    lane_map: LaneMap
    segments: LaneSegments
    history: FrameHistory
    targets: str  # the policy: "all" or "named"
    ttl_s: float
    last_used: float = field(default_factory=time.monotonic)
    frames: int = 0
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)  # one frame at a time, in order

    def expires_in_s(self, now: float | None = None) -> float:
        return max(0.0, self.last_used + self.ttl_s - (now if now is not None else time.monotonic()))

    def add(self, timestamp_s: float, agents: list) -> None:
        states = {a.id: np.array([a.x, a.y, a.heading, a.vx, a.vy]) for a in agents}
        self.history.add(Frame(timestamp_s, states, {a.id: a.object_type for a in agents}))
        self.frames += 1
        self.last_used = time.monotonic()


class StreamsFull(RuntimeError):
    def __init__(self, limit: int, retry_after_s: float):
        super().__init__(f"{limit} streams are open (MACFORMER_MAX_STREAMS)")
        self.retry_after_s = retry_after_s


class StreamStore:
    def __init__(self, max_streams: int):
        self.max_streams = max_streams
        self._streams: dict[str, Stream] = {}

    def __len__(self) -> int:
        self._expire()
        return len(self._streams)

    def open(self, **fields) -> Stream:
        self._expire()
        if len(self._streams) >= self.max_streams:
            soonest = min(stream.expires_in_s() for stream in self._streams.values())
            raise StreamsFull(self.max_streams, soonest)
        stream_id = secrets.token_urlsafe(12)  # not guessable: a stream id is as good as its creator's access
        stream = self._streams[stream_id] = Stream(stream_id, **fields)
        return stream

    def get(self, stream_id: str) -> Stream | None:
        self._expire()
        return self._streams.get(stream_id)

    def close(self, stream_id: str) -> bool:
        return self._streams.pop(stream_id, None) is not None

    def _expire(self) -> None:
        now = time.monotonic()
        for stream_id in [k for k, s in self._streams.items() if s.expires_in_s(now) <= 0 and not s.lock.locked()]:
            del self._streams[stream_id]
