"""The project's own API: /v1/predict, the map cache, /v1/model."""

from __future__ import annotations

import dataclasses
import time

from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

from macformer.data.errors import ScenarioError
from macformer.data.json_format import lane_map_from_model, scenario_from_model
from macformer.data.prediction import prediction_entries
from macformer.runtime.contract import NUM_AGENTS, NUM_LANE_SLOTS, input_specs, output_specs
from macformer.runtime.predictor import PreparedScene
from macformer.server.limits import check_cost, check_lanes, check_scenario
from macformer.server.maps import MapTooLarge
from macformer.server.schemas import MapId, MapInfo, MapList, MapRequest, PredictRequest, PredictResponse
from macformer.server.service import ApiError, Service, ServiceDep, disconnection

router = APIRouter(prefix="/v1", tags=["predict"])


def _scenario_error(error: ScenarioError, prefix: str = "scenario") -> ApiError:
    """422 with each problem's location under `prefix` (the request field the document came in; "" for the body)."""
    detail = [{"loc": ".".join(part for part in (prefix, d["loc"]) if part), "msg": d["msg"]} for d in error.details]
    return ApiError(422, str(error), detail)


def _prepare(request: PredictRequest, service: Service) -> PreparedScene:
    """Validate and pack the request (in a worker thread: this is numpy work)."""
    doc = request.scenario
    check_scenario(doc, request.targets, service.settings)
    segments = None
    try:
        scenario = scenario_from_model(doc).validate("scenario")
        if request.map_id is not None:
            if doc.lanes:
                raise ApiError(
                    422,
                    "scenario.lanes: must be empty when map_id is given",
                    [{"loc": "scenario.lanes", "msg": "send either lanes or map_id, not both"}],
                )
            cached = service.maps.get(request.map_id)
            if cached is None:
                raise ApiError(
                    404,
                    f"map_id {request.map_id!r} is not in the map cache (upload it with PUT /v1/maps/{{map_id}})",
                    [{"loc": "map_id", "msg": "unknown map id"}],
                )
            scenario = dataclasses.replace(scenario, lane_map=cached.lane_map)
            segments = cached.segments
        scene = service.predictor.prepare(scenario, request.targets, request.current_step, segments)
    except ScenarioError as error:
        if error.where.startswith(("targets", "current_step")):
            raise ApiError(422, str(error), [{"loc": error.where, "msg": error.reason}]) from None
        raise _scenario_error(error) from None
    check_cost(scene, request.targets is None, service.settings)
    return scene


@router.post("/predict", response_model=PredictResponse, summary="Predict K trajectories per target agent")
async def predict(request: PredictRequest, service: ServiceDep, connection: Request) -> PredictResponse:
    started = time.perf_counter()
    scene = await run_in_threadpool(_prepare, request, service)
    job = await service.infer(scene, client_gone=disconnection(connection))
    answered = time.perf_counter()
    predictions = service.predictor.collect(scene, job.outputs)
    entries = prediction_entries(predictions)
    done = time.perf_counter()
    queue_s = job.started - job.enqueued
    timings = {
        "preprocess": scene.preprocess_ms,
        "queue": queue_s * 1e3,
        "inference": job.inference_s * 1e3,
        "postprocess": (done - answered) * 1e3,
        "total": (done - started) * 1e3,
    }
    for stage, ms in timings.items():
        service.metrics.stage_seconds.labels(stage).observe(ms / 1e3)
    window = scene.window
    return PredictResponse(
        model=service.predictor.model_ref(),
        scenario_id=window.scenario_id,
        prediction_step=request.current_step if request.current_step is not None else request.scenario.num_observed - 1,
        future_times_s=service.predictor.future_times_s.round(3).tolist(),
        predictions=entries,
        timings_ms={k: round(v, 3) for k, v in timings.items()},
        graph_calls=len(scene.batches),
        shared_calls=job.shared_calls,
    )


def _info(map_id: str, cached) -> MapInfo:
    return MapInfo(map_id=map_id, lanes=len(cached.lane_map.lanes), segments=len(cached.segments.valid), bytes=cached.bytes)


def _put_map(map_id: str, body: MapRequest, service: Service):
    check_lanes(body, service.settings, "")
    lane_map = lane_map_from_model(body)
    try:
        lane_map.validate("map")
        return service.maps.put(map_id, lane_map)
    except ScenarioError as error:
        raise _scenario_error(error, prefix="") from None
    except MapTooLarge as error:
        raise ApiError(413, str(error)) from None


@router.put(
    "/maps/{map_id}",
    response_model=MapInfo,
    status_code=201,
    tags=["maps"],
    responses={200: {"model": MapInfo, "description": "an existing map was replaced"}},
    summary="Upload (201) or replace (200) a lane map that predict requests can name by map_id",
)
async def put_map(map_id: MapId, body: MapRequest, service: ServiceDep, response: Response) -> MapInfo:
    cached, replaced = await run_in_threadpool(_put_map, map_id, body, service)
    if replaced:
        response.status_code = 200
    service.metrics.maps_cached.set(len(service.maps.items()))
    service.metrics.map_cache_bytes.set(service.maps.bytes)
    return _info(map_id, cached)


@router.get("/maps", response_model=MapList, tags=["maps"], summary="The cached maps, least recently used first")
async def list_maps(service: ServiceDep) -> MapList:
    items = service.maps.items()
    return MapList(
        maps=[_info(k, v) for k, v in items], bytes=sum(v.bytes for _, v in items), max_bytes=service.settings.max_map_cache_bytes
    )


@router.get("/maps/{map_id}", response_model=MapInfo, tags=["maps"])
async def get_map(map_id: MapId, service: ServiceDep) -> MapInfo:
    cached = service.maps.get(map_id)
    if cached is None:
        raise ApiError(404, f"map_id {map_id!r} is not in the map cache", [{"loc": "map_id", "msg": "unknown map id"}])
    return _info(map_id, cached)


@router.delete("/maps/{map_id}", status_code=204, tags=["maps"])
async def delete_map(map_id: MapId, service: ServiceDep) -> Response:
    if not service.maps.delete(map_id):
        raise ApiError(404, f"map_id {map_id!r} is not in the map cache", [{"loc": "map_id", "msg": "unknown map id"}])
    service.metrics.maps_cached.set(len(service.maps.items()))
    service.metrics.map_cache_bytes.set(service.maps.bytes)
    return Response(status_code=204)


@router.get("/model", tags=["model"], summary="The served model: metadata recorded at export, the array contract, providers")
async def model_info(service: ServiceDep) -> dict:
    predictor = service.predictor
    protocol = predictor.protocol
    described = predictor.describe()
    described["path"] = predictor.path.name  # the file name only: the server's folders are nobody's business
    return {
        "name": service.model_name,
        "version": service.model_version,
        **described,
        "agents_per_call": NUM_AGENTS,
        "lane_slots_per_call": NUM_LANE_SLOTS,
        "history_steps": protocol.history,
        "future_steps": protocol.future,
        "inputs": [{"name": s.name, "shape": list(s.shape), "dtype": s.dtype} for s in input_specs(protocol)],
        "outputs": [
            {"name": s.name, "shape": list(s.shape), "dtype": s.dtype} for s in output_specs(protocol, predictor.num_modes)
        ],
        "batching": {
            "enabled": service.settings.batching,
            "max_wait_ms": service.settings.max_batch_wait_ms,
            "max_queue": service.settings.max_queue,
        },
    }
