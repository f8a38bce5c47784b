"""The dictionaries the service and the command line compute features with."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.services import dictionaries as service
from app.services.dictionaries import default_dictionaries_path, load_dictionaries
from oscl_core.hmp import HMPDictionaries

from ..core.test_features import random_dictionaries

SMALL = {"depth": (4, 6), "normal": (4, 6)}


@pytest.fixture
def learned(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Stand in a small set for the 30-second default one; count how often it is learned."""
    calls: list[int] = []

    def learn(progress: Any = None) -> HMPDictionaries:
        calls.append(1)
        if progress:
            progress("K-SVD layer 1")
        return random_dictionaries(SMALL, seed=len(calls))

    monkeypatch.setattr(service, "default_dictionaries", learn)
    return calls


def test_the_default_set_is_learned_once_into_the_cache(tmp_path: Path, learned: list[int]) -> None:
    cache = tmp_path / "cache" / "oscl"
    said: list[str] = []
    first = load_dictionaries(None, cache, progress=said.append)
    assert learned == [1]
    assert said == [
        f"learning the default HMP dictionaries once (cached in {cache / 'hmp-default-v1.npz'}) …",
        "  K-SVD layer 1",
    ]
    assert sorted(p.name for p in cache.iterdir()) == ["hmp-default-v1.npz"]  # no temporary
    assert default_dictionaries_path(cache) == cache / "hmp-default-v1.npz"
    said.clear()
    again = load_dictionaries(None, cache, progress=said.append)
    assert learned == [1]
    assert said == []
    np.testing.assert_array_equal(again["depth"].first, first["depth"].first.astype(np.float32))


def test_a_given_file_is_loaded_and_nothing_is_learned(tmp_path: Path, learned: list[int]) -> None:
    mine = tmp_path / "mine.npz"
    random_dictionaries(SMALL, seed=9).save(mine)
    for path in (mine, str(mine)):
        d = load_dictionaries(path, tmp_path / "cache")
        assert set(d.channels) == {"depth", "normal"}
    assert learned == []
    assert not (tmp_path / "cache").exists()
