"""What every route shares: settings, the predictor, the batcher, the map cache, the metrics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request

from macformer.runtime.predictor import Predictor
from macformer.server.batching import Batcher
from macformer.server.maps import MapCache
from macformer.server.metrics import Metrics
from macformer.server.settings import Settings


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

    @property
    def model_name(self) -> str:
        return self.predictor.path.stem

    @property
    def model_version(self) -> str:
        return self.predictor.metadata.get("macformer.model_version", "1")


def get_service(request: Request) -> Service:
    service = getattr(request.app.state, "service", None)
    if service is None:
        raise ApiError(503, "the model is not loaded yet", headers={"Retry-After": "1"})
    return service


ServiceDep = Annotated[Service, Depends(get_service)]
