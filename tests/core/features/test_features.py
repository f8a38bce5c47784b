"""From crops to feature vectors: preprocessing rules and the assembled vectors."""

from __future__ import annotations

import numpy as np
import pytest

from oscl_core.exceptions import DimensionMismatchError, InvalidInputError, NonFiniteInputError
from oscl_core.features.dictionaries import (
    DEFAULT_SIZES,
    learn_hmp_dictionaries,
    synthetic_scenes,
)
from oscl_core.features.hmp import ChannelDictionary, HMPDictionaries
from oscl_core.features.pipeline import (
    MAX_ASPECT,
    FeatureExtractor,
    opencv_gray,
    prepare_lidar,
    prepare_rgbd,
)
from tests.conftest import SHARED

from ...conftest import need

DATA = SHARED / "data"
APPLE = DATA / "wrgbd_samples" / "oscl" / "app" / "hmp" / "apple_1_1_1_crop.png"
KITTI = DATA / "kitti_raw_2011_09_26_drive_0001"


def random_dictionaries(sizes: dict[str, tuple[int, int]], seed: int = 0) -> HMPDictionaries:
    rng = np.random.default_rng(seed)

    def unit(m: int, k: int) -> np.ndarray:
        D = rng.normal(size=(m, k))
        return D / np.linalg.norm(D, axis=0)

    depth = {"gray": 1, "rgb": 3, "depth": 1, "normal": 3}
    return HMPDictionaries(
        {
            c: ChannelDictionary(unit(25 * depth[c], k1), unit(16 * k1, k2))
            for c, (k1, k2) in sizes.items()
        }
    )


@pytest.fixture(scope="module")
def paper_sized() -> FeatureExtractor:
    return FeatureExtractor(random_dictionaries(DEFAULT_SIZES))


def test_opencv_gray_weights() -> None:
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]], dtype=np.uint8)
    assert opencv_gray(rgb).tolist() == [[76, 150, 29, 255]]


def test_opencv_gray_is_within_a_level_of_todays_opencv() -> None:
    # Ours is OpenCV 2.4's 14-bit conversion (the authors'); OpenCV ≥ 4 rounds
    # with 15-bit weights, one grey level apart in a few pixels.
    cv2 = pytest.importorskip("cv2", reason="opencv-python-headless (a dev dependency) is absent")
    rgb = np.random.default_rng(5).integers(0, 256, size=(64, 80, 3), dtype=np.uint8)
    diff = opencv_gray(rgb).astype(int) - cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    assert np.abs(diff).max() == 1
    assert 0 < np.count_nonzero(diff) < 0.01 * diff.size


def test_rgbd_preprocessing_rules() -> None:
    rgb = np.full((60, 60, 3), 120, dtype=np.uint8)
    rgb[:10] = 0  # black off the object: gray 0 → RGB 0.5
    depth = np.full((60, 60), 800, dtype=np.uint16)
    depth[:, :5] = 0  # missing → 400 mm
    depth[:, -5:] = 3000  # far → clipped at 1200 mm
    images = prepare_rgbd(rgb, depth, (100, 200))
    assert images["rgb"][0, 0].tolist() == [0.5, 0.5, 0.5]
    assert images["gray"][0, 0] == 0.0
    assert images["depth"][30, 0] == pytest.approx(400 / 1200)
    assert images["depth"][30, -1] == pytest.approx(1.0)
    assert images["depth"][30, 30] == pytest.approx(800 / 1200)
    normals = images["normal"][20:40, 20:40].reshape(-1, 3)
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-3)  # a fronto-parallel plane


def test_rgbd_input_errors() -> None:
    rgb = np.zeros((20, 20, 3), np.uint8)
    with pytest.raises(DimensionMismatchError, match="differ in size"):
        prepare_rgbd(rgb, np.zeros((20, 21), np.uint16))
    with pytest.raises(DimensionMismatchError):
        prepare_rgbd(np.zeros((20, 20), np.uint8), np.zeros((20, 20), np.uint16))
    with pytest.raises(DimensionMismatchError):
        prepare_lidar(np.zeros((5, 2)))
    with pytest.raises(NonFiniteInputError):
        prepare_lidar(np.array([[1.0, 2.0, np.nan]]))
    lidar_only = FeatureExtractor(random_dictionaries({"depth": (8, 16), "normal": (8, 16)}))
    with pytest.raises(InvalidInputError, match="LiDAR only"):
        lidar_only.rgbd(rgb, np.zeros((20, 20), np.uint16))


def test_apple_quartet_gives_the_papers_42000_dim_unit_vector(paper_sized) -> None:
    from oscl_core.readers import read_rgbd_crop

    crop = read_rgbd_crop(need(APPLE))
    f = paper_sized.rgbd(crop.rgb, crop.depth, crop.loc)
    assert f.shape == (42_000,) and f.dtype == np.float32  # noqa: PT018
    assert np.linalg.norm(f) == pytest.approx(1.0, abs=1e-5)
    blocks = np.split(f, [7000, 21000, 28000])  # depth | normals | gray | RGB
    np.testing.assert_allclose([np.linalg.norm(b) for b in blocks], 0.5, atol=1e-5)
    assert paper_sized.rgbd_dim == 42_000 and paper_sized.lidar_dim == 21_000  # noqa: PT018


def test_kitti_crop_gives_a_depth_only_feature(paper_sized) -> None:
    from oscl_core.readers import iter_kitti_crops

    crop = next(iter_kitti_crops(need(KITTI)))
    f = paper_sized.lidar(crop.points)
    assert f.shape == (21_000,)
    assert np.linalg.norm(f) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(
        [np.linalg.norm(f[:7000]), np.linalg.norm(f[7000:])], 1 / np.sqrt(2), atol=1e-5
    )
    images = prepare_lidar(crop.points)
    assert min(images["depth"].shape) >= 50  # resized up to the HMP minimum
    assert images["depth"].min() >= 0.0 and images["depth"].max() <= 1.0  # noqa: PT018


def test_learned_dictionaries_are_unit_norm_zero_mean_and_seeded() -> None:
    scenes = synthetic_scenes(6, size=40, seed=3)
    assert all(
        np.array_equal(a[0], b[0])
        for a, b in zip(scenes, synthetic_scenes(6, size=40, seed=3), strict=True)
    )
    images = [prepare_rgbd(rgb, depth, (0, 0)) for rgb, depth in scenes]

    def passes():
        return iter(images)

    sizes = {"depth": (8, 12), "normal": (10, 16)}
    a = learn_hmp_dictionaries(passes, sizes, patches_per_image=40, n_iter=2, seed=1)
    b = learn_hmp_dictionaries(passes, sizes, patches_per_image=40, n_iter=2, seed=1)
    assert set(a.channels) == {"depth", "normal"} and a.lidar_only  # noqa: PT018
    for c, (k1, k2) in sizes.items():
        d = a[c]
        assert d.first.shape[1] == k1 and d.second.shape == (16 * k1, k2)  # noqa: PT018
        np.testing.assert_allclose(np.linalg.norm(d.first, axis=0), 1.0, atol=1e-9)
        np.testing.assert_allclose(d.first.mean(axis=0), 0.0, atol=1e-9)  # DC-free atoms
        np.testing.assert_allclose(np.linalg.norm(d.second, axis=0), 1.0, atol=1e-9)
        np.testing.assert_array_equal(d.second, b[c].second)
    with pytest.raises(InvalidInputError):
        learn_hmp_dictionaries(lambda: iter([]), sizes)


def test_a_thin_range_image_is_padded_not_blown_up() -> None:
    # Four points on a ring at one height: an 1800 × 3 px range image, which the HMP size
    # rule alone would scale to 30,000 × 50 px. Padding bounds the aspect ratio first.
    th = np.linspace(0, 2 * np.pi, 4, endpoint=False)
    pts = np.c_[10 * np.cos(th), 10 * np.sin(th), np.zeros(4)]
    images = prepare_lidar(pts)
    h, w = images["depth"].shape
    assert min(h, w) == 50
    assert max(h, w) <= 50 * (MAX_ASPECT + 1)  # rounding of the two resize steps
    assert images["normal"].shape[:2] == (h, w)
