"""The supervisors' browser pages: server-rendered Jinja2 templates, plain JS and CSS.

``app.web.pages`` holds the page routes (``/login``, ``/logout``, ``/``, ``/clusters``,
``/clusters/{id}``, ``/dashboard``, ``/streams``, ``/admin``), which read through the
store's reads and the services, never through the API's route modules;
``app.web.headers`` the security headers of HTML responses; ``app.web.render`` the
pictures drawn on the server and ``app.web.pictures`` their cache; ``app.web.cloud`` an
RGB-D crop as a point cloud; ``app.web.timeline`` the dashboard's history. Templates
live in ``templates/`` and assets in ``static/`` at the repository root, beside
``migrations/``.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["STATIC", "TEMPLATES"]

_ROOT = Path(__file__).resolve().parents[2]
TEMPLATES = _ROOT / "templates"
STATIC = _ROOT / "static"
