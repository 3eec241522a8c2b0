"""The service's ASGI middleware, outermost first: responses counted, the token checked from the headers, the
body bounded in size and time, and /v1 bodies read as JSON. Each is plain ASGI, so that nothing reads a body
before it is allowed to."""

from __future__ import annotations

import asyncio
import hmac
import time

from fastapi.responses import JSONResponse

from macformer.server.metrics import Metrics

# Liveness and readiness probes never need the token, nor do the viewer's static files (the page asks for the
# token, and sends it with every request that reads data).
OPEN_PATHS = ("/v2/health/", "/viewer")
DOC_PATHS = ("/openapi.json", "/docs")  # open with a token only when MACFORMER_PUBLIC_DOCS=true


def error_response(status: int, message: str, detail: list[dict] | None = None, headers: dict | None = None) -> JSONResponse:
    """Every error the service sends: {"error": what and why, "detail": [{"loc": field, "msg"}]}."""
    return JSONResponse({"error": message, "detail": detail or []}, status_code=status, headers=headers)


def bearer_matches(token: str, authorization: str) -> bool:
    """Whether an Authorization header value carries `token` as a bearer token (compared in constant time)."""
    scheme, _, given = authorization.partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(given.encode("latin-1", "replace"), token.encode())


def _route_label(scope: dict) -> str:
    route = scope.get("route")
    return getattr(route, "path", "unmatched")  # templates, not raw paths: bounded label values


class CountResponses:
    """Counts every response by route, method and status, the server's own errors (500) included: it sits
    outside everything that can fail, and counts a request that raised as the 500 it becomes."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started, status = time.perf_counter(), "no response"

        async def sending(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = str(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, sending)
        except Exception:
            status = "500" if status == "no response" else status
            raise
        finally:
            self.metrics.requests.labels(_route_label(scope), scope["method"], status).inc()
            self.metrics.stage_seconds.labels("http").observe(time.perf_counter() - started)


class RequireToken:
    """With a token set, every route but the health probes (and, with public_docs, the docs) needs
    `Authorization: Bearer <token>`. It is checked from the headers alone, before any byte of the body is read."""

    def __init__(self, app, token: str | None, public_docs: bool):
        self.app, self.token = app, token
        self.open_paths = OPEN_PATHS + DOC_PATHS if public_docs else OPEN_PATHS

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or self.token is None or scope["path"].startswith(self.open_paths):
            return await self.app(scope, receive, send)
        if bearer_matches(self.token, dict(scope["headers"]).get(b"authorization", b"").decode("latin-1")):
            return await self.app(scope, receive, send)
        response = error_response(
            401,
            "a valid bearer token is required (Authorization: Bearer <token>)",
            [{"loc": "header.authorization", "msg": "missing or wrong token"}],
            {"WWW-Authenticate": "Bearer", "Connection": "close"},  # the unread body is not waited for
        )
        await response(scope, receive, send)


class JsonBodies:
    """A /v1 request body is JSON whatever its Content-Type says (curl's --data sends
    application/x-www-form-urlencoded, other clients send none), as the OIP route reads its body too."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["path"].startswith("/v1/") and scope["method"] in ("POST", "PUT", "PATCH"):
            headers = [(k, v) for k, v in scope["headers"] if k != b"content-type"]
            scope["headers"] = [*headers, (b"content-type", b"application/json")]  # in place: outer layers read the route
        return await self.app(scope, receive, send)


class _BodyTooLarge(Exception):
    pass


class _BodyStalled(Exception):
    pass


class BodyLimit:
    """The body is read here, before the app sees it: over `max_bytes` it gets 413 (a declared length is refused
    before any byte is read), and a body that sends nothing for `timeout_s` gets 408, so a client that opens a body
    and stalls holds no connection for long. The app then reads the body from memory."""

    def __init__(self, app, max_bytes: int, timeout_s: float):
        self.app, self.max_bytes, self.timeout_s = app, max_bytes, timeout_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and (not (declared.isascii() and declared.isdigit()) or int(declared) > self.max_bytes):
            return await self._refuse(413, scope, receive, send)
        try:
            messages = await self._read_body(receive)
        except _BodyTooLarge:
            return await self._refuse(413, scope, receive, send)
        except _BodyStalled:
            return await self._refuse(408, scope, receive, send)

        async def replay():  # the body from memory, then what the client sends next (its disconnect)
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _read_body(self, receive) -> list[dict]:
        messages, size = [], 0
        while True:
            try:
                message = await asyncio.wait_for(receive(), self.timeout_s)
            except TimeoutError:
                raise _BodyStalled from None
            messages.append(message)
            size += len(message.get("body", b""))
            if size > self.max_bytes:
                raise _BodyTooLarge
            if message["type"] != "http.request" or not message.get("more_body"):
                return messages

    async def _refuse(self, status: int, scope, receive, send):
        if status == 413:
            message = f"the request body is larger than {self.max_bytes} bytes (MACFORMER_MAX_BODY_BYTES)"
            detail = [{"loc": "body", "msg": "too large"}]
        else:
            message = f"the request body sent nothing for {self.timeout_s:g} s (MACFORMER_BODY_TIMEOUT_S)"
            detail = [{"loc": "body", "msg": "stalled"}]
        await error_response(status, message, detail, {"Connection": "close"})(scope, receive, send)
