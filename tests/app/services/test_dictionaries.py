"""The dictionaries the service and the command line compute features with."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.services import dictionaries as service
from app.services.dictionaries import default_dictionaries_path, load_dictionaries
from oscl_core.exceptions import MalformedFileError
from oscl_core.features.hmp import HMPDictionaries

from ...core.features.test_features import random_dictionaries

SMALL = {"depth": (4, 6), "normal": (4, 6)}


@pytest.fixture
def learned(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> list[int]:
    """No shipped set, and a small one learned in place of the minutes-long default one;
    count how often it is learned."""
    calls: list[int] = []
    monkeypatch.setattr(service, "SHIPPED", tmp_path / "not-shipped.npz")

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


def test_the_shipped_default_set_is_loaded_and_nothing_is_learned(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def learn(progress: Any = None) -> HMPDictionaries:
        raise AssertionError("the shipped set needs no learning")

    monkeypatch.setattr(service, "default_dictionaries", learn)
    assert service.SHIPPED.is_file(), "app/data/hmp-default.npz is part of the package"
    # A few MiB (README, "The default dictionaries"), with 8-bit layer-2 atoms.
    assert service.SHIPPED.stat().st_size < 4 * 2**20
    cache = tmp_path / "cache"
    assert default_dictionaries_path(cache) == service.SHIPPED
    said: list[str] = []
    d = load_dictionaries(None, cache, progress=said.append)
    assert said == []
    assert not cache.exists(), "nothing is written to the cache"
    assert {c: (d[c].n_first, d[c].n_second) for c in d.channels} == {
        "gray": (75, 500),
        "rgb": (150, 1000),
        "depth": (75, 500),
        "normal": (150, 1000),
    }
    assert d.meta["source"] == "synthetic scenes (default set)"
    with np.load(service.SHIPPED) as z:
        assert z["rgb_second"].dtype == np.int8
        assert z["rgb_first"].dtype == np.float32
    for c in d.channels:
        np.testing.assert_allclose(np.linalg.norm(d[c].second, axis=0), 1.0, atol=1e-12)


def test_a_compact_file_round_trips_within_8_bits(tmp_path: Path) -> None:
    d = random_dictionaries({"depth": (6, 20), "normal": (8, 30)}, seed=3)
    full, small = tmp_path / "full.npz", tmp_path / "small.npz"
    d.save(full)
    d.save(small, compact=True)
    a, b = HMPDictionaries.load(full), HMPDictionaries.load(small)
    for c in ("depth", "normal"):
        np.testing.assert_array_equal(a[c].first, b[c].first)  # layer 1 stays float32
        err = np.abs(a[c].second - b[c].second).max(axis=0)
        assert (err <= np.abs(a[c].second).max(axis=0) / 127).all()  # half a step, renormalised
        cos = np.einsum("ij,ij->j", a[c].second, b[c].second)
        assert cos.min() > 0.999
    with np.load(small) as z:
        assert z["normal_second"].dtype == np.int8
        assert z["normal_second_scale"].shape == (30,)


def test_a_compact_file_with_bad_scales_is_refused(tmp_path: Path) -> None:
    d = random_dictionaries({"depth": (6, 20), "normal": (8, 30)}, seed=3)
    d.save(tmp_path / "small.npz", compact=True)
    with np.load(tmp_path / "small.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["depth_second_scale"] = arrays["depth_second_scale"][:5]
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(MalformedFileError, match="depth_second_scale must hold one finite"):
        HMPDictionaries.load(tmp_path / "bad.npz")
