"""The OpenAPI pages work without internet: their assets are served by the app itself."""

from __future__ import annotations

from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings


def test_docs_pages_use_local_assets(tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = Settings(data_dir=tmp_path, log_format="text", log_level="WARNING")
    with TestClient(create_app(settings)) as client:
        page = client.get("/docs")
        assert page.status_code == 200
        assert "/docs-static/swagger-ui-bundle.js" in page.text
        assert "cdn.jsdelivr" not in page.text
        asset = client.get("/docs-static/swagger-ui-bundle.js")
        assert asset.status_code == 200
        assert len(asset.content) > 100_000
        redoc = client.get("/redoc")
        assert "/docs-static/redoc.standalone.js" in redoc.text
        assert client.get("/openapi.json").json()["openapi"].startswith("3.")
