"""The HMP dictionaries features are computed with: a given file, or the default set.

The default set is shipped with the package (``app/data/hmp-default.npz``, 3.5 MiB):
the K-SVD dictionaries of :func:`oscl_core.features.dictionaries.default_dictionaries`, learned
from seeded synthetic scenes and stored with 8-bit layer-2 atoms
(``HMPDictionaries.save(compact=True)``), so that nothing is learned at set-up or
first use. ``oscl learn-dictionaries --default-set --compact --out FILE`` makes it
again (README, "The default dictionaries"). Where the file is missing (a trimmed
copy of the package), the set is learned once into ``Settings.cache_dir`` instead,
taking minutes, and loaded from there afterwards, by ``oscl serve``'s feature
workers and by the research commands alike.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path

from oscl_core.features.dictionaries import default_dictionaries
from oscl_core.features.hmp import HMPDictionaries

__all__ = ["SHIPPED", "default_dictionaries_path", "load_dictionaries"]

#: The default set as shipped.
SHIPPED = Path(__file__).resolve().parents[1] / "data" / "hmp-default.npz"

#: The file name of the default set learned into a cache where none is shipped.
DEFAULT_FILE = "hmp-default-v1.npz"


def default_dictionaries_path(cache_dir: Path) -> Path:
    """The default set's file: the shipped one, else where it is learned in ``cache_dir``."""
    return SHIPPED if SHIPPED.is_file() else cache_dir / DEFAULT_FILE


def load_dictionaries(
    path: str | Path | None,
    cache_dir: Path,
    *,
    progress: Callable[[str], None] | None = None,
) -> HMPDictionaries:
    """The dictionaries at ``path``, or the default set (learned into ``cache_dir`` if
    neither shipped nor learned there yet).

    ``progress`` gets a line of text per learning step (nothing when the set is
    loaded). A learned file appears whole or not at all: it is written under a
    temporary name and renamed, so concurrent first uses each learn the set and the
    last rename wins, with identical (seeded) contents.
    """
    if path:
        return HMPDictionaries.load(path)
    default = default_dictionaries_path(cache_dir)
    if default.exists():
        return HMPDictionaries.load(default)

    def step(message: str) -> None:
        if progress is not None:
            progress(f"  {message}")

    if progress is not None:
        progress(f"learning the default HMP dictionaries once (cached in {default}) …")
    d = default_dictionaries(progress=step if progress is not None else None)
    default.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(
        dir=default.parent, prefix=f"{default.stem}.", suffix=".tmp.npz", delete=False
    ) as fh:
        tmp = Path(fh.name)
    try:
        d.save(tmp)
        tmp.replace(default)
    finally:
        tmp.unlink(missing_ok=True)
    return d
