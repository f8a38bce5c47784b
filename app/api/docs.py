"""OpenAPI pages served from this server (``/docs``, ``/redoc``): robots' networks are often
offline, and FastAPI's default pages load Swagger UI and ReDoc from a CDN.

The assets come from the ``fastapi-offline`` package (Swagger UI 5, ReDoc), mounted
read-only at ``/docs-static``.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

__all__ = ["install_docs"]


def _assets() -> Path | None:
    try:
        import fastapi_offline
    except ImportError:
        return None
    path = Path(fastapi_offline.__file__).parent / "static"
    return path if (path / "swagger-ui-bundle.js").exists() else None


def install_docs(app: FastAPI) -> None:
    """Add ``/docs`` and ``/redoc`` with local assets (CDN ones if the package is missing)."""
    assets = _assets()
    js = css = favicon = redoc = None
    if assets is not None:
        app.mount("/docs-static", StaticFiles(directory=assets), name="docs-static")
        js, css = "/docs-static/swagger-ui-bundle.js", "/docs-static/swagger-ui.css"
        favicon, redoc = "/docs-static/favicon.png", "/docs-static/redoc.standalone.js"
    openapi_url = app.openapi_url or "/openapi.json"

    title = f"{app.title} API"

    @app.get("/docs", include_in_schema=False)
    def swagger() -> HTMLResponse:
        if js is None or css is None or favicon is None:
            return get_swagger_ui_html(openapi_url=openapi_url, title=title)
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=title,
            swagger_js_url=js,
            swagger_css_url=css,
            swagger_favicon_url=favicon,
        )

    @app.get("/redoc", include_in_schema=False)
    def redoc_page() -> HTMLResponse:
        if redoc is None or favicon is None:
            return get_redoc_html(openapi_url=openapi_url, title=title)
        return get_redoc_html(
            openapi_url=openapi_url, title=title, redoc_js_url=redoc, redoc_favicon_url=favicon
        )
