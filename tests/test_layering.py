"""Who may import whom: the layers of the two packages, checked on their source.

``oscl_core`` never imports the web stack, a database, the app package or the
environment; inside it data flows one way (readers and features, then clustering, then
labelling, then the session), and the session imports no thread, clock or file.

In ``app``, the store (``app.db``) and the services (``app.services``) sit below the
command line, the HTTP layer, the pages and the app factory, and never
import them (the store not the services either). The pages (``app.web``) read
through the store and the services, never through the API's route modules; the API
uses the web layer's pictures and timelines but not the pages, which sit beside it
under the app factory. Only the command line itself imports ``app.cli``, and only the
command line imports the app factory (``app.main``). Lazy imports inside functions
count, since they close an import loop just the same.

Each rule is also fed a synthetic module that breaks it, so a rule that can no
longer fail (a typo in a module name, a folder that moved) fails here instead.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest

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
# folder → the modules nothing under it may import.
APP_FORBIDDEN = {
    "app/services": ABOVE_THE_SERVICES,
    "app/db": ABOVE_THE_SERVICES | {"app.services"},
    "app/web": {"app.api.routes", "app.cli", "app.main"},
    "app/api": {"app.web.pages", "app.web.signin", "app.web.shell", "app.cli", "app.main"},
}
# module → the only folders of ``app`` whose files may import it.
ONLY_FROM = {
    "app.cli": {"app/cli"},
    "app.main": {"app/cli"},
}


def imported_modules(path: Path, source: str | None = None) -> Iterator[str]:
    """The absolute names ``path`` imports, relative imports resolved, anywhere in the file
    (``source``: its text, read from the file if not given).

    ``from a import b`` gives both ``a`` and ``a.b`` (``b`` may be a module).
    """
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]
    text = path.read_text() if source is None else source
    for node in ast.walk(ast.parse(text, filename=str(path))):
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
        "oscl_core.features.extraction",
    }


def test_core_imports_only_the_numeric_stack() -> None:
    offenders = [
        f"{path.relative_to(ROOT)}: {name}"
        for path in sorted((ROOT / "oscl_core").rglob("*.py"))
        for name in imported_modules(path)
        if name.split(".")[0] in CORE_FORBIDDEN
    ]
    assert offenders == []


# The session is what a service holds per stream, minus the plumbing: no threads, no
# processes, no event loop, no clock (``now`` is passed in), no files.
SESSION_FORBIDDEN = {"threading", "concurrent", "multiprocessing", "asyncio", "time", "pathlib"}
# Inside the core, data flows one way: readers and features make vectors, clusterers group
# them, learners label the groups, the session serves a learner, evaluation runs them all.
CORE_BELOW = {
    "oscl_core/readers": {
        "oscl_core.cluster",
        "oscl_core.labelling",
        "oscl_core.session",
        "oscl_core.evaluation",
    },
    "oscl_core/features": {
        "oscl_core.cluster",
        "oscl_core.labelling",
        "oscl_core.session",
        "oscl_core.evaluation",
    },
    "oscl_core/cluster": {
        "oscl_core.labelling",
        "oscl_core.session",
        "oscl_core.evaluation",
        "oscl_core.features",
        "oscl_core.readers",
    },
    "oscl_core/labelling": {
        "oscl_core.session",
        "oscl_core.evaluation",
        "oscl_core.features",
        "oscl_core.readers",
    },
    "oscl_core/session": {"oscl_core.evaluation", "oscl_core.features", "oscl_core.readers"},
}


def core_offences(files: Iterable[tuple[Path, str | None]]) -> list[str]:
    """``path: module`` for each import in ``files`` that the core's inner rules forbid."""
    offenders = []
    for path, source in files:
        rel = path.relative_to(ROOT).as_posix()
        for name in imported_modules(path, source):
            if rel.startswith("oscl_core/session/") and name.split(".")[0] in SESSION_FORBIDDEN:
                offenders.append(f"{rel}: {name}")
            for folder, above in CORE_BELOW.items():
                if rel.startswith(f"{folder}/") and _is_in(name, above):
                    offenders.append(f"{rel}: {name}")
    return sorted(set(offenders))


def test_the_core_subpackages_import_only_those_below() -> None:
    assert core_offences(_sources("oscl_core")) == []


@pytest.mark.parametrize(
    ("where", "source", "offence"),
    [
        ("oscl_core/session/x.py", "import threading", "threading"),
        ("oscl_core/session/x.py", "def f():\n    from time import monotonic", "time"),
        ("oscl_core/features/x.py", "from ..cluster.kernels import Cosine", "oscl_core.cluster"),
        ("oscl_core/cluster/x.py", "from ..labelling import active", "oscl_core.labelling"),
        ("oscl_core/labelling/x.py", "from ..session import StreamSession", "oscl_core.session"),
        (
            "oscl_core/readers/x.py",
            "from oscl_core.evaluation import metrics",
            "oscl_core.evaluation",
        ),
    ],
)
def test_each_core_rule_catches_a_module_that_breaks_it(
    where: str, source: str, offence: str
) -> None:
    found = core_offences([(ROOT / where, source)])
    assert found
    assert all(f.startswith(f"{where}: {offence}") for f in found), found


def _sources(folder: str) -> Iterator[tuple[Path, str | None]]:
    return ((path, None) for path in sorted((ROOT / folder).rglob("*.py")))


def forbidden_imports(files: Iterable[tuple[Path, str | None]]) -> list[str]:
    """``path: module`` for each import in ``files`` that a rule above forbids."""
    offenders = []
    for path, source in files:
        rel = path.relative_to(ROOT).as_posix()
        for name in imported_modules(path, source):
            for folder, forbidden in APP_FORBIDDEN.items():
                if rel.startswith(f"{folder}/") and _is_in(name, forbidden):
                    offenders.append(f"{rel}: {name}")
            for module, allowed in ONLY_FROM.items():
                inside = any(rel.startswith(f"{a}/") for a in allowed)
                if _is_in(name, {module}) and not inside:
                    offenders.append(f"{rel}: {name}")
    return sorted(set(offenders))


def test_the_app_layers_do_not_import_the_layers_above() -> None:
    assert forbidden_imports(_sources("app")) == []


@pytest.mark.parametrize(
    ("where", "source", "offence"),
    [
        ("app/db/x.py", "from ..services import writer", "app.services"),
        ("app/db/x.py", "def f():\n    from app.api import deps", "app.api"),
        ("app/services/x.py", "from ..cli import main", "app.cli"),
        ("app/services/x.py", "import app.web.pages", "app.web"),
        ("app/web/x.py", "from ..api.routes.objects import router", "app.api.routes"),
        ("app/web/x.py", "from ..api.routes import objects", "app.api.routes"),
        ("app/api/x.py", "from ..web.pages import router", "app.web.pages"),
        ("app/api/routes/x.py", "from ...web import pages", "app.web.pages"),
        ("app/transfer.py", "from app.cli.common import _service_settings", "app.cli"),
        ("app/push/x.py", "from ..main import create_app", "app.main"),
    ],
)
def test_each_rule_catches_a_module_that_breaks_it(where: str, source: str, offence: str) -> None:
    found = forbidden_imports([(ROOT / where, source)])
    assert found
    assert all(f.startswith(f"{where}: {offence}") for f in found), found


@pytest.mark.parametrize(
    ("where", "source"),
    [
        ("app/web/x.py", "from ..api.deps import get_services"),
        ("app/web/x.py", "from ..api.public import object_views"),
        ("app/api/x.py", "from ..web.pictures import Pictures"),
        ("app/cli/x.py", "from app.main import create_app"),
        ("app/cli/x.py", "from .common import _service_settings"),
        ("app/push/x.py", "from .cli import run_push"),  # app.push.cli, not app.cli
    ],
)
def test_what_the_rules_allow(where: str, source: str) -> None:
    assert forbidden_imports([(ROOT / where, source)]) == []
