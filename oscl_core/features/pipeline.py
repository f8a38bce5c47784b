"""From what a robot sees to one HMP feature vector: RGB-D crops and LiDAR crops.

:class:`FeatureExtractor` holds a set of HMP dictionaries and turns

* an RGB-D crop (8-bit RGB, 16-bit depth in millimetres, the crop's offset in
  the 640 × 480 frame) into the paper's vector [depth | normals | gray | RGB]
  (42,000 dims with the default dictionary sizes), and
* a LiDAR crop (points in the sensor frame) into [depth | normals] (21,000 dims),
  through a spherical range image.

Preprocessing follows REFERENCE.md §5.3–5.5. RGB-D: gray is OpenCV's
BGR→GRAY of the 8-bit image, pixels whose gray value is 0 get RGB 0.5 (the
dataset's crops are black outside the object), normals come from the raw depth
before anything else, then depth is clipped at 1,200 mm, missing depth set to
400 mm and everything divided by 1,200; images are resized so the long side is
at most 250 and the short side at least 50 pixels.

LiDAR (a decision of ours; the authors fed raw ranges in metres to dictionaries
learned on Kinect depth, REFERENCE.md §9.20): the range image at 0.2° is
expressed relative to the object's nearest range, clipped at
``lidar_depth_span`` metres and scaled to [0, 1]; pixels no beam hit are filled
from their nearest hit within two pixels (the scanner's rows are sparser than
0.2°) and are background (1.0) farther away.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ..exceptions import (
    DimensionMismatchError,
    InvalidInputError,
    InvalidParameterError,
    NonFiniteInputError,
)
from . import geometry
from .hmp import HMPConfig, HMPDictionaries, StageTimes, channel_feature

__all__ = ["FeatureExtractor", "opencv_gray", "prepare_lidar", "prepare_rgbd"]

_DEPTH_CLIP_MM = 1200.0
_DEPTH_MISSING_MM = 400.0


def opencv_gray(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """OpenCV 2.4's RGB→GRAY on 8-bit data: Y = 0.299 R + 0.587 G + 0.114 B in 14-bit fixed point.

    That is the authors' OpenCV (2015). OpenCV ≥ 4 rounds with 15-bit weights and
    differs by one grey level in about 0.2 % of pixels.
    """
    r, g, b = (rgb[..., k].astype(np.int32) for k in range(3))
    y = (r * 4899 + g * 9617 + b * 1868 + (1 << 13)) >> 14
    return y.astype(np.uint8)


def _fill_nearest(values: NDArray[Any], valid: NDArray[np.bool_], reach: float) -> NDArray[Any]:
    """Copy into invalid pixels the value of the nearest valid pixel within ``reach``."""
    if valid.all() or not valid.any():
        return values
    dist, (ri, ci) = ndimage.distance_transform_edt(~valid, return_indices=True)
    out = values.copy()
    near = (~valid) & (dist <= reach)
    out[near] = values[ri[near], ci[near]]
    return out


def prepare_rgbd(
    rgb: NDArray[np.uint8],
    depth_mm: NDArray[np.uint16],
    loc: tuple[int, int] | None = None,
    config: HMPConfig | None = None,
) -> dict[str, NDArray[np.float64]]:
    """The four channel images of an RGB-D crop, resized, as HMP consumes them."""
    cfg = config or HMPConfig()
    rgb = np.asarray(rgb)
    depth_mm = np.asarray(depth_mm)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise DimensionMismatchError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth_mm.shape != rgb.shape[:2]:
        raise DimensionMismatchError(
            f"depth {depth_mm.shape} and rgb {rgb.shape[:2]} crops differ in size"
        )
    if min(rgb.shape[:2]) < 1:
        raise DimensionMismatchError("empty crop")
    gray8 = opencv_gray(rgb)
    colour = rgb.astype(np.float64) / 255.0
    colour[gray8 == 0] = 0.5  # the crops are black off the object
    gray = gray8.astype(np.float64) / 255.0
    offset = (0, 0) if loc is None else (int(loc[0]), int(loc[1]))
    normals = geometry.depth_normals(depth_mm.astype(np.float64), offset)
    depth = np.minimum(depth_mm.astype(np.float64), _DEPTH_CLIP_MM)
    depth[depth_mm == 0] = _DEPTH_MISSING_MM
    depth /= _DEPTH_CLIP_MM
    images = {"depth": depth, "normal": normals, "gray": gray, "rgb": colour}
    return {
        k: np.asarray(geometry.resize_for_hmp(v, cfg.max_side, cfg.min_side), dtype=np.float64)
        for k, v in images.items()
    }


MAX_ASPECT = 8


def _pad_aspect(image: NDArray[np.float64], fill: float) -> NDArray[np.float64]:
    """Pad the short side with background until the long side is ≤ MAX_ASPECT × the short.

    The HMP size rule scales a thin image up until its short side is 50 px, so a
    range image of 1800 × 3 px (a few points in a ring) would become 30,000 × 50 px
    and cost a worker seconds and a gigabyte. Real crops stay far below the bound
    (KITTI drive 0001: at most 4:1), where nothing changes.
    """
    H, W = image.shape[:2]
    if max(H, W) <= MAX_ASPECT * min(H, W):
        return image
    want = -(-max(H, W) // MAX_ASPECT)  # ceil
    pad_h, pad_w = max(want - H, 0), max(want - W, 0)
    pads = [(pad_h // 2, pad_h - pad_h // 2), (pad_w // 2, pad_w - pad_w // 2)]
    pads += [(0, 0)] * (image.ndim - 2)
    return np.pad(image, pads, constant_values=fill)


def prepare_lidar(
    points: NDArray[Any],
    config: HMPConfig | None = None,
    resolution_deg: float = 0.2,
    depth_span: float = 5.0,
) -> dict[str, NDArray[np.float64]]:
    """Depth and normal images of a LiDAR crop (sensor frame, N × 3 or N × 4)."""
    cfg = config or HMPConfig()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4) or pts.shape[0] == 0:
        raise DimensionMismatchError(f"points must be (N, 3) or (N, 4), N ≥ 1; got {pts.shape}")
    if not np.isfinite(pts).all():
        raise NonFiniteInputError("point cloud holds NaN or infinity")
    img = geometry.range_image(pts[:, :3], resolution_deg=resolution_deg)
    normals = geometry.range_normals(img)
    valid = img.depth > 0
    rel = np.clip((img.depth - img.depth[valid].min()) / depth_span, 0.0, 1.0)
    depth = _fill_nearest(np.where(valid, rel, 1.0), valid, 2.0)
    normals = _fill_nearest(normals, valid, 2.0)
    filled = _fill_nearest(valid.astype(np.float64), valid, 2.0) > 0
    depth[~filled] = 1.0
    depth = _pad_aspect(depth, 1.0)
    normals = _pad_aspect(normals, 0.0)
    # The bicubic upscaling overshoots next to the background step; keep depth in [0, 1].
    resized = np.clip(geometry.resize_for_hmp(depth, cfg.max_side, cfg.min_side), 0.0, 1.0)
    return {
        "depth": resized,
        "normal": geometry.resize_for_hmp(normals, cfg.max_side, cfg.min_side),
    }


class FeatureExtractor:
    """HMP features of RGB-D and LiDAR crops with one set of dictionaries.

    Parameters
    ----------
    dictionaries : the layer-1/layer-2 dictionaries per channel.
    config : pipeline constants (patch sizes, sparsities, resize limits).
    resolution_deg : angular resolution of the LiDAR range image (paper: 0.2°). On
        KITTI drive 0001, 0.1° (closer to the HDL-64E's ~0.09° horizontal spacing)
        raised the online nearest-neighbour accuracy from 0.91 to 0.96 with the same
        dictionaries, but dictionaries learned at 0.1° gave only 0.80: not settled.
    lidar_depth_span : metres of depth behind the nearest point mapped to [0, 1].
    """

    def __init__(
        self,
        dictionaries: HMPDictionaries,
        config: HMPConfig | None = None,
        resolution_deg: float = 0.2,
        lidar_depth_span: float = 5.0,
    ) -> None:
        if not resolution_deg > 0 or not lidar_depth_span > 0:
            raise InvalidParameterError("resolution_deg and lidar_depth_span must be positive")
        self.dictionaries = dictionaries
        self.config = config or HMPConfig()
        self.resolution_deg = resolution_deg
        self.lidar_depth_span = lidar_depth_span

    # ------------------------------------------------------------- dimensions
    def _dim(self, channels: tuple[str, ...]) -> int:
        return sum(self.config.n_cells * self.dictionaries[c].n_second for c in channels)

    @property
    def rgbd_dim(self) -> int:
        return self._dim(("depth", "normal", "gray", "rgb"))

    @property
    def lidar_dim(self) -> int:
        return self._dim(("depth", "normal"))

    # --------------------------------------------------------------- features
    def _assemble(
        self,
        images: dict[str, NDArray[np.float64]],
        order: tuple[str, ...],
        times: StageTimes | None,
    ) -> NDArray[np.float32]:
        blocks = [
            channel_feature(images[c], self.dictionaries[c], self.config, times) for c in order
        ]
        # Every block has unit norm; dividing by √(#blocks) gives each the same share
        # (1/2 for the 42,000-dim RGB-D vector, as the authors' √8 re-normalisation).
        out: NDArray[np.float32] = (np.concatenate(blocks) / np.sqrt(len(blocks))).astype(
            np.float32
        )
        return out

    def rgbd(
        self,
        rgb: NDArray[np.uint8],
        depth_mm: NDArray[np.uint16],
        loc: tuple[int, int] | None = None,
        times: StageTimes | None = None,
    ) -> NDArray[np.float32]:
        """The RGB-D feature [depth | normals | gray | RGB] (unit L2 norm, float32)."""
        if self.dictionaries.lidar_only:
            raise InvalidInputError("these dictionaries have no gray/RGB channels (LiDAR only)")
        images = prepare_rgbd(rgb, depth_mm, loc, self.config)
        return self._assemble(images, ("depth", "normal", "gray", "rgb"), times)

    def lidar(self, points: NDArray[Any], times: StageTimes | None = None) -> NDArray[np.float32]:
        """The depth-only feature [depth | normals] of a LiDAR crop (unit L2 norm, float32)."""
        images = prepare_lidar(points, self.config, self.resolution_deg, self.lidar_depth_span)
        return self._assemble(images, ("depth", "normal"), times)
