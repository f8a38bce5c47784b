"""Who may import whom: the layers of the two packages, checked on their source.

``oscl_core`` never imports the web stack, a database, the app package or the
environment. In ``app``, the store (``app.db``) and the services (``app.services``)
sit below the command line, the HTTP layer, the pages and the app factory, and never
import them (the store not the services either) — lazy imports inside functions
included, since they close an import loop just the same.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CORE_FORBIDDEN = {
    "app",
    "fastapi",
    "starlette",
    "uvicorn",
    "sqlalchemy",
    "alembic",
    "pydantic",
    "jinja2",
    "httpx",
    "os",
}
ABOVE_THE_SERVICES = {"app.cli", "app.api", "app.web", "app.main"}
APP_FORBIDDEN = {
    "app/services": ABOVE_THE_SERVICES,
    "app/db": ABOVE_THE_SERVICES | {"app.services"},
}


def imported_modules(path: Path) -> Iterator[str]:
    """The absolute names ``path`` imports, relative imports resolved, anywhere in the file.

    ``from a import b`` gives both ``a`` and ``a.b`` (``b`` may be a module).
    """
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else ()
            module = ".".join([*base, *([node.module] if node.module else [])])
            yield module
            yield from (f"{module}.{a.name}" for a in node.names)


def _is_in(name: str, modules: set[str]) -> bool:
    return any(name == m or name.startswith(f"{m}.") for m in modules)


def test_imported_modules_resolves_relative_imports() -> None:
    assert set(imported_modules(ROOT / "app" / "services" / "features.py")) >= {
        "app.settings",
        "app.settings.Settings",
        "app.services.dictionaries",
        "oscl_core.extraction",
    }


def test_core_imports_only_the_numeric_stack() -> None:
    offenders = [
        f"{path.relative_to(ROOT)}: {name}"
        for path in sorted((ROOT / "oscl_core").rglob("*.py"))
        for name in imported_modules(path)
        if name.split(".")[0] in CORE_FORBIDDEN
    ]
    assert offenders == []


def test_store_and_services_do_not_import_the_layers_above() -> None:
    offenders = [
        f"{path.relative_to(ROOT)}: {name}"
        for folder, forbidden in APP_FORBIDDEN.items()
        for path in sorted((ROOT / folder).rglob("*.py"))
        for name in imported_modules(path)
        if _is_in(name, forbidden)
    ]
    assert offenders == []
