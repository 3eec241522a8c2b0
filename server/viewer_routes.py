"""The browser viewer (/viewer) and the API docs (/docs), served from the package: no CDN, no internet.

Both pages get a Content-Security-Policy that allows only the service's own origin. The viewer's preloaded
scenario (`macformer view SCENARIO`, MACFORMER_VIEWER_SCENARIO) is read once at start-up from the server's own
settings, never from a path a request names.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from macformer.server.service import ApiError

VIEWER = Path(__file__).resolve().parent / "viewer"
DOCS_ASSETS = Path(__file__).resolve().parent / "docs_assets"
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; connect-src 'self'; "
    "object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)
SWAGGER_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>MacFormer API</title>
<link rel="stylesheet" href="/docs/static/swagger-ui.css"></head>
<body><div id="swagger-ui"></div>
<script src="/docs/static/swagger-ui-bundle.js"></script><script src="/docs/static/swagger-init.js"></script>
</body></html>"""

router = APIRouter(include_in_schema=False)


class _PolicedFiles(StaticFiles):
    """Static files with the page's Content-Security-Policy."""

    async def get_response(self, path: str, scope):
        response = await super().get_response(path, scope)
        response.headers["Content-Security-Policy"] = CSP
        return response


@router.get("/viewer")
async def viewer_page() -> FileResponse:
    return FileResponse(VIEWER / "index.html", headers={"Content-Security-Policy": CSP, "Cache-Control": "no-cache"})


@router.get("/docs")
async def docs_page() -> HTMLResponse:
    return HTMLResponse(SWAGGER_PAGE, headers={"Content-Security-Policy": CSP})


@router.get("/v1/viewer/scenario")
async def preloaded_scenario(request: Request) -> JSONResponse:
    """The scenario the service was started with (`macformer view`), for the viewer to open."""
    document = getattr(request.app.state, "viewer_scenario", None)
    if document is None:
        raise ApiError(404, "the service was started without a scenario to show", [{"loc": "scenario", "msg": "none"}])
    return JSONResponse(document)


def mount(app: FastAPI) -> None:
    """The viewer's and the docs' routes and static files."""
    import swagger_ui_bundle

    app.include_router(router)
    app.mount("/viewer/static", _PolicedFiles(directory=VIEWER), name="viewer")
    app.mount("/docs/static", _DocsFiles(Path(swagger_ui_bundle.swagger_ui_path)), name="docs")


class _DocsFiles(_PolicedFiles):
    """Swagger UI's packaged distribution, and the start-up script of this service."""

    def __init__(self, swagger: Path):
        super().__init__(directory=swagger)

    async def get_response(self, path: str, scope):
        if path == "swagger-init.js":
            return FileResponse(DOCS_ASSETS / path, headers={"Content-Security-Policy": CSP})
        return await super().get_response(path, scope)
