"""The HMP dictionaries features are computed with: a given file, or the default set.

The default set (:func:`oscl_core.dictionaries.default_dictionaries`, learned from
seeded synthetic scenes in about 30 s) is learned once into ``Settings.cache_dir``
and loaded from there afterwards, by ``oscl serve``'s feature workers and by the
research commands alike.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path

from oscl_core.dictionaries import default_dictionaries
from oscl_core.hmp import HMPDictionaries

__all__ = ["default_dictionaries_path", "load_dictionaries"]

#: The cached default set's file name; a new version of the set gets a new name.
DEFAULT_FILE = "hmp-default-v1.npz"


def default_dictionaries_path(cache_dir: Path) -> Path:
    """Where the default set is cached in ``cache_dir`` (learned there or not)."""
    return cache_dir / DEFAULT_FILE


def load_dictionaries(
    path: str | Path | None,
    cache_dir: Path,
    *,
    progress: Callable[[str], None] | None = None,
) -> HMPDictionaries:
    """The dictionaries at ``path``, or the default set (learned into ``cache_dir`` if missing).

    ``progress`` gets a line of text per learning step (nothing when the set is
    loaded). The cached file appears whole or not at all: it is written under a
    temporary name and renamed, so concurrent first uses each learn the set and the
    last rename wins, with identical (seeded) contents.
    """
    if path:
        return HMPDictionaries.load(path)
    cached = default_dictionaries_path(cache_dir)
    if cached.exists():
        return HMPDictionaries.load(cached)

    def step(message: str) -> None:
        if progress is not None:
            progress(f"  {message}")

    if progress is not None:
        progress(f"learning the default HMP dictionaries once (cached in {cached}) …")
    d = default_dictionaries(progress=step if progress is not None else None)
    cached.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(
        dir=cached.parent, prefix=f"{cached.stem}.", suffix=".tmp.npz", delete=False
    ) as fh:
        tmp = Path(fh.name)
    try:
        d.save(tmp)
        tmp.replace(cached)
    finally:
        tmp.unlink(missing_ok=True)
    return d
