"""HMP stages on small arrays with hand-checkable answers."""

from __future__ import annotations

import numpy as np
import pytest

from oscl_core.exceptions import DimensionMismatchError, MalformedFileError
from oscl_core.features.hmp import (
    ChannelDictionary,
    HMPConfig,
    HMPDictionaries,
    channel_feature,
    encode,
    layer1_patches,
    layer1_pooled,
    layer2_patches,
    max_pool,
    pyramid_pool,
)


def unit_columns(rng: np.random.Generator, m: int, k: int) -> np.ndarray:
    D = rng.normal(size=(m, k))
    return D / np.linalg.norm(D, axis=0)


def test_layer1_patches_are_column_major_and_dc_free() -> None:
    img = np.arange(36, dtype=float).reshape(6, 6)  # value = 6·row + col
    P, rows, cols = layer1_patches(img, 5)
    assert (rows, cols, P.shape) == (2, 2, (4, 25))
    # positions column-major: index 1 is (row 1, col 0), index 2 is (row 0, col 1)
    raw = img[1:6, 0:5].T.ravel()  # pixels column-major inside the patch
    np.testing.assert_allclose(P[1], raw - raw.mean())
    np.testing.assert_allclose(P.mean(axis=1), 0.0, atol=1e-12)
    assert P[0, 1] - P[0, 0] == pytest.approx(6.0)  # next pixel down the first column


def test_multichannel_patch_is_channel_major() -> None:
    img = np.zeros((5, 5, 3))
    img[..., 1] = 1.0  # only the green channel is lit
    P, _, _ = layer1_patches(img, 5)
    expected = np.r_[np.zeros(25), np.ones(25), np.zeros(25)]
    np.testing.assert_allclose(P[0], expected - expected.mean())


def test_max_pool_drops_remainders() -> None:
    codes = np.arange(9 * 10, dtype=float).reshape(9, 10, 1)
    pooled = max_pool(codes, 4)
    assert pooled.shape == (2, 2, 1)
    assert pooled[:, :, 0].tolist() == [[33.0, 37.0], [73.0, 77.0]]
    with pytest.raises(DimensionMismatchError):
        max_pool(np.zeros((3, 8, 2)), 4)


def test_layer2_patches_are_atom_major_and_contrast_normalised() -> None:
    pooled = np.zeros((4, 4, 2))
    pooled[1, 0, 1] = 3.0  # atom 1 at (row 1, col 0): position 1 column-major
    pooled[0, 1, 0] = 4.0  # atom 0 at (row 0, col 1): position 4
    P, rows, cols = layer2_patches(pooled, 4, 0.1)
    assert (rows, cols, P.shape) == (1, 1, (1, 32))
    expected = np.zeros(32)
    expected[0 * 16 + 4] = 4.0 / 5.0
    expected[1 * 16 + 1] = 3.0 / 5.0
    np.testing.assert_allclose(P[0], expected)
    tiny = np.full((4, 4, 1), 0.001)
    P2, _, _ = layer2_patches(tiny, 4, 0.1)
    np.testing.assert_allclose(P2[0], 0.001 / 0.1)  # ‖x‖ = 0.004 < 0.1: divided by the floor


def test_pyramid_cells_follow_the_cpp_mapping() -> None:
    codes = np.zeros((6, 6, 1))
    codes[0, 0] = 1.0
    codes[5, 2] = 2.0  # level 3: cell (2, 1); level 2: cell (1, 0)
    cells = pyramid_pool(codes, (3, 2, 1))[:, 0]
    assert cells.shape == (14,)
    assert cells[0] == 1.0 and cells[3 * 2 + 1] == 2.0  # noqa: PT018
    assert cells[9] == 1.0 and cells[9 + 2 * 1 + 0] == 2.0  # noqa: PT018
    assert cells[13] == 2.0
    assert cells[[1, 2, 3, 4, 5, 6, 8, 10, 12]].sum() == 0.0
    # R = 8 at p = 3: rows 0–1 → 0, 2–4 → 1, 5–7 → 2 (⌈(r+1)/(8/3)⌉ − 1)
    tall = np.zeros((8, 3, 1))
    tall[1, 0] = 5.0
    tall[2, 0] = 7.0
    tall[5, 0] = 9.0
    level3 = pyramid_pool(tall, (3,))[:, 0]
    assert level3.tolist() == [5.0, 0, 0, 7.0, 0, 0, 9.0, 0, 0]


def test_channel_feature_is_a_unit_vector_of_14_cells() -> None:
    rng = np.random.default_rng(0)
    d = ChannelDictionary(unit_columns(rng, 25, 12), unit_columns(rng, 16 * 12, 20))
    f = channel_feature(rng.random((40, 44)), d)
    assert f.shape == (14 * 20,)
    assert np.linalg.norm(f) == pytest.approx(1.0)
    assert (f >= 0).all()


def _dense_pipeline(image: np.ndarray, d: ChannelDictionary, dtype: type) -> np.ndarray:
    """channel_feature spelled out with dense code maps and the reference poolings."""
    first, second = d.first.astype(dtype), d.second.astype(dtype)
    P, rows, cols = layer1_patches(image, 5, dtype)
    codes = encode(P, first, first.T @ first, 5)
    pooled = max_pool(codes.reshape(cols, rows, -1).transpose(1, 0, 2), 4)
    P2, rows2, cols2 = layer2_patches(pooled.astype(dtype), 4, 0.1)
    codes2 = encode(P2, second, second.T @ second, 10)
    f = pyramid_pool(codes2.reshape(cols2, rows2, -1).transpose(1, 0, 2)).ravel()
    return f / np.linalg.norm(f)


@pytest.mark.parametrize("shape", [(40, 44), (47, 53, 3), (21, 22)])
def test_fused_pooling_equals_dense_codes_then_pooling(shape: tuple[int, ...]) -> None:
    # Sides that are not multiples of 4, pyramid cells of unequal size, and (21, 22):
    # a 1 × 1 layer-2 map, where most pyramid cells stay empty.
    rng = np.random.default_rng(3)
    c = shape[2] if len(shape) == 3 else 1
    d = ChannelDictionary(unit_columns(rng, 25 * c, 12), unit_columns(rng, 16 * 12, 20))
    image = rng.random(shape)
    P, rows, cols = layer1_patches(image, 5, np.float32)
    dense = encode(P, d.first32, d.gram1, 5).reshape(cols, rows, -1).transpose(1, 0, 2)
    np.testing.assert_array_equal(layer1_pooled(image, d.first, d.gram1), max_pool(dense, 4))
    np.testing.assert_allclose(
        channel_feature(image, d), _dense_pipeline(image, d, np.float32), rtol=0, atol=1e-7
    )


def test_float32_extraction_is_the_float64_feature() -> None:
    rng = np.random.default_rng(4)
    d = ChannelDictionary(unit_columns(rng, 75, 150), unit_columns(rng, 16 * 150, 300))
    image = rng.random((60, 64, 3))
    ours = channel_feature(image, d)
    ref = _dense_pipeline(image, d, np.float64)
    # Only near-ties between atoms may be decided differently.
    assert float(ours @ ref) > 0.9999
    np.testing.assert_allclose(ours, ref, rtol=0, atol=2e-3)


def test_dictionaries_round_trip_and_bad_files_are_named(tmp_path) -> None:
    rng = np.random.default_rng(1)
    channels = {
        "depth": ChannelDictionary(unit_columns(rng, 25, 6), unit_columns(rng, 96, 8)),
        "normal": ChannelDictionary(unit_columns(rng, 75, 6), unit_columns(rng, 96, 8)),
    }
    path = tmp_path / "d.npz"
    HMPDictionaries(channels, {"source": "test"}).save(path)
    loaded = HMPDictionaries.load(path)
    assert loaded.lidar_only
    assert loaded.meta == {"source": "test"}
    np.testing.assert_allclose(loaded["normal"].second, channels["normal"].second, atol=1e-7)
    np.savez(tmp_path / "bad.npz", depth_first=np.zeros((24, 6)), depth_second=np.zeros((96, 8)))
    with pytest.raises(MalformedFileError, match=r"bad\.npz: depth_first must have 25 rows"):
        HMPDictionaries.load(tmp_path / "bad.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(MalformedFileError, match=r"junk\.npz"):
        HMPDictionaries.load(tmp_path / "junk.npz")
    assert HMPConfig().n_cells == 14
