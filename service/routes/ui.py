"""Pages served by the app itself, with every script and style local (they work offline):

- ``/docs`` (Swagger UI) and ``/redoc`` (ReDoc) on the assets of the ``fastapi-offline`` package,
  served under ``/static/docs/`` (ReDoc's one outside reference, its attribution logo, points to the
  local favicon instead);
- ``/ui``, the results page (``service/ui/``: records, jobs, a job's result and every curve plotted with
  the vendored uPlot; served under ``/static/ui/``).

The pages and their assets are open (like ``/healthz``); the page's API calls carry the key the user
enters (kept in the browser's session storage).
"""

from __future__ import annotations

from pathlib import Path

import fastapi_offline
from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

DOCS_ASSETS = Path(fastapi_offline.__file__).parent / "static"
UI_DIR = Path(__file__).resolve().parents[1] / "ui"
REDOC_LOGO = b"https://cdn.redoc.ly/redoc/logo-mini.svg"


def install_pages(app: FastAPI) -> None:
    """Add ``/docs``, ``/redoc`` and ``/ui`` with their local assets (the app is made with
    ``docs_url=None, redoc_url=None``, so FastAPI's CDN-based pages are not there)."""
    redoc_js = (DOCS_ASSETS / "redoc.standalone.js").read_bytes()
    redoc_js = redoc_js.replace(REDOC_LOGO, b"/static/docs/favicon.png")

    @app.get("/static/docs/redoc.standalone.js", include_in_schema=False)
    def redoc_script() -> Response:
        return Response(redoc_js, media_type="text/javascript", headers={"Cache-Control": "max-age=3600"})

    app.mount("/static/docs", StaticFiles(directory=DOCS_ASSETS), name="docs-assets")
    app.mount("/static/ui", StaticFiles(directory=UI_DIR), name="ui-assets")
    title = app.title

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{title} - Swagger UI",
            oauth2_redirect_url="/docs/oauth2-redirect",
            swagger_js_url="/static/docs/swagger-ui-bundle.js",
            swagger_css_url="/static/docs/swagger-ui.css",
            swagger_favicon_url="/static/docs/favicon.png",
        )

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    def swagger_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{title} - ReDoc",
            redoc_js_url="/static/docs/redoc.standalone.js",
            redoc_favicon_url="/static/docs/favicon.png",
            with_google_fonts=False,
        )

    @app.get("/ui", include_in_schema=False)
    def results_page() -> FileResponse:
        return FileResponse(UI_DIR / "index.html", media_type="text/html")
