"""Raw robot input over real HTTP: RGB-D PNG crops and LiDAR point clouds, end to end.

A live ``oscl serve`` (SQLite; the store plays no part here) with two feature worker
processes gets, one request at a time, the KITTI drive-0001 crops' points in file
order (alternately as JSON numbers and as base64 float32) and RGB-D crops (the
Washington apple quartet among synthetic ones) as base64 PNGs. The same
dictionaries, in this process, give the offline features (:class:`FeatureExtractor`,
as ``oscl features`` computes them), and an :class:`ExemplarClusterer` with the
server's parameters is fed them: every 201 must report the role and cluster that
clusterer gives, and the final clusters must be its partition. So a robot's raw
input is turned into exactly the features the research command line computes, in
the order the robot sent them.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from threadpoolctl import threadpool_limits

from oscl_core import ExemplarClusterer
from oscl_core.features.dictionaries import learn_hmp_dictionaries, synthetic_scenes
from oscl_core.features.hmp import HMPDictionaries
from oscl_core.features.pipeline import FeatureExtractor, prepare_rgbd
from oscl_core.readers import iter_kitti_crops, read_rgbd_crop
from tests.support.api import OBJECTS, ok

from ..conftest import SHARED, need
from .conftest import Backend, Live, LiveServer

pytestmark = pytest.mark.slow

DATA = SHARED / "data"
KITTI = DATA / "kitti_raw_2011_09_26_drive_0001"
APPLE = DATA / "wrgbd_samples" / "oscl" / "app" / "hmp" / "apple_1_1_1_crop.png"
N_LIDAR = 150  # the first crops of the drive, several tracklets
N_RGBD = 12
# Small dictionaries keep the test fast; the pipeline is the one of the default set.
SIZES = {"gray": (12, 24), "rgb": (24, 48), "depth": (12, 24), "normal": (24, 48)}


def _png(array: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


@pytest.fixture(scope="module")
def dictionaries(tmp_path_factory: pytest.TempPathFactory) -> Path:
    scenes = synthetic_scenes(6, size=48, seed=3)
    d = learn_hmp_dictionaries(
        lambda: (prepare_rgbd(rgb, depth) for rgb, depth in scenes),
        SIZES,
        patches_per_image=150,
        layer2_per_image=40,
        n_iter=3,
        seed=0,
    )
    path = tmp_path_factory.mktemp("dictionaries") / "small.npz"
    d.save(path)
    return path


@pytest.fixture
def server(tmp_path: Path, dictionaries: Path) -> Iterator[LiveServer]:
    live = Live(Backend("sqlite"), tmp_path)
    try:
        s = live.server(sqlite=True, dictionaries=str(dictionaries), feature_workers="2")
        s.start()
        yield s
    finally:
        for s in live.servers:
            s.close()


def _lidar_objects() -> list[tuple[dict[str, Any], Any]]:
    need(KITTI / "derived_object_crops" / "index.csv")
    out = []
    for k, crop in enumerate(iter_kitti_crops(KITTI)):
        if k == N_LIDAR:
            break
        # Every other crop as base64 float32, the rest as JSON numbers (float32
        # values survive JSON exactly: shortest repr of the same double).
        if k % 2:
            raw = np.ascontiguousarray(crop.points, dtype="<f4").tobytes()
            cloud: dict[str, Any] = {
                "points_f32": base64.b64encode(raw).decode(),
                "point_fields": crop.points.shape[1],
            }
        else:
            cloud = {"points": crop.points.tolist()}
        out.append(({**cloud, "stream": "lidar", "ground_truth": crop.label}, crop.points))
    return out


def _rgbd_objects() -> list[tuple[dict[str, Any], Any]]:
    apple = read_rgbd_crop(need(APPLE), label="apple")
    assert apple.loc is not None  # the sample ships its _loc.txt
    crops = [(apple.rgb, apple.depth, apple.loc)]
    for rgb, depth in synthetic_scenes(N_RGBD - 1, size=60, seed=11):
        crops.append((rgb, depth, (120, 200)))
    return [
        (
            {"rgb": _png(rgb), "depth": _png(depth), "loc": list(loc), "stream": "rgbd"},
            (rgb, depth, loc),
        )
        for rgb, depth, loc in crops
    ]


def _reference(features: list[np.ndarray]) -> tuple[list[tuple[str, int]], list[int]]:
    """(role, center vertex) after each insertion, and the final partition."""
    clusterer = ExemplarClusterer(omega=25, q=0.9, tau_omega=2e-4, tau_q=2e-4, dtype="float32")
    after = []
    for x in features:
        ev = clusterer.insert(x)
        after.append((ev.role.name.lower(), ev.center))
    return after, [int(c) for c in clusterer.partition()]


def test_raw_input_becomes_the_offline_features_in_the_robots_order(
    server: LiveServer, dictionaries: Path
) -> None:
    lidar, rgbd = _lidar_objects(), _rgbd_objects()
    key = server.add_key("robot")
    acked: dict[str, list[dict[str, Any]]] = {"lidar": [], "rgbd": []}
    with server.robot(key) as robot:
        for doc, _ in lidar + rgbd:
            acked[doc["stream"]].append(ok(robot.post(OBJECTS, json=doc), 201))
        listed = {
            name: ok(robot.get(OBJECTS, params={"stream": name, "limit": 500}))["data"]
            for name in acked
        }

    fx = FeatureExtractor(HMPDictionaries.load(dictionaries))
    with threadpool_limits(1):  # as in the server's workers
        offline = {
            "lidar": [fx.lidar(points) for _, points in lidar],
            "rgbd": [fx.rgbd(*crop) for _, crop in rgbd],
        }
    assert offline["rgbd"][0].shape == (14 * (24 + 48) * 2,)
    for name, acks in acked.items():
        assert [a["kind"] for a in acks] == ["points" if name == "lidar" else "rgbd"] * len(acks)
        assert [a["vertex"] for a in acks] == list(range(len(acks)))
        vertex_of = {a["id"]: a["vertex"] for a in acks}
        after, final = _reference(offline[name])
        got = [(a["role"], vertex_of[a["cluster"]]) for a in acks]
        assert got == after, f"stream {name}: the server clustered other features"
        by_vertex = sorted(listed[name], key=lambda o: o["vertex"])
        assert [vertex_of[o["cluster"]] for o in by_vertex] == final
    # the LiDAR stream is long enough to have grown clusters, not only centers
    assert sum(r == "satellite" for r, _ in _reference(offline["lidar"])[0]) > N_LIDAR // 2
