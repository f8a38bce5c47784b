from __future__ import annotations

import math

import numpy as np
import pytest

from oscl_core.exceptions import (
    DimensionMismatchError,
    InvalidInputError,
    InvalidParameterError,
    NonFiniteInputError,
)
from oscl_core.features import geometry
from oscl_core.features.geometry import (
    KINECT,
    Intrinsics,
    RangeImage,
    cubic_weights,
    depth_normals,
    depth_to_points,
    hmp_size,
    range_image,
    range_normals,
    resize_for_hmp,
)

from ...conftest import SHARED, need

DATA = SHARED / "data"
APPLE = DATA / "wrgbd_samples"
KITTI_CROPS = DATA / "kitti_raw_2011_09_26_drive_0001" / "derived_object_crops"


# --------------------------------------------------------------------------- helpers


def ray_grid(shape: tuple[int, int], offset: tuple[float, float]) -> np.ndarray:
    """Viewing ray (X/Z, Y/Z, 1) of every crop pixel under the Kinect intrinsics."""
    H, W = shape
    r, c = np.mgrid[0:H, 0:W].astype(float)
    x = (c + offset[1] - KINECT.cx) / KINECT.fx
    y = (r + offset[0] - KINECT.cy) / KINECT.fy
    return np.stack([x, y, np.ones((H, W))], axis=-1)


def plane_depth(
    shape: tuple[int, int], offset: tuple[float, float], normal: np.ndarray, dist: float
) -> np.ndarray:
    """Depth (mm) of the plane n·p = dist, exact in float64."""
    depth: np.ndarray = 1000.0 * dist / (ray_grid(shape, offset) @ normal)
    return depth


def spherical(azimuth_deg: float, elevation_deg: float, rng: float) -> np.ndarray:
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return rng * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def reference_normals(
    P: np.ndarray, depth: np.ndarray, valid: np.ndarray, radius: int, rel: float, min_count: int
) -> np.ndarray:
    """REFERENCE §5.4 pixel by pixel with numpy.linalg.eigh, smallest eigenvector, n·p ≤ 0."""
    H, W = depth.shape
    out = np.zeros((H, W, 3))
    for i in range(H):
        for j in range(W):
            p = P[i, j]
            if not valid[i, j] or np.linalg.norm(p) == 0:
                continue
            sl = (
                slice(max(i - radius, 0), i + radius + 1),
                slice(max(j - radius, 0), j + radius + 1),
            )
            keep = valid[sl] & (np.abs(depth[sl] - depth[i, j]) < rel * np.linalg.norm(p))
            if keep.sum() < min_count:
                continue
            X = P[sl][keep] - P[sl][keep].mean(0)
            w, v = np.linalg.eigh(X.T @ X)
            if w[1] <= 1e-10 * w[2]:
                continue
            n = v[:, 0]
            out[i, j] = -n if n @ p > 0 else n
    return out


def assert_unit_or_zero_towards_sensor(normals: np.ndarray, points: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(normals, axis=-1)
    has: np.ndarray = norm > 0
    np.testing.assert_allclose(norm[has], 1.0, atol=1e-12)
    assert (np.einsum("...k,...k->...", normals, points)[has] <= 1e-12).all()
    return has


# --------------------------------------------------------------------------- 3×3 eigensolver


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    return Q * np.sign(np.diag(R))


@pytest.mark.parametrize(
    "spectrum",
    [
        (0.0, 0.0, 1.0),  # rank 1 (collinear points): 2-D null space
        (1.0, 1.0, 1.0),  # isotropic
        (2.0, 2.0, 5.0),
        (0.0, 3.0, 3.0),  # a plane's scatter with a round window
        (0.0, 0.0, 0.0),
        (1e-9, 1.0, 2.0),
        (-1.0, 0.5, 4.0),
        (3.0, 1.0, 2.0),
    ],
)
@pytest.mark.parametrize("scale", [1e-8, 1.0, 1e8])
def test_smallest_eigenvector_matches_eigh_on_constructed_spectra(
    spectrum: tuple[float, float, float], scale: float, rng: np.random.Generator
) -> None:
    for _ in range(20):
        Q = random_rotation(rng)
        A = scale * (Q * np.array(spectrum)) @ Q.T
        A = (A + A.T) / 2
        check_eigenpair(A)
    check_eigenpair(scale * np.diag(spectrum))  # already diagonal: no rotation at all


def test_smallest_eigenvector_matches_eigh_on_random_matrices(rng: np.random.Generator) -> None:
    for _ in range(500):
        B = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-6, 6)
        check_eigenpair((B + B.T) / 2)
        check_eigenpair(B @ B.T)  # positive semi-definite, like a scatter matrix


def check_eigenpair(A: np.ndarray) -> None:
    lam, v = geometry._smallest_eigvec(A)
    w, U = np.linalg.eigh(A)
    size = max(np.abs(w).max(), 1e-300)
    assert abs(np.linalg.norm(v) - 1.0) < 1e-12
    assert abs(lam - w[0]) <= 1e-12 * size
    assert np.linalg.norm(A @ v - lam * v) <= 1e-12 * size
    if w[1] - w[0] > 1e-6 * size:  # simple eigenvalue: the vector itself, up to sign
        assert abs(abs(v @ U[:, 0]) - 1.0) < 1e-9


# --------------------------------------------------------------------------- depth → points


def test_depth_to_points_of_a_known_pixel() -> None:
    depth = np.zeros((2, 3), dtype=np.uint16)
    depth[1, 2] = 1500
    P = depth_to_points(depth, offset=(10, 20))
    expected = [(2 + 20 - 320) * 1500 / 570.3e3, (1 + 10 - 240) * 1500 / 570.3e3, 1.5]
    np.testing.assert_allclose(P[1, 2], expected, rtol=1e-14)
    assert P.shape == (2, 3, 3)
    assert P.dtype == np.float64
    assert not P[depth == 0].any()  # missing depth → the origin
    cam = Intrinsics(fx=500.0, fy=400.0, cx=1.0, cy=2.0)
    np.testing.assert_allclose(
        depth_to_points(depth, (0, 0), cam)[1, 2], [1.5 / 500, -1.5 / 400, 1.5], rtol=1e-14
    )


def test_depth_to_points_reproduces_the_datasets_own_point_cloud() -> None:
    from PIL import Image

    root = need(APPLE)
    depth = np.array(Image.open(root / "oscl/app/hmp/apple_1_1_1_depthcrop.png"))
    pcd = np.loadtxt(root / "ceteke_pointnet/apple_1_1_1.pcd")  # x y z rgb imX imY
    # _loc.txt says "276,212"; these offsets are what the dataset's cloud implies.
    row_off, col_off = 211, 275
    P = depth_to_points(depth, offset=(row_off, col_off))
    rows = pcd[:, 5].astype(int) - row_off
    cols = pcd[:, 4].astype(int) - col_off
    # The cloud also holds some 2 % of points where the PNG has no depth (filled holes).
    seen = depth[rows, cols] > 0
    assert seen.mean() > 0.97
    ours, theirs = P[rows[seen], cols[seen]], pcd[seen]
    # The dataset stores (X, Z, −Y): x right, y forward, z up.
    np.testing.assert_allclose(theirs[:, 0], ours[:, 0], atol=1e-5)
    np.testing.assert_allclose(theirs[:, 1], ours[:, 2], atol=1e-5)
    np.testing.assert_allclose(theirs[:, 2], -ours[:, 1], atol=1e-5)


@pytest.mark.parametrize(
    ("bad", "error"),
    [
        (np.zeros(5), DimensionMismatchError),
        (np.zeros((0, 4)), DimensionMismatchError),
        (np.array([[1.0, np.nan]]), NonFiniteInputError),
        (np.array([[1.0, -2.0]]), InvalidInputError),
        (np.array([["a"]]), InvalidInputError),
    ],
)
def test_bad_depth_images_are_refused(bad: np.ndarray, error: type[Exception]) -> None:
    with pytest.raises(error):
        depth_to_points(bad, (0, 0))
    with pytest.raises(error):
        depth_normals(bad, (0, 0))


def test_bad_offsets_intrinsics_and_parameters_are_refused() -> None:
    depth = np.ones((3, 3))
    with pytest.raises(InvalidInputError):
        depth_to_points(depth, (1.0,))  # type: ignore[arg-type]
    with pytest.raises(NonFiniteInputError):
        depth_to_points(depth, (np.nan, 0.0))
    with pytest.raises(InvalidParameterError):
        Intrinsics(fx=0.0, fy=1.0, cx=0.0, cy=0.0)
    for kw in ({"radius": 0}, {"rel_threshold": 0.0}, {"min_neighbours": 2}, {"radius": 1.5}):
        with pytest.raises(InvalidParameterError):
            depth_normals(depth, (0, 0), **kw)


# --------------------------------------------------------------------------- RGB-D normals


@pytest.mark.parametrize(
    "normal",
    [(0.0, 0.0, 1.0), (0.3, -0.2, 1.0), (-0.4, 0.1, 1.0), (0.0, 0.0, -1.0), (0.2, 0.35, -1.0)],
)
def test_normals_of_a_plane_are_the_plane_normal_towards_the_sensor(
    normal: tuple[float, float, float],
) -> None:
    n = np.array(normal) / np.linalg.norm(normal)
    offset = (150.0, 230.0)
    dist = 0.9 * np.sign(n[2])  # in front of the camera for either orientation of n
    depth = plane_depth((60, 70), offset, n, dist)
    assert (depth > 0).all()
    N = depth_normals(depth, offset)
    towards = -n if n[2] > 0 else n  # the camera looks along +Z at the plane
    assert (np.abs(N - towards) < 1e-6).all()  # every pixel has a normal, all equal


def test_background_beyond_the_depth_rule_does_not_bend_foreground_normals() -> None:
    offset = (200.0, 280.0)
    near = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    far = np.array([-0.3, 0.0, 1.0]) / np.linalg.norm([-0.3, 0.0, 1.0])
    depth = plane_depth((50, 50), offset, far, 1.6)
    depth[15:35, 15:35] = plane_depth((50, 50), offset, near, 0.8)[15:35, 15:35]
    N = depth_normals(depth, offset)
    np.testing.assert_allclose(N[15:35, 15:35], np.broadcast_to(-near, (20, 20, 3)), atol=1e-6)
    ring = np.ones((50, 50), bool)
    ring[10:40, 10:40] = False  # background farther than a window from the square
    np.testing.assert_allclose(N[ring], np.broadcast_to(-far, (ring.sum(), 3)), atol=1e-6)


def test_normals_of_a_sphere_are_radial_towards_the_camera() -> None:
    offset, shape = (190.0, 270.0), (100, 100)
    C, R = np.array([0.01, -0.005, 0.9]), 0.06  # 38 px in radius: inside the crop
    rays = ray_grid(shape, offset)
    # Nearer intersection of the ray t·d with the sphere |p − C| = R.
    a = np.einsum("ijk,ijk->ij", rays, rays)
    b = rays @ C
    disc = b**2 - a * (C @ C - R**2)
    t = np.where(disc > 0, (b - np.sqrt(np.clip(disc, 0, None))) / a, 0.0)
    depth = 1000.0 * t  # ray Z component is 1
    P = depth_to_points(depth, offset)
    N = depth_normals(depth, offset)
    has = assert_unit_or_zero_towards_sensor(N, P)
    radial = (P - C) / R
    cos = np.einsum("ijk,ijk->ij", N, radial)
    assert has[depth > 0].all()
    # Within ~37° of facing the camera the window's points sit nearly symmetric
    # around p; towards the silhouette the 1 % depth rule clips the window on one
    # side and the fitted plane tilts towards the neighbours' mean (a few degrees).
    facing = (depth > 0) & (-np.einsum("ijk,ijk->ij", radial, P) > 0.8 * np.linalg.norm(P, axis=-1))
    assert facing.sum() > 1500
    assert cos[facing].min() > math.cos(math.radians(1.0))
    assert cos[has].min() > math.cos(math.radians(10.0))


def test_compiled_normals_equal_a_pixel_by_pixel_numpy_reference(
    rng: np.random.Generator,
) -> None:
    offset = (100.0, 300.0)
    shape = (24, 30)
    depth = plane_depth(
        shape, offset, np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1]), 0.8
    )
    depth[:, 18:] = plane_depth(shape, offset, np.array([0.0, 0.0, 1.0]), 1.3)[:, 18:]
    depth += rng.normal(scale=1.5, size=shape)  # sensor noise, mm
    depth[rng.random(shape) < 0.15] = 0.0  # missing pixels
    depth[3, 3] = 400.0  # an isolated pixel: no consistent neighbours
    for radius, rel, min_count in [(5, 0.01, 4), (2, 0.005, 6), (3, 0.02, 3)]:
        N = depth_normals(depth, offset, radius=radius, rel_threshold=rel, min_neighbours=min_count)
        P = depth_to_points(depth, offset)
        ref = reference_normals(P, P[..., 2], depth > 0, radius, rel, min_count)
        assert ((N != 0).any(-1) == (ref != 0).any(-1)).all()
        np.testing.assert_allclose(N, ref, atol=1e-8)
        assert not N[3, 3].any()
        assert not N[depth == 0].any()


def test_normals_of_the_real_apple_crop_face_the_camera() -> None:
    from PIL import Image

    root = need(APPLE)
    depth = np.array(Image.open(root / "oscl/app/hmp/apple_1_1_1_depthcrop.png"))
    offset = (211, 275)
    N = depth_normals(depth, offset)
    P = depth_to_points(depth, offset)
    has = assert_unit_or_zero_towards_sensor(N, P)
    assert has.sum() > 0.95 * (depth > 0).sum()
    assert not has[depth == 0].any()
    ref = reference_normals(P, P[..., 2], depth > 0, 5, 0.01, 4)
    np.testing.assert_allclose(N[20:30], ref[20:30], atol=1e-8)  # a band, to keep it quick


# --------------------------------------------------------------------------- range images


def test_a_known_point_lands_in_its_pixel_and_the_closest_point_wins() -> None:
    A = spherical(10.1, 0.1, 10.0)  # centre of the 0.2° cell [10.0°, 10.2°) × [0.0°, 0.2°)
    B = spherical(9.1, -0.9, 12.0)  # five cells right of and below A
    closer = spherical(10.15, 0.05, 5.0)  # A's cell, nearer
    farther = spherical(10.05, 0.15, 7.0)
    for pts in ([A, B], [A, farther, closer, B], [closer, B, farther, A]):
        img = range_image(np.array(pts))
        assert img.depth.shape == (8, 8)
        assert img.points.shape == (8, 8, 3)
        winner = closer if len(pts) > 2 else A
        assert img.depth[1, 1] == pytest.approx(np.linalg.norm(winner))
        np.testing.assert_array_equal(img.points[1, 1], winner)
        np.testing.assert_array_equal(img.points[6, 6], B)
        assert img.valid.sum() == 2
        assert not img.depth[0].any()
        assert not img.depth[:, -1].any()
    assert math.degrees(img.azimuth0) == pytest.approx(10.4)
    assert math.degrees(img.elevation0) == pytest.approx(0.4)
    assert img.resolution == pytest.approx(math.radians(0.2))


def test_ties_in_range_keep_the_first_point() -> None:
    # Dyadic coordinates: both ranges are exactly sqrt(16 + 2^-14 + 2^-16), one pixel.
    p = np.array([4.0, 2.0**-8, 2.0**-7])
    q = np.array([4.0, 2.0**-7, 2.0**-8])
    assert np.linalg.norm(p) == np.linalg.norm(q)
    np.testing.assert_array_equal(range_image(np.array([p, q])).points[1, 1], p)
    np.testing.assert_array_equal(range_image(np.array([q, p])).points[1, 1], q)


def assert_pixels_hold_their_points(img: RangeImage, cloud: np.ndarray) -> None:
    """Every winner lies in its pixel's angular cell and is the closest input point there."""
    rows, cols = np.nonzero(img.valid)
    p = img.points[rows, cols]
    res = img.resolution
    az = np.arctan2(p[:, 1], p[:, 0])
    el = np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))
    # Column c covers (azimuth0 − (c+1)·res, azimuth0 − c·res], modulo 2π.
    into = np.mod(img.azimuth0 - az, 2 * np.pi) / res - cols
    assert ((into > -1e-9) & (into < 1 + 1e-9)).all()
    into = (img.elevation0 - el) / res - rows
    assert ((into > -1e-9) & (into < 1 + 1e-9)).all()
    np.testing.assert_allclose(img.depth[rows, cols], np.linalg.norm(p, axis=1))
    # The winner is one of the inputs, and no input in the same cell is closer.
    c_az = np.floor(np.mod(img.azimuth0 - np.arctan2(cloud[:, 1], cloud[:, 0]), 2 * np.pi) / res)
    c_el = np.floor((img.elevation0 - np.arcsin(cloud[:, 2] / np.linalg.norm(cloud, axis=1))) / res)
    rng = np.linalg.norm(cloud, axis=1)
    for r, c, d in zip(rows, cols, img.depth[rows, cols], strict=True):
        same = (c_az == c) & (c_el == r)
        assert same.any()
        assert d == pytest.approx(rng[same].min(), abs=1e-12)


def test_an_object_behind_the_sensor_stays_contiguous_across_180_degrees() -> None:
    # Off the cell edges (azimuth ±180°, elevation 0 are edges): no ties in floor().
    y, z = np.meshgrid(np.linspace(-0.3, 0.3, 61) + 1.7e-3, np.linspace(-0.2, 0.2, 41) + 1.3e-3)
    wall = np.stack([np.full(y.size, -10.0), y.ravel(), z.ravel()], axis=1)  # x = −10: behind
    img = range_image(wall, min_size=5)
    H, W = img.depth.shape
    assert W < 25
    assert H < 20
    occupied = img.valid[1:-1, 1:-1]
    assert occupied.any(0).all()
    assert occupied.any(1).all()
    assert_pixels_hold_their_points(img, wall)
    # Seen from the sensor facing −x, y < 0 is on the left: azimuth −179° = 181° > 179°.
    y_of = img.points[..., 1]
    cols = np.broadcast_to(np.arange(W), (H, W))
    assert cols[img.valid & (y_of < -0.1)].max() < cols[img.valid & (y_of > 0.1)].min()
    assert abs(abs(math.degrees(img.azimuth0)) - 180.0) < 3.0


def test_random_clouds_obey_the_pixel_and_z_buffer_invariants(rng: np.random.Generator) -> None:
    for centre in (0.0, 90.0, 179.5, -120.0):
        az = rng.uniform(centre - 4, centre + 4, 400)
        el = rng.uniform(-3, 2, 400)
        r = rng.uniform(5, 20, 400)
        cloud = np.array([spherical(a, e, d) for a, e, d in zip(az, el, r, strict=True)])
        img = range_image(cloud)
        assert img.depth.shape[1] < 8 / 0.2 + 4
        assert_pixels_hold_their_points(img, cloud)


def test_row_zero_is_the_top_and_column_zero_the_left() -> None:
    top_left = spherical(5.0 + 0.1, 3.0 + 0.1, 8.0)  # higher and to the left (y > 0)
    bottom_right = spherical(0.1, 0.1, 8.0)
    img = range_image(np.array([bottom_right, top_left]))
    r, c = np.nonzero(img.valid)
    by_y = {img.points[i, j, 1]: (int(i), int(j)) for i, j in zip(r, c, strict=True)}
    assert by_y[top_left[1]] == (1, 1)
    assert by_y[bottom_right[1]] == (16, 26)


@pytest.mark.parametrize(
    ("bad", "error"),
    [
        (np.zeros((0, 3)), DimensionMismatchError),
        (np.zeros((5, 4)), DimensionMismatchError),
        (np.zeros(3), DimensionMismatchError),
        (np.array([[1.0, 2.0, np.nan]]), NonFiniteInputError),
        (np.array([[1.0, np.inf, 0.0]]), NonFiniteInputError),
        (np.zeros((4, 3)), InvalidInputError),  # all at the origin: no direction
    ],
)
def test_bad_point_clouds_are_refused(bad: np.ndarray, error: type[Exception]) -> None:
    with pytest.raises(error):
        range_image(bad)


def test_small_images_are_refused_below_min_size_and_parameters_are_checked() -> None:
    pts = np.array([spherical(0.1, 0.1, 5.0), spherical(2.1, 0.1, 5.0)])  # 11 columns, 1 row
    assert range_image(pts, min_size=3).depth.shape == (3, 13)
    with pytest.raises(InvalidInputError, match="smaller"):
        range_image(pts, min_size=15)
    assert range_image(pts, border=0).depth.shape == (1, 11)
    for kw in ({"resolution_deg": 0.0}, {"min_size": 0}, {"border": -1}):
        with pytest.raises(InvalidParameterError):
            range_image(pts, **kw)


def velodyne_like(n: np.ndarray, d: float, az: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Ray-cast a scan pattern (azimuth steps × elevation rings, degrees) onto the plane n·p = d."""
    A, E = np.meshgrid(np.radians(az), np.radians(el))
    rays = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    hits: np.ndarray = rays * (d / (rays @ n))[:, None]
    return hits


@pytest.mark.parametrize("normal", [(1.0, 0.0, 0.0), (1.0, 0.4, -0.1), (-1.0, 0.2, 0.0)])
def test_range_normals_of_a_planar_wall(normal: tuple[float, float, float]) -> None:
    n = np.array(normal) / np.linalg.norm(normal)
    facing = 0.0 if n[0] > 0 else 180.0
    # HDL-64-like: 0.17° azimuth steps, 0.4° between rings.
    az = np.arange(facing - 8, facing + 8, 0.17)
    cloud = velodyne_like(n, 8.0 * np.sign(n[0]), az, np.arange(-6.0, 2.0, 0.4))
    img = range_image(cloud)
    N = range_normals(img)
    has = assert_unit_or_zero_towards_sensor(N, img.points)
    assert has.sum() > 0.9 * img.valid.sum()
    towards = n if n @ cloud[0] < 0 else -n
    assert (np.abs(N[has] - towards) < 1e-6).all()
    assert not N[~img.valid].any()


def test_range_normals_use_the_same_rule_as_the_reference(rng: np.random.Generator) -> None:
    cloud = velodyne_like(
        np.array([1.0, 0.3, 0.0]) / np.linalg.norm([1, 0.3, 0]),
        6.0,
        np.arange(-5, 5, 0.17),
        np.arange(-4.0, 2.0, 0.4),
    )
    cloud += rng.normal(scale=0.01, size=cloud.shape)
    img = range_image(cloud)
    for radius, rel, min_count in [(2, None, 3), (3, 0.01, 5)]:
        N = range_normals(img, radius=radius, rel_threshold=rel, min_neighbours=min_count)
        ref = reference_normals(
            img.points, img.depth, img.valid, radius, math.inf if rel is None else rel, min_count
        )
        np.testing.assert_allclose(N, ref, atol=1e-8)


def test_range_normals_refuse_an_inconsistent_image() -> None:
    img = RangeImage(np.ones((3, 3)), np.ones((3, 4, 3)), 0.0, 0.0, 0.01)
    with pytest.raises(DimensionMismatchError):
        range_normals(img)


def test_a_real_kitti_car() -> None:
    root = need(KITTI_CROPS)
    cloud = np.fromfile(root / "0000000012_00_Car.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    img = range_image(cloud, min_size=15)
    assert_pixels_hold_their_points(img, cloud.astype(np.float64))
    assert 0.3 * len(cloud) < img.valid.sum() <= len(cloud)
    N = range_normals(img)
    has = assert_unit_or_zero_towards_sensor(N, img.points)
    assert has.sum() > 0.8 * img.valid.sum()


# --------------------------------------------------------------------------- resizing


@pytest.mark.parametrize(
    ("shape", "expected"),
    [
        ((300, 100), (250, 83)),  # long side 300 → 250, 100·250/300 = 83.3
        ((30, 40), (50, 67)),  # short side 30 → 50, 40·50/30 = 66.7
        ((100, 100), (100, 100)),
        ((250, 50), (250, 50)),  # both limits inclusive
        ((600, 40), (735, 50)),  # 600×40 → 250×17 → 17 < 50: ×50/17 → 735×50
        ((40, 600), (50, 735)),
        ((1000, 4), (12500, 50)),  # → 250×1 (at least a pixel) → 12500×50
    ],
)
def test_the_hmp_size_rule(shape: tuple[int, int], expected: tuple[int, int]) -> None:
    assert hmp_size(*shape) == expected


@pytest.mark.parametrize(("shape", "expected"), [((300, 100), (250, 83)), ((30, 40), (50, 67))])
def test_resize_for_hmp_shapes_and_dtypes(
    shape: tuple[int, int], expected: tuple[int, int]
) -> None:
    rng = np.random.default_rng(0)
    gray = rng.random(shape)
    assert resize_for_hmp(gray).shape == expected
    color = rng.random((*shape, 3)).astype(np.float32)
    out = resize_for_hmp(color)
    assert out.shape == (*expected, 3)
    assert out.dtype == np.float32
    for ch in range(3):  # channels are resized independently
        np.testing.assert_allclose(out[..., ch], resize_for_hmp(color[..., ch]), rtol=1e-6)
    assert resize_for_hmp(np.zeros(shape, dtype=np.uint16)).dtype == np.float64


def test_resize_preserves_constants_and_returns_a_copy_when_no_resize_is_needed() -> None:
    flat = np.full((30, 40, 3), 0.25)
    np.testing.assert_allclose(resize_for_hmp(flat), 0.25, atol=1e-12)
    small = np.random.default_rng(1).random((60, 70))
    same = resize_for_hmp(small)
    assert same is not small
    assert not np.shares_memory(same, small)
    np.testing.assert_array_equal(same, small)


def test_cubic_weights_are_keys_kernel_with_clamped_borders() -> None:
    M = cubic_weights(4, 8)  # ×2: samples at −0.25, 0.25, 0.75, …, 3.25
    np.testing.assert_allclose(M.sum(axis=1), 1.0, atol=1e-15)
    # x = 1.25 → taps 0..3 at distances 1.25, 0.25, 0.75, 1.75; with a = −0.75,
    # W(d) = 1.25d³ − 2.25d² + 1 (d ≤ 1) and −0.75d³ + 3.75d² − 6d + 3 (1 < d < 2)
    keys = [-0.10546875, 0.87890625, 0.26171875, -0.03515625]
    np.testing.assert_allclose(M[3], keys)
    # x = −0.25 → taps −2..1 at distances 1.75, 0.75, 0.25, 1.25: the two outside
    # the image fall on pixel 0
    np.testing.assert_allclose(M[0], [keys[3] + keys[2] + keys[1], keys[0], 0.0, 0.0])
    # the resize commutes with mirroring the image
    M = cubic_weights(7, 12)
    np.testing.assert_allclose(M[::-1, ::-1], M, atol=1e-15)


@pytest.mark.parametrize(
    ("shape", "steps"),
    [
        ((300, 100), [(250, 83)]),
        ((30, 40, 3), [(50, 67)]),
        ((600, 40), [(250, 17), (735, 50)]),  # the C++ resizes twice
        ((1, 5), [(50, 250)]),
        ((400, 400, 3), [(250, 250)]),
    ],
)
def test_resize_is_opencvs_bicubic(shape: tuple[int, ...], steps: list[tuple[int, int]]) -> None:
    cv2 = pytest.importorskip("cv2", reason="opencv-python-headless (a dev dependency) is absent")
    img = np.random.default_rng(2).random(shape).astype(np.float32)
    expected = img
    for h, w in steps:
        expected = cv2.resize(expected, (w, h), interpolation=cv2.INTER_CUBIC)
        expected = expected.reshape(h, w, *shape[2:])
    out = resize_for_hmp(img)
    assert out.shape == expected.shape
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-6)


def test_bad_images_are_refused_by_resize() -> None:
    with pytest.raises(DimensionMismatchError):
        resize_for_hmp(np.zeros((4, 4, 3, 1)))
    with pytest.raises(DimensionMismatchError):
        resize_for_hmp(np.zeros((0, 4)))
    with pytest.raises(NonFiniteInputError):
        resize_for_hmp(np.array([[np.nan]]))
    with pytest.raises(InvalidParameterError):
        resize_for_hmp(np.zeros((4, 4)), min_side=0)
