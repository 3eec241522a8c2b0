"""/v1/streams: frames in, predictions out, with the history kept by the server (server/streams.py).

Every route takes the same token, limits and admission as /v1/predict. A frame that is refused (409, 422, or a
503 or 504 from admission) leaves its stream exactly as it was, so the client can send it again.
"""

from __future__ import annotations

import json
import time

from fastapi import APIRouter, Response, WebSocket, WebSocketDisconnect
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from macformer.data.errors import ScenarioError
from macformer.data.json_format import error_loc, lane_map_from_model
from macformer.data.prediction import prediction_entries
from macformer.runtime.frames import FrameHistory, StaleFrame
from macformer.runtime.lanes import segment_lanes
from macformer.server.limits import check_agents, check_cost, check_lanes
from macformer.server.middleware import bearer_matches
from macformer.server.schemas import FrameRequest, PredictResponse, StreamCreated, StreamInfo, StreamRequest
from macformer.server.service import ApiError, Service, ServiceDep
from macformer.server.streams import Stream, StreamsFull

router = APIRouter(prefix="/v1", tags=["streams"])


def _stream(service: Service, stream_id: str) -> Stream:
    stream = service.streams.get(stream_id)
    if stream is None:
        raise ApiError(
            404,
            f"stream {stream_id!r} is not open: it expired, was deleted, or the server restarted (streams are in memory)",
            [{"loc": "stream_id", "msg": "unknown stream"}],
        )
    return stream


def _stream_map(body: StreamRequest, service: Service):
    """The stream's lane map and its segments, cut once here (a named map's come from the map cache)."""
    if (body.map_id is None) == (body.map is None):
        raise ApiError(422, "give map_id or map, not both", [{"loc": "map_id", "msg": "one of map_id and map"}])
    if body.map_id is not None:
        cached = service.maps.get(body.map_id)
        if cached is None:
            raise ApiError(404, f"map_id {body.map_id!r} is not in the map cache", [{"loc": "map_id", "msg": "unknown map id"}])
        return cached.lane_map, cached.segments
    check_lanes(body.map, service.settings, "map.")
    lane_map = lane_map_from_model(body.map)
    try:
        lane_map.validate("map")
    except ScenarioError as error:
        raise ApiError(422, str(error), [{"loc": "map", "msg": error.reason}]) from None
    return lane_map, segment_lanes(lane_map)


@router.post("/streams", response_model=StreamCreated, status_code=201, summary="Open a stream on a map")
async def open_stream(body: StreamRequest, service: ServiceDep) -> StreamCreated:
    lane_map, segments = await run_in_threadpool(_stream_map, body, service)
    ttl_s = min(body.ttl_s or service.settings.stream_ttl_s, service.settings.stream_ttl_s)
    try:
        stream = service.streams.open(
            lane_map=lane_map,
            segments=segments,
            history=FrameHistory(service.predictor.protocol),
            targets=body.targets,
            ttl_s=ttl_s,
        )
    except StreamsFull as error:
        retry = str(max(1, int(error.retry_after_s) + 1))
        raise ApiError(503, f"{error}; retry in about {retry} s", headers={"Retry-After": retry}) from None
    service.metrics.streams.set(len(service.streams))
    return StreamCreated(stream_id=stream.stream_id, expires_in_s=stream.expires_in_s())


@router.get("/streams/{stream_id}", response_model=StreamInfo, summary="A stream's state")
async def stream_info(stream_id: str, service: ServiceDep) -> StreamInfo:
    stream = _stream(service, stream_id)
    return StreamInfo(
        stream_id=stream_id,
        agents=len(stream.history.agent_ids()),
        history_steps=stream.history.steps,
        frames=stream.frames,
        last_timestamp_s=stream.history.last_timestamp_s,
        expires_in_s=stream.expires_in_s(),
    )


@router.delete("/streams/{stream_id}", status_code=204, summary="Close a stream")
async def close_stream(stream_id: str, service: ServiceDep) -> Response:
    _stream(service, stream_id)
    service.streams.close(stream_id)
    service.metrics.streams.set(len(service.streams))
    return Response(status_code=204)


@router.post("/streams/{stream_id}/frames", response_model=PredictResponse, summary="Add a frame; predict at it")
async def post_frame(stream_id: str, body: FrameRequest, service: ServiceDep) -> PredictResponse:
    return await frame(_stream(service, stream_id), body, service)


def _check_frame(stream: Stream, body: FrameRequest, service: Service) -> None:
    """What makes a frame bad, before anything is changed: 409 for its time stamp, 422 for its content."""
    check_agents(body.agents, service.settings)
    try:
        stream.history.check(body.timestamp_s)
    except StaleFrame as error:
        raise ApiError(409, str(error), [{"loc": "timestamp_s", "msg": "not after the last frame"}]) from None


def _targets(stream: Stream, body: FrameRequest, service: Service) -> list[str]:
    if body.targets is not None:
        present = {agent.id for agent in body.agents}
        for i, target in enumerate(body.targets):
            if target not in present:
                raise ApiError(
                    422,
                    f"targets.{i}: {target!r} is not an agent of this frame",
                    [{"loc": f"targets.{i}", "msg": "not in the frame"}],
                )
        return list(body.targets)
    if stream.targets == "named":
        return []
    if len(body.agents) > service.settings.max_targets:
        raise ApiError(
            422,
            f"targets: the frame's {len(body.agents)} agents are more than the limit of "
            f"{service.settings.max_targets} predicted per frame; name the targets",
            [{"loc": "targets", "msg": "name the agents to predict"}],
        )
    return [agent.id for agent in body.agents]


async def frame(stream: Stream, body: FrameRequest, service: Service) -> PredictResponse:
    """Add a frame to the stream and, unless it asks not to, predict at it. Used by the HTTP and WebSocket routes."""
    async with stream.lock:
        started = time.perf_counter()
        try:
            _check_frame(stream, body, service)
            targets = _targets(stream, body, service) if body.predict else []
        except ApiError:
            service.metrics.frames.labels("refused").inc()
            raise
        kept, count = list(stream.history.frames), stream.frames
        stream.add(body.timestamp_s, body.agents)
        try:
            response = await _predict(stream, targets, service, started)
        except BaseException:  # refused by admission or cancelled: the stream is as it was
            stream.history.frames, stream.frames = kept, count
            service.metrics.frames.labels("refused").inc()
            raise
        service.metrics.frames.labels("predicted" if targets else "kept").inc()
        return response


async def _predict(stream: Stream, targets: list[str], service: Service, started: float) -> PredictResponse:
    predictor, steps = service.predictor, stream.history.steps
    timings = {"preprocess": 0.0, "queue": 0.0, "inference": 0.0, "postprocess": 0.0}
    entries, calls, shared = [], 0, 0
    if targets:
        scenario = stream.history.scenario(stream.lane_map, stream.stream_id)
        scene = await run_in_threadpool(predictor.prepare, scenario, targets, None, stream.segments)
        check_cost(scene, False, service.settings)
        job = await service.infer(scene)
        answered = time.perf_counter()
        entries = prediction_entries(predictor.collect(scene, job.outputs))
        timings = {
            "preprocess": scene.preprocess_ms,
            "queue": (job.started - job.enqueued) * 1e3,
            "inference": job.inference_s * 1e3,
            "postprocess": (time.perf_counter() - answered) * 1e3,
        }
        calls, shared = len(scene.batches), job.shared_calls
    return PredictResponse(
        model=predictor.model_ref(),
        scenario_id=stream.stream_id,
        prediction_step=steps - 1,
        future_times_s=predictor.future_times_s.round(3).tolist(),
        predictions=entries,
        timings_ms={**{k: round(v, 3) for k, v in timings.items()}, "total": round((time.perf_counter() - started) * 1e3, 3)},
        graph_calls=calls,
        shared_calls=shared,
    )


def _socket_error(status: int, message: str, detail: list | None = None) -> dict:
    return {"status": status, "error": message, "detail": detail or []}


def _authorised(token: str | None, header: str) -> bool:
    return token is None or bearer_matches(token, header)


@router.websocket("/streams/{stream_id}/ws")
async def stream_socket(websocket: WebSocket, stream_id: str) -> None:
    """Each text message is a frame (FrameRequest JSON) and each reply its prediction (PredictResponse JSON), in
    order; an error is {"status", "error", "detail"} and the socket stays open. The token comes in the
    Authorization header, or as the first message, {"token": "..."}."""
    service: Service | None = websocket.app.state.service
    await websocket.accept()
    if service is None:
        await websocket.close(code=1013, reason="the model is not loaded yet")
        return
    token = service.settings.token
    if not _authorised(token, websocket.headers.get("authorization", "")):
        first = await websocket.receive_text()
        try:
            given = str(json.loads(first).get("token", ""))
        except (ValueError, AttributeError):
            given = ""
        if not _authorised(token, f"Bearer {given}"):
            await websocket.close(code=1008, reason="a valid bearer token is required")
            return
    try:
        while True:
            text = await websocket.receive_text()
            try:
                stream = _stream(service, stream_id)
                body = FrameRequest.model_validate_json(text)
                reply = (await frame(stream, body, service)).model_dump(mode="json")
            except ValidationError as error:
                detail = [{"loc": ".".join(map(str, error_loc(e))), "msg": e["msg"]} for e in error.errors()]
                reply = _socket_error(422, f"{detail[0]['loc']}: {detail[0]['msg']}", detail)
            except ApiError as error:
                reply = _socket_error(error.status, error.message, error.detail)
            await websocket.send_json(reply)
    except WebSocketDisconnect:
        pass
