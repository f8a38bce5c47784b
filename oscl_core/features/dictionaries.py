"""Learning HMP dictionaries with K-SVD, and the default set the service starts with.

Layer 1 is learned on DC-removed 5 × 5 patches sampled from the channel images;
layer 2 on contrast-normalised 4 × 4 patches of the max-pooled layer-1 codes
computed with the just-learned layer-1 dictionary (REFERENCE.md §5.2; the
authors' layer-2 dictionaries are lost, §9.17, so every set is learned anew).

:func:`default_dictionaries` learns a generic set from synthetic, seeded
scenes (smooth random surfaces seen by a Kinect-like camera, with coloured
shapes painted on them): no data set is needed, and the same seed gives the
same dictionaries. Dictionaries learned from a robot's own data (``oscl
learn-dictionaries``) are better for its objects.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import InvalidInputError
from .hmp import (
    ChannelDictionary,
    HMPConfig,
    HMPDictionaries,
    layer1_patches,
    layer1_pooled,
    layer2_patches,
)
from .ksvd import learn_dictionary

__all__ = ["DEFAULT_SIZES", "default_dictionaries", "learn_hmp_dictionaries", "synthetic_scenes"]

#: (layer-1 atoms, layer-2 atoms) per channel: the paper's sizes
DEFAULT_SIZES: dict[str, tuple[int, int]] = {
    "gray": (75, 500),
    "rgb": (150, 1000),
    "depth": (75, 500),
    "normal": (150, 1000),
}


def _sample_rows(P: NDArray[Any], k: int, rng: np.random.Generator) -> NDArray[Any]:
    if P.shape[0] <= k:
        return P
    return P[np.sort(rng.choice(P.shape[0], size=k, replace=False))]


def _informative(P: NDArray[np.float64], quantile: float = 0.1) -> NDArray[np.float64]:
    """Drop the flattest patches (near-constant after DC removal): they teach no atom."""
    energy = np.einsum("ij,ij->i", P, P)
    if energy.size < 10 or not energy.max() > 0:
        return P
    kept: NDArray[np.float64] = P[energy > max(np.quantile(energy, quantile), 1e-12)]
    return kept


def learn_hmp_dictionaries(
    images: Mapping[str, Iterable[NDArray[np.float64]]] | Callable[[], Iterable[dict[str, Any]]],
    sizes: Mapping[str, tuple[int, int]] | None = None,
    *,
    config: HMPConfig | None = None,
    patches_per_image: int = 200,
    layer2_per_image: int = 50,
    max_patches: int = 40_000,
    n_iter: int = 10,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> HMPDictionaries:
    """K-SVD dictionaries for each channel of ``images``.

    ``images`` is either a mapping channel → list of channel images, or a
    callable returning a fresh iterable of ``{channel: image}`` dicts (read twice:
    once per layer, so that a large folder is streamed instead of held).
    """
    cfg = config or HMPConfig()
    rng = np.random.default_rng(seed)
    chosen = dict(sizes or DEFAULT_SIZES)

    def passes() -> Iterable[dict[str, Any]]:
        if callable(images):
            return images()
        channels = list(images)
        lists = [list(images[c]) for c in channels]
        return (dict(zip(channels, row, strict=True)) for row in zip(*lists, strict=True))

    # Layer 1
    first_samples: dict[str, list[NDArray[np.float64]]] = {}
    for item in passes():
        for channel, img in item.items():
            if channel not in chosen:
                continue
            P, _, _ = layer1_patches(img, cfg.patch)
            first_samples.setdefault(channel, []).append(
                _sample_rows(_informative(P), patches_per_image, rng)
            )
    if not first_samples:
        raise InvalidInputError("no images to learn dictionaries from")
    first: dict[str, NDArray[np.float64]] = {}
    for channel, parts in first_samples.items():
        X = _sample_rows(np.concatenate(parts), max_patches, rng)
        if progress:
            progress(f"{channel}: layer 1, {X.shape[0]} patches → {chosen[channel][0]} atoms")
        first[channel] = learn_dictionary(
            X, chosen[channel][0], cfg.sparsity1, n_iter=n_iter, seed=seed, remove_dc=True
        )

    # Layer 2, on the pooled codes of the layer-1 dictionaries just learned
    grams = {c: D.T @ D for c, D in first.items()}
    second_samples: dict[str, list[NDArray[np.float64]]] = {}
    for item in passes():
        for channel, img in item.items():
            if channel not in first:
                continue
            # exactly the layer-1 coding of extraction, so that layer 2 learns
            # from the codes it will later see
            pooled = layer1_pooled(img, first[channel], grams[channel], cfg)
            if min(pooled.shape[:2]) < cfg.patch2:
                continue
            P2, _, _ = layer2_patches(pooled, cfg.patch2, cfg.contrast_floor)
            second_samples.setdefault(channel, []).append(_sample_rows(P2, layer2_per_image, rng))
    channels = {}
    for channel in first:
        X2 = _sample_rows(np.concatenate(second_samples[channel]), max_patches // 2, rng)
        if progress:
            progress(f"{channel}: layer 2, {X2.shape[0]} patches → {chosen[channel][1]} atoms")
        second = learn_dictionary(X2, chosen[channel][1], cfg.sparsity2, n_iter=n_iter, seed=seed)
        channels[channel] = ChannelDictionary(first[channel], second)
    return HMPDictionaries(channels, {"seed": str(seed), "n_iter": str(n_iter)})


def synthetic_scenes(
    n: int, size: int = 64, seed: int = 0
) -> list[tuple[NDArray[np.uint8], NDArray[np.uint16]]]:
    """``n`` seeded RGB-D crops: smooth random surfaces 0.5–1.1 m away, painted shapes."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    scenes = []
    for _ in range(n):
        depth = (
            800.0
            + 200.0 * rng.uniform(-1, 1) * (xx - 0.5)
            + 200.0 * rng.uniform(-1, 1) * (yy - 0.5)
        )
        for _ in range(rng.integers(1, 4)):  # bumps and dents
            cx, cy, r = rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(0.1, 0.35)
            depth -= rng.uniform(-150, 150) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / r**2)
        rgb = np.empty((size, size, 3))
        rgb[:] = rng.uniform(40, 215, size=3)
        for _ in range(rng.integers(2, 6)):  # rectangles and discs of other colours
            colour = rng.uniform(0, 255, size=3)
            cx, cy = rng.uniform(0, 1, size=2)
            if rng.random() < 0.5:
                w, h = rng.uniform(0.1, 0.5, size=2)
                m = (np.abs(xx - cx) < w / 2) & (np.abs(yy - cy) < h / 2)
            else:
                m = (xx - cx) ** 2 + (yy - cy) ** 2 < rng.uniform(0.01, 0.08)
            rgb[m] = colour
            depth[m] -= rng.uniform(0, 60)
        rgb += rng.normal(0, 4, size=rgb.shape)
        edge = rng.integers(0, size // 6)  # missing depth along one border, as on a Kinect
        depth[:, :edge] = 0
        scenes.append(
            (np.clip(rgb, 1, 255).astype(np.uint8), np.clip(depth, 0, 65535).astype(np.uint16))
        )
    return scenes


def default_dictionaries(
    seed: int = 0,
    n_scenes: int = 80,
    n_iter: int = 4,
    sizes: Mapping[str, tuple[int, int]] | None = None,
    progress: Callable[[str], None] | None = None,
) -> HMPDictionaries:
    """The generic set the service uses until you learn your own (seeded; minutes of K-SVD,
    which is why the package ships it, app/data/hmp-default.npz, stored with ``compact=True``)."""
    from .pipeline import prepare_rgbd

    scenes = synthetic_scenes(n_scenes, seed=seed)

    def passes() -> Iterable[dict[str, Any]]:
        return (prepare_rgbd(rgb, depth, (200, 280)) for rgb, depth in scenes)

    d = learn_hmp_dictionaries(
        passes,
        sizes,
        patches_per_image=300,
        layer2_per_image=150,
        max_patches=24_000,
        n_iter=n_iter,
        seed=seed,
        progress=progress,
    )
    return HMPDictionaries(d.channels, {**d.meta, "source": "synthetic scenes (default set)"})
