"""Dynamic batching: concurrent requests share 32-agent graph calls, off the event loop.

Each request's scene arrives packed (`PreparedScene`: one or more 32-agent batches). A
single worker task takes the oldest waiting batch and, if it leaves agent and lane slots
free, waits up to `max_wait_ms` for other requests' batches that fit beside it
(`runtime.combine`, exact: scenes in one call cannot see each other). The graph runs in
one worker thread, so inference never blocks the event loop and calls do not compete for
cores. The queue is bounded: a request that would overfill it is refused (`QueueFull`).
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from macformer.runtime.combine import combine, fits, split
from macformer.runtime.contract import NUM_AGENTS
from macformer.runtime.predictor import Predictor, PreparedScene
from macformer.server.metrics import Metrics


class QueueFull(RuntimeError):
    def __init__(self, message: str, retry_after_s: float):
        super().__init__(message)
        self.retry_after_s = retry_after_s  # when the backlog in front of it should be done


class ShuttingDown(QueueFull):
    """The server is stopping: the request is refused, or its queued work dropped, and may be sent again."""

    def __init__(self):
        super().__init__("the server is shutting down", 1.0)


@dataclass
class Job:
    """One request's scene (or an OIP v2 request's raw graph inputs) on its way through the batcher."""

    scene: PreparedScene | None
    future: asyncio.Future
    raw: dict[str, np.ndarray] | None = None  # the contract's inputs as given: one call of its own, never combined
    enqueued: float = field(default_factory=time.perf_counter)
    outputs: list = field(default_factory=list)  # per batch of the scene: [trajectories, probabilities]
    started: float | None = None  # when its first graph call began
    inference_s: float = 0.0
    shared_calls: int = 0
    abandoned: bool = False  # the request timed out or its client hung up: skip what is left

    def __post_init__(self):
        self.outputs = [None] * (1 if self.scene is None else len(self.scene.batches))


@dataclass
class _Unit:
    job: Job
    index: int  # which of the job's batches
    targets: int = field(init=False)  # the agents this call computes, its cost (counted once, on arrival)

    def __post_init__(self):
        inputs = self.inputs()
        self.targets = max(
            1, int((inputs["target_mask"] & inputs["agent_valid"].any(-1)).sum())
        )  # an empty call still runs slot 0

    @property
    def batch(self):
        return self.job.scene.batches[self.index]

    @property
    def combinable(self) -> bool:
        return self.job.raw is None  # raw inputs may leave gaps between occupied slots: they run alone

    def inputs(self) -> dict[str, np.ndarray]:
        return self.job.raw if self.job.raw is not None else self.batch.graph_inputs()

    def agents(self) -> int:
        return int(self.inputs()["agent_valid"].any(-1).sum())


class Batcher:
    """Admission counts work: a graph call costs about its number of targets times the measured
    seconds per target (a moving average over the calls run). A request is refused at once when
    the queue holds max_queue calls, or when the work in front of it would outlast timeout_s."""

    def __init__(
        self,
        predictor: Predictor,
        metrics: Metrics,
        batching: bool,
        max_wait_ms: float,
        max_queue: int,
        timeout_s: float | None = None,
    ):
        self.predictor, self.metrics = predictor, metrics
        self.batching, self.max_wait_s, self.max_queue, self.timeout_s = batching, max_wait_ms / 1e3, max_queue, timeout_s
        self.seconds_per_target: float | None = None  # measured; None until the first call
        self._queue: deque[_Unit] = deque()
        self._arrived: asyncio.Event | None = None
        self._worker: asyncio.Task | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="macformer-inference")
        self._closing = False

    async def start(self) -> None:
        self._arrived = asyncio.Event()
        self._worker = asyncio.create_task(self._run(), name="macformer-batcher")

    async def stop(self) -> None:
        if self._worker:
            self._worker.cancel()
            try:
                await self._worker
            except asyncio.CancelledError:
                pass
        self._drop_queued()
        self._executor.shutdown(wait=True)

    async def close(self, grace_s: float) -> None:
        """Refuse new work, let the queued work run for up to `grace_s`, then drop what is still queued: its
        requests get ShuttingDown. The graph call in flight finishes either way."""
        self._closing = True
        deadline = time.perf_counter() + grace_s
        while self._queue and time.perf_counter() < deadline:
            await asyncio.sleep(0.05)
        self._drop_queued()

    def _drop_queued(self) -> None:
        for unit in self._queue:
            if not unit.job.future.done():
                unit.job.future.set_exception(ShuttingDown())
        self._queue.clear()

    def backlog_s(self) -> float:
        """Estimated seconds of the work waiting (0 before any call was measured)."""
        return sum(u.targets for u in self._queue) * (self.seconds_per_target or 0.0)

    def submit(self, scene: PreparedScene | None = None, raw: dict[str, np.ndarray] | None = None) -> Job:
        """Queue a scene's batches, or one raw graph call (OIP v2 infer): every inference takes this path."""
        if self._closing:
            raise ShuttingDown()
        job = Job(scene, asyncio.get_running_loop().create_future(), raw)
        units = [_Unit(job, i) for i in range(len(job.outputs))]
        backlog = self.backlog_s()
        if len(self._queue) + len(units) > self.max_queue:
            self.metrics.rejected.labels("queue_full").inc()
            raise QueueFull(f"{len(self._queue)} batches are already waiting (limit {self.max_queue})", backlog)
        own = sum(u.targets for u in units) * (self.seconds_per_target or 0.0)
        if self._queue and self.timeout_s and backlog + own > self.timeout_s:
            self.metrics.rejected.labels("backlog").inc()
            raise QueueFull(
                f"the work waiting (about {backlog:.1f} s) and this request's (about {own:.1f} s) would outlast "
                f"the {self.timeout_s:g} s timeout",
                backlog,
            )
        self._queue.extend(units)
        self.metrics.queue_depth.set(len(self._queue))
        self._arrived.set()
        return job

    def _take_fitting(self, group: list[_Unit]) -> None:
        """Move queued units that fit beside `group` into it (oldest first)."""
        for unit in list(self._queue):
            if unit.job.abandoned:
                self._queue.remove(unit)
            elif unit.combinable and fits([u.batch for u in group], unit.batch):
                self._queue.remove(unit)
                group.append(unit)

    async def _next_group(self) -> list[_Unit]:
        while not self._queue:
            self._arrived.clear()
            await self._arrived.wait()
        first = self._queue.popleft()
        group = [first]
        if not self.batching or first.job.abandoned or not first.combinable:
            return group
        deadline = time.perf_counter() + self.max_wait_s
        while True:
            self._take_fitting(group)
            left = deadline - time.perf_counter()
            if sum(u.agents() for u in group) >= NUM_AGENTS or left <= 0:
                return group
            self._arrived.clear()
            try:
                await asyncio.wait_for(self._arrived.wait(), timeout=left)
            except asyncio.TimeoutError:
                pass

    async def _run(self) -> None:
        while True:
            group = [u for u in await self._next_group() if not u.job.abandoned]
            self.metrics.queue_depth.set(len(self._queue))
            if not group:
                continue
            try:
                await self._run_group(group)
            except Exception as error:  # a failing call fails its requests, never the worker
                for unit in group:
                    if not unit.job.future.done():
                        unit.job.future.set_exception(error)

    async def _run_group(self, group: list[_Unit]) -> None:
        if len(group) == 1:
            inputs, placements = group[0].inputs(), None
        else:
            inputs, placements = combine([u.batch for u in group])
        started = time.perf_counter()
        for unit in group:
            unit.job.started = unit.job.started or started
        outputs = await asyncio.get_running_loop().run_in_executor(self._executor, self.predictor.run_inputs, inputs)
        elapsed = time.perf_counter() - started
        per_target = elapsed / sum(u.targets for u in group)
        self.seconds_per_target = (
            per_target if self.seconds_per_target is None else 0.7 * self.seconds_per_target + 0.3 * per_target
        )
        self.metrics.graph_calls.inc()
        self.metrics.batch_fill.observe(sum(u.agents() for u in group) / NUM_AGENTS)
        sharing = len({id(u.job) for u in group})  # requests in this call
        self.metrics.batch_requests.observe(sharing)
        per_scene = [outputs] if placements is None else split(outputs, placements)
        for unit, scene_outputs in zip(group, per_scene):
            job = unit.job
            job.outputs[unit.index] = scene_outputs
            job.inference_s += elapsed
            job.shared_calls += sharing > 1
            if all(o is not None for o in job.outputs) and not job.future.done():
                job.future.set_result(job)
