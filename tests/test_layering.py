"""oscl_core never imports the web stack, a database, the app package or the environment."""

from __future__ import annotations

import ast
from pathlib import Path

FORBIDDEN = {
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
CORE = Path(__file__).resolve().parents[1] / "oscl_core"


def test_core_imports_only_the_numeric_stack() -> None:
    offenders = []
    for path in CORE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] in FORBIDDEN]
    assert offenders == []
