"""The Washington RGB-D Object dataset: ``*_crop.png`` with its depth, mask and location."""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from .._validation import Param, validate_params
from ..exceptions import InvalidInputError, MalformedFileError
from ._base import BoolArray, PathLike, _read_bytes, _read_text

__all__ = ["RgbdCrop", "iter_rgbd_dataset", "read_rgbd_arrays", "read_rgbd_crop"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Signature (8) + IHDR length and type (8) + width, height, bit depth, colour type (10).
_PNG_HEADER_BYTES = 26
_PNG_GRAY = 0

_DEFAULT_MAX_PIXELS = 4_000_000
_DECODE_ERRORS = (OSError, SyntaxError, ValueError, EOFError, struct.error)


@dataclass(frozen=True, eq=False)
class RgbdCrop:
    """One object crop of the Washington RGB-D Object dataset.

    Attributes
    ----------
    rgb
        uint8 array of shape (H, W, 3).
    depth
        uint16 array of shape (H, W), millimetres; 0 where the sensor saw nothing.
    mask
        bool array of shape (H, W) (the object's pixels), or None without a mask.
    loc
        ``(row_offset, col_offset)`` of the crop's top-left pixel in the 640 × 480
        frame (0-based), or None. ``*_loc.txt`` holds "a,b" with **a the column (x)
        and b the row (y)**, 1-based (MATLAB): the dataset's own point cloud of
        apple_1_1_1 (``imX``, ``imY`` columns) back-projects exactly with offsets
        (b − 1, a − 1), and the other reading puts none of its points inside the
        crop. The authors' C++ read it the other way round (REFERENCE.md §5.4).
    label
        Class name (the category folder), or "".
    source
        The ``*_crop.png`` path, or ``"<bytes>"``.
    """

    rgb: NDArray[np.uint8]
    depth: NDArray[np.uint16]
    mask: BoolArray | None
    loc: tuple[int, int] | None
    label: str
    source: str


def _png_size(name: str, data: bytes, max_pixels: int) -> tuple[int, int, int, int]:
    """Width, height, bit depth and colour type from the IHDR chunk, before any decoding."""
    if len(data) < _PNG_HEADER_BYTES or not data.startswith(_PNG_SIGNATURE):
        raise MalformedFileError(f"{name}: not a PNG image")
    if data[12:16] != b"IHDR":
        raise MalformedFileError(f"{name}: PNG has no IHDR chunk first")
    width, height = struct.unpack(">II", data[16:24])
    bit_depth, colour_type = data[24], data[25]
    if width == 0 or height == 0:
        raise MalformedFileError(f"{name}: PNG of size {width} × {height}")
    # Checked on the header alone, so a small file claiming a huge canvas is
    # refused before Pillow allocates or inflates anything.
    if width * height > max_pixels:
        raise MalformedFileError(
            f"{name}: image of {width} × {height} = {width * height} pixels exceeds "
            f"max_pixels = {max_pixels}"
        )
    return width, height, bit_depth, colour_type


def _decode_png(name: str, data: bytes) -> Image.Image:
    try:
        im = Image.open(io.BytesIO(data), formats=["PNG"])
        im.load()
    except _DECODE_ERRORS as exc:
        raise MalformedFileError(f"{name}: undecodable PNG ({exc})") from exc
    return im


_RGB_MODES = {"RGB", "RGBA", "P", "PA", "L", "LA"}


def _decode_rgb(name: str, data: bytes, max_pixels: int) -> NDArray[np.uint8]:
    _, _, bit_depth, _ = _png_size(name, data, max_pixels)
    im = _decode_png(name, data)
    if im.mode not in _RGB_MODES or bit_depth == 16:
        raise MalformedFileError(
            f"{name}: colour image must be 8-bit RGB, RGBA, palette or grey, got mode "
            f"{im.mode} with {bit_depth}-bit samples"
        )
    return np.array(im.convert("RGB"), dtype=np.uint8)


def _decode_depth(name: str, data: bytes, max_pixels: int) -> NDArray[np.uint16]:
    _, _, bit_depth, colour_type = _png_size(name, data, max_pixels)
    # The header, not Pillow's mode name (I;16, I;16B or I by version), decides.
    if bit_depth != 16 or colour_type != _PNG_GRAY:
        raise MalformedFileError(
            f"{name}: depth image must be a 16-bit greyscale PNG (millimetres), got "
            f"{bit_depth}-bit samples of PNG colour type {colour_type}"
        )
    im = _decode_png(name, data)
    return np.array(im, dtype=np.uint16)


def _decode_mask(name: str, data: bytes, max_pixels: int) -> BoolArray:
    _png_size(name, data, max_pixels)
    im = _decode_png(name, data)
    if im.mode not in ("1", "L", "I", "I;16", "I;16B", "I;16L"):
        im = im.convert("L")
    mask: BoolArray = np.asarray(im) != 0
    return mask


def _assemble(
    names: tuple[str, str, str],
    rgb_data: bytes,
    depth_data: bytes,
    mask_data: bytes | None,
    max_pixels: int,
    loc: tuple[int, int] | None,
    label: str,
    source: str,
) -> RgbdCrop:
    validate_params({"max_pixels": Param(int, 1)}, {"max_pixels": max_pixels})
    rgb = _decode_rgb(names[0], rgb_data, max_pixels)
    depth = _decode_depth(names[1], depth_data, max_pixels)
    if rgb.shape[:2] != depth.shape:
        raise MalformedFileError(
            f"{names[0]} is {rgb.shape[1]} × {rgb.shape[0]} (W × H) but "
            f"{names[1]} is {depth.shape[1]} × {depth.shape[0]}"
        )
    mask = None
    if mask_data is not None:
        mask = _decode_mask(names[2], mask_data, max_pixels)
        if mask.shape != depth.shape:
            raise MalformedFileError(
                f"{names[2]} is {mask.shape[1]} × {mask.shape[0]} (W × H) but "
                f"{names[1]} is {depth.shape[1]} × {depth.shape[0]}"
            )
    return RgbdCrop(rgb, depth, mask, loc, label, source)


def _as_bytes(what: str, data: Any) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidInputError(f"{what} must be bytes, got {type(data).__name__}")
    return bytes(data)


def read_rgbd_arrays(
    rgb_png_bytes: bytes,
    depth_png_bytes: bytes,
    mask_png_bytes: bytes | None = None,
    *,
    max_pixels: int = _DEFAULT_MAX_PIXELS,
    loc: tuple[int, int] | None = None,
    label: str = "",
) -> RgbdCrop:
    """Decode an RGB-D crop from in-memory PNG files (e.g. base64-decoded uploads).

    Parameters
    ----------
    rgb_png_bytes
        An 8-bit PNG (RGB; RGBA, palette and grey are converted to RGB).
    depth_png_bytes
        A 16-bit greyscale PNG in millimetres.
    mask_png_bytes
        Optional PNG; its non-zero pixels are the object.
    max_pixels
        Largest accepted width × height of each image, checked on the PNG header
        before any pixel data is inflated.
    loc, label
        Stored as given.

    Returns
    -------
    RgbdCrop
        With ``source == "<bytes>"``.

    Raises
    ------
    MalformedFileError
        For data that is not a decodable PNG, an image above ``max_pixels``, a
        depth image that is not 16-bit greyscale, or images of different sizes.
    """
    return _assemble(
        ("rgb image (bytes)", "depth image (bytes)", "mask image (bytes)"),
        _as_bytes("rgb_png_bytes", rgb_png_bytes),
        _as_bytes("depth_png_bytes", depth_png_bytes),
        None if mask_png_bytes is None else _as_bytes("mask_png_bytes", mask_png_bytes),
        max_pixels,
        loc,
        label,
        "<bytes>",
    )


_CROP_SUFFIX = "_crop.png"


def _read_loc(path: Path) -> tuple[int, int]:
    text = _read_text(path).strip()
    parts = [s.strip() for s in text.replace(",", " ").split()]
    try:
        a, b = (int(s) for s in parts)
    except ValueError as exc:
        raise MalformedFileError(f"{path}: expected two integers 'a,b', got {text!r}") from exc
    if a < 1 or b < 1:
        raise MalformedFileError(f"{path}: crop offsets are 1-based, got {text!r}")
    return b - 1, a - 1  # "a,b" = 1-based column, row (see RgbdCrop.loc)


def read_rgbd_crop(
    crop_png: PathLike, label: str = "", *, max_pixels: int = _DEFAULT_MAX_PIXELS
) -> RgbdCrop:
    """Read a Washington RGB-D crop: ``<base>_crop.png`` and its siblings.

    ``<base>_depthcrop.png`` (16-bit, millimetres) is required;
    ``<base>_maskcrop.png`` and ``<base>_loc.txt`` are read when present.
    The checks are those of :func:`read_rgbd_arrays`.
    """
    p = Path(crop_png)
    if not p.name.endswith(_CROP_SUFFIX):
        raise MalformedFileError(f"{p}: an RGB-D crop file name ends in {_CROP_SUFFIX}")
    base = p.name[: -len(_CROP_SUFFIX)]
    depth_path = p.with_name(f"{base}_depthcrop.png")
    mask_path = p.with_name(f"{base}_maskcrop.png")
    loc_path = p.with_name(f"{base}_loc.txt")
    return _assemble(
        (str(p), str(depth_path), str(mask_path)),
        _read_bytes(p),
        _read_bytes(depth_path),
        _read_bytes(mask_path) if mask_path.exists() else None,
        max_pixels,
        _read_loc(loc_path) if loc_path.exists() else None,
        label,
        str(p),
    )


def _rgbd_walk(folder: Path, max_pixels: int) -> Iterator[RgbdCrop]:
    for class_dir in sorted(d for d in folder.iterdir() if d.is_dir()):
        for instance_dir in sorted(d for d in class_dir.iterdir() if d.is_dir()):
            for crop in sorted(instance_dir.glob(f"*{_CROP_SUFFIX}")):
                yield read_rgbd_crop(crop, label=class_dir.name, max_pixels=max_pixels)


def iter_rgbd_dataset(
    folder: PathLike, *, max_pixels: int = _DEFAULT_MAX_PIXELS
) -> Iterator[RgbdCrop]:
    """Stream every ``<class>/<instance>/*_crop.png`` under ``folder`` in sorted order.

    The label of a crop is its class folder's name. Crops are read one at a
    time as the iterator advances.
    """
    root = Path(folder)
    if not root.is_dir():
        raise MalformedFileError(f"{root}: no such folder")
    validate_params({"max_pixels": Param(int, 1)}, {"max_pixels": max_pixels})
    return _rgbd_walk(root, max_pixels)
