"""The FastAPI app: lifespan (load and warm the model), routers, auth, limits, errors, metrics.

uvicorn --factory macformer.server.app:create_app      # or: macformer serve
"""

from __future__ import annotations

import hmac
import time
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.routing import Match

from macformer import __version__
from macformer.runtime.predictor import Predictor
from macformer.server import oip, routes
from macformer.server.batcher import Batcher
from macformer.server.maps import MapCache
from macformer.server.metrics import Metrics
from macformer.server.schemas import ErrorResponse
from macformer.server.service import ApiError, Service
from macformer.server.settings import Settings

ERRORS = {code: {"model": ErrorResponse} for code in (400, 401, 404, 413, 422, 503, 504)}


UNDECODABLE = {  # why FastAPI's JSON decoding of a body failed, in words
    UnicodeDecodeError: "the body is not valid UTF-8",
    RecursionError: "the JSON is nested too deeply",
}
OPEN_PATHS = ("/v2/health/",)  # liveness and readiness probes never need the token
DOC_PATHS = ("/openapi.json", "/docs", "/redoc")  # open with a token only when MACFORMER_PUBLIC_DOCS=true


def _error(status: int, message: str, detail: list[dict] | None = None, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": message, "detail": detail or []}, status_code=status, headers=headers)


class _BodyTooLarge(Exception):
    pass


class JsonBodies:
    """ASGI middleware: a /v1 request body is JSON whatever its Content-Type says (curl's --data sends
    application/x-www-form-urlencoded, other clients send none), as the OIP route reads its body too."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["path"].startswith("/v1/") and scope["method"] in ("POST", "PUT", "PATCH"):
            headers = [(k, v) for k, v in scope["headers"] if k != b"content-type"]
            scope = {**scope, "headers": [*headers, (b"content-type", b"application/json")]}
        return await self.app(scope, receive, send)


class BodyLimit:
    """ASGI middleware: a body over `max_bytes` gets 413 before it is read into memory."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            return await self._refuse(scope, receive, send)
        if declared is None:  # chunked: read it here, at most max_bytes, then replay it (an error raised
            # while the app reads would reach FastAPI wrapped, and come out as a 400)
            messages, size = [], 0
            while True:
                message = await receive()
                messages.append(message)
                size += len(message.get("body", b""))
                if size > self.max_bytes:
                    return await self._refuse(scope, receive, send)
                if message["type"] != "http.request" or not message.get("more_body"):
                    break

            async def replay():
                return messages.pop(0) if messages else await receive()

            return await self.app(scope, replay, send)
        received = 0

        async def counted():
            nonlocal received
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                raise _BodyTooLarge
            return message

        try:
            await self.app(scope, counted, send)
        except _BodyTooLarge:
            await self._refuse(scope, receive, send)

    async def _refuse(self, scope, receive, send):
        response = _error(
            413,
            f"the request body is larger than {self.max_bytes} bytes (MACFORMER_MAX_BODY_BYTES)",
            [{"loc": "body", "msg": "too large"}],
        )
        await response(scope, receive, send)


def _validation_detail(error: dict) -> dict:
    """A pydantic/FastAPI error as {"loc": dotted field path, "msg"}; JSON that does not parse is at "body"."""
    parts = error["loc"][1:] if error["loc"][:1] == ("body",) else error["loc"]
    if error["type"] == "json_invalid":  # FastAPI's location here is a character offset, not a field
        reason = (error.get("ctx") or {}).get("error")
        where = f" at character {parts[0]}" if parts and isinstance(parts[0], int) else ""
        return {"loc": "body", "msg": f"not valid JSON{where}: {reason}" if reason else error["msg"]}
    return {"loc": ".".join(str(part) for part in parts) or "body", "msg": error["msg"]}


def _route_label(request: Request) -> str:
    route = request.scope.get("route")
    return getattr(route, "path", "unmatched")  # templates, not raw paths: bounded label values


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
        description="MacFormer (map-agent coupled transformer) on onnxruntime: scenario JSON in, "
        "K trajectories with probabilities per agent out.",
    )
    app.state.service = None
    app.include_router(routes.router)
    app.include_router(oip.router)
    app.include_router(oip.health)
    _document_oip_bodies(app)

    @app.get("/metrics", tags=["monitoring"], response_class=Response, responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
    async def prometheus_metrics() -> Response:
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    _add_error_handlers(app)
    _add_middleware(app, settings, metrics)
    return app


def _lifespan(settings: Settings, metrics: Metrics, predictor: Predictor | None):
    """Load the model and start the batcher when the service starts; stop the batcher when it stops."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        loaded = predictor or Predictor(settings.model, provider=settings.provider, threads=settings.threads, warmup=2)
        batcher = Batcher(
            loaded, metrics, settings.batching, settings.max_batch_wait_ms, settings.max_queue, settings.request_timeout_s
        )
        await batcher.start()
        app.state.service = Service(settings, loaded, batcher, MapCache(settings.max_maps, settings.max_map_cache_bytes), metrics)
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
    """Auth, request counting, CORS and the body limit (the last added runs first)."""

    def authorised(request: Request) -> bool:
        scheme, _, token = request.headers.get("authorization", "").partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(token.encode(), settings.token.encode())

    @app.middleware("http")
    async def require_token(request: Request, call_next):
        """With a token set, everything but the health probes needs it, the docs included unless
        public_docs opens them; checked before any body is read."""
        open_paths = OPEN_PATHS + DOC_PATHS if settings.public_docs else OPEN_PATHS
        if settings.token is None or request.url.path.startswith(open_paths) or authorised(request):
            return await call_next(request)
        return _error(
            401,
            "a valid bearer token is required (Authorization: Bearer <token>)",
            [{"loc": "header.authorization", "msg": "missing or wrong token"}],
            {"WWW-Authenticate": "Bearer"},
        )

    @app.middleware("http")
    async def count_requests(request: Request, call_next):
        started = time.perf_counter()
        response = await call_next(request)
        metrics.requests.labels(_route_label(request), request.method, str(response.status_code)).inc()
        metrics.stage_seconds.labels("http").observe(time.perf_counter() - started)
        return response

    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["*"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(JsonBodies)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
