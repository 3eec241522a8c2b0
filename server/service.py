"""What every route shares: settings, the predictor, the batcher, the map cache, the metrics."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from fastapi import Depends, Request

from macformer.runtime.predictor import Predictor, PreparedScene
from macformer.server.batcher import Batcher, Job, QueueFull, ShuttingDown
from macformer.server.maps import MapCache
from macformer.server.metrics import Metrics
from macformer.server.settings import Settings
from macformer.server.streams import StreamStore

CLIENT_CLOSED = 499  # nginx's status for "client closed request": logged and counted, never seen by the client


class ApiError(Exception):
    """An error answered as JSON {"error": message, "detail": [{"loc", "msg"}, ...]}."""

    def __init__(self, status: int, message: str, detail: list[dict] | None = None, headers: dict | None = None):
        self.status, self.message, self.detail, self.headers = status, message, detail or [], headers
        super().__init__(message)


@dataclass
class Service:
    settings: Settings
    predictor: Predictor
    batcher: Batcher
    maps: MapCache
    metrics: Metrics
    streams: StreamStore

    @property
    def model_name(self) -> str:
        return self.predictor.name

    @property
    def model_version(self) -> str:
        return self.predictor.version

    async def infer(
        self,
        scene: PreparedScene | None = None,
        raw: dict[str, np.ndarray] | None = None,
        client_gone: Awaitable[None] | None = None,
    ) -> Job:
        """The one admission path of every inference route: the bounded queue (503 when full), the
        request timeout (504), and the client: `client_gone` (see `disconnection`) completes when the
        connection closes. A request that timed out or whose client is gone is marked abandoned, so
        its graph calls that have not started never run."""
        try:
            job = self.batcher.submit(scene, raw)
        except QueueFull as error:
            if client_gone is not None:
                client_gone.close()
            retry = str(max(1, math.ceil(error.retry_after_s)))
            raise ApiError(
                503, f"the server is busy: {error}; retry in about {retry} s", headers={"Retry-After": retry}
            ) from None
        watcher = asyncio.ensure_future(client_gone) if client_gone is not None else None
        try:
            done, _ = await asyncio.wait(
                [job.future] + ([watcher] if watcher else []),
                timeout=self.settings.request_timeout_s,
                return_when=asyncio.FIRST_COMPLETED,
            )
        finally:
            if watcher is not None:
                watcher.cancel()
        if not job.future.done():
            job.abandoned = True
            if watcher in done:
                self.metrics.rejected.labels("disconnected").inc()
                raise ApiError(CLIENT_CLOSED, "the client closed the connection before the answer was ready")
            self.metrics.rejected.labels("timeout").inc()
            raise ApiError(504, f"no answer within {self.settings.request_timeout_s} s (MACFORMER_REQUEST_TIMEOUT_S)")
        try:
            job.future.result()  # a failed graph call raises here
        except ShuttingDown as error:  # queued work dropped when the shutdown's grace ran out
            raise ApiError(503, f"{error}; send the request again", headers={"Retry-After": "1"}) from None
        return job


async def disconnection(request: Request) -> None:
    """Completes when the client closes the connection (its body already read, the next ASGI message
    is the disconnect). Awaited beside the graph calls, so an abandoned request is noticed at once."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


def get_service(request: Request) -> Service:
    service = getattr(request.app.state, "service", None)
    if service is None:
        raise ApiError(503, "the model is not loaded yet", headers={"Retry-After": "1"})
    return service


ServiceDep = Annotated[Service, Depends(get_service)]
