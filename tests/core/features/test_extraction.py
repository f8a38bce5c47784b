"""Features of a dataset folder (``oscl_core.features.extraction``)."""

from __future__ import annotations

from pathlib import Path

import numba
import numpy as np
from PIL import Image
from threadpoolctl import threadpool_info, threadpool_limits

from oscl_core.features.dictionaries import synthetic_scenes
from oscl_core.features.extraction import compute_features, open_folder

from .test_features import random_dictionaries

SMALL = {"depth": (6, 10), "normal": (6, 10), "gray": (6, 10), "rgb": (6, 10)}


def _rgbd_tree(root: Path, n: int = 2) -> Path:
    """A Washington-style tree of ``n`` synthetic crops of one class and instance."""
    folder = root / "mug" / "mug_1"
    folder.mkdir(parents=True)
    for view, (rgb, depth) in enumerate(synthetic_scenes(n, size=40, seed=3), start=1):
        base = folder / f"mug_1_1_{view}"
        Image.fromarray(rgb).save(f"{base}_crop.png")
        Image.fromarray(depth.astype(np.uint16)).save(f"{base}_depthcrop.png")
        Path(f"{base}_loc.txt").write_text("300,200\n")
    return root


def _threads() -> tuple[int, list[int]]:
    """numba's threads and every BLAS pool's, as this thread sees them."""
    return numba.get_num_threads(), [p["num_threads"] for p in threadpool_info()]


def test_one_worker_runs_single_threaded_and_leaves_the_callers_threads(
    tmp_path: Path,
) -> None:
    folder = open_folder(_rgbd_tree(tmp_path / "rgbd"))
    dictionaries = random_dictionaries(SMALL)
    during: list[tuple[int, list[int]]] = []
    previous = numba.get_num_threads()
    # The caller's settings are more than one thread (where the machine allows it),
    # so that pinning them to one and leaving them there is seen.
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    try:
        with threadpool_limits(2):
            before = _threads()
            out = compute_features(
                folder,
                dictionaries,
                tmp_path / "f.npz",
                workers=1,
                progress=lambda _done: during.append(_threads()),
            )
            after = _threads()
    finally:
        numba.set_num_threads(previous)
    assert after == before
    # One worker is one single-threaded extractor, as each process of several is.
    assert during == [(1, [1] * len(before[1]))] * len(folder)
    with np.load(out) as z:
        assert z["X"].shape == (2, 14 * 4 * 10)
        np.testing.assert_allclose(np.linalg.norm(z["X"], axis=1), 1.0, atol=1e-5)
