"""The FastAPI app: lifespan (load and warm the model), routers, auth, limits, errors, metrics.

uvicorn --factory macformer.server.app:create_app      # or: macformer serve
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.routing import Match

from macformer import __version__
from macformer.data.json_format import error_loc
from macformer.runtime.predictor import Predictor
from macformer.server import oip, routes, stream_routes, viewer_routes
from macformer.server.batcher import Batcher
from macformer.server.maps import MapCache
from macformer.server.metrics import Metrics
from macformer.server.middleware import BodyLimit, CountResponses, JsonBodies, RequireToken
from macformer.server.middleware import error_response as _error
from macformer.server.schemas import ErrorResponse
from macformer.server.service import ApiError, Service
from macformer.server.settings import Settings
from macformer.server.streams import StreamStore

ERRORS = {code: {"model": ErrorResponse} for code in (400, 401, 404, 408, 413, 422, 503, 504)}


UNDECODABLE = {  # why FastAPI's JSON decoding of a body failed, in words
    UnicodeDecodeError: "the body is not valid UTF-8",
    RecursionError: "the JSON is nested too deeply",
}


def _validation_detail(error: dict) -> dict:
    """A pydantic/FastAPI error as {"loc": dotted field path, "msg"}; JSON that does not parse is at "body"."""
    loc = error_loc(error)  # with the path a check across fields names (json_format.FieldError)
    parts = loc[1:] if loc[:1] == ("body",) else loc
    if error["type"] == "json_invalid":  # FastAPI's location here is a character offset, not a field
        reason = (error.get("ctx") or {}).get("error")
        where = f" at character {parts[0]}" if parts and isinstance(parts[0], int) else ""
        return {"loc": "body", "msg": f"not valid JSON{where}: {reason}" if reason else error["msg"]}
    return {"loc": ".".join(str(part) for part in parts) or "body", "msg": error["msg"]}


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route answers on this path, OPTIONS included (asked of the router method by
    method: included routers do not expose their routes' paths)."""

    def answered(method: str) -> bool:
        return any(route.matches({**request.scope, "method": method})[0] == Match.FULL for route in request.app.router.routes)

    return sorted({"OPTIONS", *(m for m in ("DELETE", "GET", "HEAD", "PATCH", "POST", "PUT") if answered(m))})


def create_app(settings: Settings | None = None, predictor: Predictor | None = None) -> FastAPI:
    """The service. `predictor`: an already loaded one (tests); default: load settings.model."""
    settings = settings or Settings()
    metrics = Metrics()
    app = FastAPI(
        title="MacFormer trajectory prediction",
        version=__version__,
        lifespan=_lifespan(settings, metrics, predictor),
        responses=ERRORS,
        docs_url=None,  # served from the package by viewer_routes, not from a CDN
        redoc_url=None,
        description="MacFormer (map-agent coupled transformer) on onnxruntime: scenario JSON in, "
        "K trajectories with probabilities per agent out.",
    )
    app.state.service = None
    app.include_router(routes.router)
    app.include_router(stream_routes.router)
    app.include_router(oip.router)
    app.include_router(oip.health)
    viewer_routes.mount(app)
    app.state.viewer_scenario = _viewer_scenario(settings)
    _document_oip_bodies(app)

    @app.get("/metrics", tags=["monitoring"], response_class=Response, responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
    async def prometheus_metrics() -> Response:
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    _add_error_handlers(app)
    _add_middleware(app, settings, metrics)
    return app


def _viewer_scenario(settings: Settings) -> dict | None:
    """The scenario to show in the viewer (settings.viewer_scenario: an AV2 folder or a JSON file), as JSON."""
    if settings.viewer_scenario is None:
        return None
    from macformer.data import load_scenario, scenario_to_dict

    return scenario_to_dict(load_scenario(settings.viewer_scenario))


def _lifespan(settings: Settings, metrics: Metrics, predictor: Predictor | None):
    """Load the model and start the batcher when the service starts; stop the batcher when it stops."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        loaded = predictor or Predictor(settings.model, provider=settings.provider, threads=settings.threads, warmup=2)
        batcher = Batcher(
            loaded, metrics, settings.batching, settings.max_batch_wait_ms, settings.max_queue, settings.request_timeout_s
        )
        await batcher.start()
        maps = MapCache(settings.max_maps, settings.max_map_cache_bytes)
        app.state.service = Service(settings, loaded, batcher, maps, metrics, StreamStore(settings.max_streams))
        try:
            yield
        finally:
            app.state.service = None
            await batcher.stop()

    return lifespan


def _document_oip_bodies(app: FastAPI) -> None:
    """The OIP infer route reads its body itself (JSON, or JSON + binary tensors): add its schemas to OpenAPI."""
    default_openapi = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            default_openapi().setdefault("components", {}).setdefault("schemas", {}).update(oip.request_schemas())
        return app.openapi_schema

    app.openapi = openapi


def _add_error_handlers(app: FastAPI) -> None:
    """Every error as JSON that names the field and the reason (`_error`), a bug included."""

    @app.exception_handler(ApiError)
    async def api_error(request: Request, error: ApiError):
        return _error(error.status, error.message, error.detail, error.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, error: RequestValidationError):
        detail = [_validation_detail(e) for e in error.errors()]
        first = detail[0] if detail else {"loc": "", "msg": "invalid request"}
        more = f" (and {len(detail) - 1} more)" if len(detail) > 1 else ""
        return _error(422, f"{first['loc'] or 'body'}: {first['msg']}{more}", detail)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, error: StarletteHTTPException):
        if error.status_code == 400 and error.__cause__ is not None:  # FastAPI could not decode the body: say why, as a 422
            reason = UNDECODABLE.get(type(error.__cause__), str(error.__cause__)[:200])
            return _error(422, f"body: {reason}", [{"loc": "body", "msg": reason}])
        if error.status_code == 405:  # Starlette names only the first route of the path; list every route's methods
            allowed = ", ".join(_allowed_methods(request))
            if request.method == "OPTIONS":
                return Response(status_code=204, headers={"Allow": allowed})
            return _error(405, f"{request.method} is not allowed here (allowed: {allowed})", headers={"Allow": allowed})
        return _error(error.status_code, str(error.detail), headers=getattr(error, "headers", None))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, error: Exception):  # a bug, not the client's fault: say so, keep serving
        # Connection: close, so the client does not reuse a connection the server may drop after the error.
        return _error(500, f"internal error ({type(error).__name__}); please report it", headers={"Connection": "close"})


def _add_middleware(app: FastAPI, settings: Settings, metrics: Metrics) -> None:
    """server/middleware.py's layers; the last added runs first: responses counted, CORS (a browser's preflight
    carries no token), the token checked from the headers, the body read within its size and time limits."""
    app.add_middleware(JsonBodies)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes, timeout_s=settings.body_timeout_s)
    app.add_middleware(RequireToken, token=settings.token, public_docs=settings.public_docs)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["*"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(CountResponses, metrics=metrics)


def serve(settings: Settings, log_level: str = "info") -> None:
    """Run the service on uvicorn with the settings' connection bounds and graceful shutdown."""
    import uvicorn

    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=log_level,
        limit_concurrency=settings.max_connections,
        timeout_keep_alive=settings.keep_alive_timeout_s,
    )

    class Server(uvicorn.Server):
        async def shutdown(self, sockets=None) -> None:
            """While uvicorn waits for the requests in flight, queued work runs for shutdown_timeout_s at most;
            past it, what is still queued gets 503 with Retry-After, so the wait ends."""
            service = app.state.service
            closing = asyncio.ensure_future(service.batcher.close(settings.shutdown_timeout_s)) if service else None
            await super().shutdown(sockets)
            if closing is not None:
                await closing

    Server(config).run()
