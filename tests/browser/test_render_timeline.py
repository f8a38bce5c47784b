"""The pictures drawn on the server and the dashboard's replay, without a browser."""

from __future__ import annotations

import io
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest
from PIL import Image
from sklearn.metrics import v_measure_score

from app.web import render
from app.web.timeline import Timeline


def test_viridis_matches_matplotlib() -> None:
    from matplotlib import colormaps

    t = np.linspace(0, 1, 256)
    want = np.rint(colormaps["viridis"](t)[:, :3] * 255)
    got = render.viridis(t).astype(float)
    assert np.abs(got - want).max() <= 4
    # Perceptually ordered: brightness grows along the map.
    lum = got @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(lum[::16]) > 0)


def _rgba(png: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(png)) as im:
        assert im.mode == "RGBA"
        return np.asarray(im)


def test_depth_colour_near_is_bright_and_holes_are_clear() -> None:
    d = np.full((10, 12), 2000, dtype=np.uint16)
    d[:, :6] = 500
    d[0, 0] = 0
    buf = io.BytesIO()
    Image.fromarray(d).save(buf, format="PNG")
    px = _rgba(render.depth_colour(buf.getvalue())).astype(int)
    assert px.shape == (10, 12, 4)
    assert px[0, 0, 3] == 0
    assert px[5, 2, :3].sum() > px[5, 9, :3].sum()
    empty = io.BytesIO()
    Image.fromarray(np.zeros((4, 4), np.uint16)).save(empty, format="PNG")
    assert (_rgba(render.depth_colour(empty.getvalue()))[..., 3] == 0).all()


def test_point_views_share_one_scale() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0, 0], [4.0, 2.0, 1.0], size=(3000, 3)).astype(np.float32)
    boxes = {}
    for v in render.VIEWS:
        alpha = _rgba(render.point_view(pts, v, size=200))[..., 3] > 0
        rows, cols = np.nonzero(alpha)
        boxes[v] = (int(np.ptp(cols)) + 1, int(np.ptp(rows)) + 1)
    assert boxes["top"][1] == pytest.approx(2 * boxes["top"][0], rel=0.1)  # x up, y across
    assert boxes["side"][0] == pytest.approx(4 * boxes["side"][1], rel=0.1)  # x across, z up
    assert boxes["front"][0] == pytest.approx(2 * boxes["front"][1], rel=0.1)  # y across, z up
    assert boxes["top"][1] == boxes["side"][0]  # the 4 m fill the picture in both
    assert (_rgba(render.point_view(np.zeros((0, 3), np.float32), "top", 16))[..., 3] == 0).all()


def test_load_points_drops_intensity_and_non_finite_rows() -> None:
    arr = np.array([[0, 0, 0, 7], [1, np.nan, 0, 1], [2, 2, 2, 0]], dtype=np.float32)
    buf = io.BytesIO()
    np.save(buf, arr)
    pts = render.load_points(buf.getvalue())
    assert pts.shape == (2, 3)
    assert render.extent(pts) == (2.0, 2.0, 2.0)


def test_feature_map_is_square_and_marks_the_padding() -> None:
    px = _rgba(render.feature_map(np.arange(10.0), min_size=60))
    assert px.shape[0] == px.shape[1] >= 60
    assert px[-1, -1, 3] == 0  # 10 values in a 4 × 4 grid: the last cells are padding
    assert px[0, 0, 3] == 255


# ----------------------------------------------------------------- timeline
T0 = datetime(2026, 1, 1, tzinfo=UTC)


class _Log:
    """Events as the writer logs them, with ids and times."""

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []
        self.truth: dict[int, str] = {}

    def add(self, at_s: float, type_: str, data: dict[str, Any]) -> None:
        self.events.append(
            {
                "id": len(self.events) + 1,
                "type": type_,
                "time": (T0 + timedelta(seconds=at_s)).isoformat(),
                "data": data,
            }
        )

    def obj(self, at_s: float, oid: int, center: int, truth: str | None, label: Any = None) -> None:
        if truth is not None:
            self.truth[oid] = truth
        source = "pending" if label is None else "propagated"
        self.add(
            at_s,
            "object.created",
            {
                "id": oid,
                "role": "center" if oid == center else "satellite",
                "cluster": center,
                "label": label,
                "label_source": source,
            },
        )

    def after(self, after: int, limit: int) -> list[dict[str, Any]]:
        return [e for e in self.events if e["id"] > after][:limit]

    def truths(self, after: int, upto: int) -> dict[int, str]:
        return {k: v for k, v in self.truth.items() if after < k <= upto}


def test_timeline_replays_labels_clusters_and_quality() -> None:
    log = _Log()
    log.add(0, "query.created", {"id": 1})
    log.obj(0, 1, 1, "mug")
    log.obj(1, 2, 1, "mug")
    log.obj(2, 3, 1, "bowl")
    log.add(12, "query.created", {"id": 2})
    log.obj(12, 4, 4, "bowl")
    log.add(12, "cluster.changed", {"moves": [{"object_id": 3, "from": 1, "to": 4}]})
    log.add(25, "query.answered", {"query_id": 1, "object_id": 1, "label": "mug"})
    log.add(
        25,
        "labels.changed",
        {
            "changes": [
                {"object_id": 1, "label": "mug", "source": "human"},
                {"object_id": 2, "label": "mug", "source": "propagated"},
            ]
        },
    )
    tl = Timeline()
    tl.advance(log.after, log.truths, page=2)  # paging through the log
    s = tl.series()
    assert [b["objects"] for b in s["buckets"]] == [3, 1, 0]
    assert [b["asked"] for b in s["buckets"]] == [1, 1, 0]
    assert [b["answered"] for b in s["buckets"]] == [0, 0, 1]
    first, _, last = s["buckets"]
    assert first["labels"] == {"human": 0, "propagated": 0, "predicted": 0, "pending": 3}
    assert last["labels"] == {"human": 1, "propagated": 1, "predicted": 0, "pending": 2}
    assert (first["clusters"], last["clusters"], last["pending"]) == (1, 2, 1)
    assert last["accuracy"] == pytest.approx(2 / 4)
    assert last["accuracy_labelled"] == pytest.approx(1.0)
    truth, centers = ["mug", "mug", "bowl", "bowl"], [1, 1, 4, 4]
    assert last["v_measure"] == pytest.approx(v_measure_score(truth, centers))
    assert first["v_measure"] == pytest.approx(v_measure_score(truth[:3], [1, 1, 1]))
    # Against answers: nothing right before the one answer, two of four after it.
    assert s["answers"] == 1
    assert s["by_answers"] == [
        {"answers": 0, "accuracy": 0.0},
        {"answers": 1, "accuracy": pytest.approx(2 / 4)},
    ]

    # Incremental: a relabel later moves one object's label; nothing is replayed twice.
    log.add(
        31, "labels.changed", {"changes": [{"object_id": 3, "label": "bowl", "source": "human"}]}
    )
    tl.advance(log.after, log.truths)
    s2 = tl.series()
    assert len(s2["buckets"]) == 4
    assert s2["now"]["accuracy"] == pytest.approx(3 / 4)
    assert s2["now"]["labels"]["human"] == 2
    assert sum(b["objects"] for b in s2["buckets"]) == 4


def test_timeline_merges_buckets_and_keeps_the_totals() -> None:
    log = _Log()
    for i in range(1, 41):
        log.obj(i * 10.0, i, 1, "x")
    tl = Timeline(base_s=10, max_buckets=8)
    tl.advance(log.after, log.truths)
    s = tl.series(now=(T0 + timedelta(seconds=400)).timestamp())
    assert len(s["buckets"]) <= 8
    assert s["bucket_s"] in (80, 160)
    assert sum(b["objects"] for b in s["buckets"]) == 40
    assert s["now"]["total_objects"] == 40
    full = s["buckets"][0]
    assert full["objects_per_min"] == pytest.approx(full["objects"] * 60 / s["bucket_s"])


def _changes(*items: tuple[int, str | None, str, float | None]) -> list[dict[str, Any]]:
    return [
        {"object_id": i, "label": lab, "source": src, "confidence": c} for i, lab, src, c in items
    ]


def test_timeline_counts_predicted_labels_and_accuracy_per_answer() -> None:
    log = _Log()
    for oid in (1, 2, 3):
        log.obj(0, oid, 1, "mug")
    log.obj(0, 4, 4, None)  # no ground truth: not in the accuracy
    log.add(1, "query.answered", {"query_id": 1, "object_id": 1, "label": "mug"})
    log.add(
        1,
        "labels.changed",
        {
            "cause": "answer",
            "query_id": 1,
            "changes": _changes((1, "mug", "human", 1.0), (2, "mug", "predicted", 0.9)),
        },
    )
    # A relabel that answers a pending query is one answer (query.answered, then labels).
    log.add(2, "query.answered", {"query_id": 2, "object_id": 3, "label": "cup"})
    log.add(
        2,
        "labels.changed",
        {"cause": "relabel", "query_id": 2, "changes": _changes((3, "cup", "human", 1.0))},
    )
    # A correction outside any query is an answer too; an undo is not.
    log.add(
        3,
        "labels.changed",
        {"cause": "relabel", "query_id": 2, "changes": _changes((3, "mug", "human", 1.0))},
    )
    log.add(
        12,
        "labels.changed",
        {"cause": "undo", "query_id": None, "changes": _changes((2, None, "pending", None))},
    )
    tl = Timeline()
    tl.advance(log.after, log.truths)
    s = tl.series()
    assert s["now"]["labels"] == {"human": 2, "propagated": 0, "predicted": 0, "pending": 2}
    assert s["buckets"][0]["labels"]["predicted"] == 1  # the first bucket ends before the undo
    assert s["answers"] == 3
    assert [(p["answers"], p["accuracy"]) for p in s["by_answers"]] == [
        (0, 0.0),
        (1, pytest.approx(2 / 3)),
        (2, pytest.approx(2 / 3)),  # after "cup" (wrong) on 3, before the correction
        (3, pytest.approx(2 / 3)),  # the correction, then the undo of 2
    ]


def test_timeline_accuracy_curve_needs_ground_truth_and_is_thinned() -> None:
    log = _Log()
    log.obj(0, 1, 1, None)
    log.add(1, "query.answered", {"query_id": 1, "object_id": 1, "label": "x"})
    tl = Timeline(max_points=5)
    tl.advance(log.after, log.truths)
    assert tl.series()["by_answers"] == []  # no object with a ground truth: no accuracy
    assert tl.series()["answers"] == 1
    log.obj(2, 2, 2, "x")
    for k in range(2, 30):
        log.add(3, "query.answered", {"query_id": k, "object_id": 2, "label": "x"})
    tl.advance(log.after, log.truths)
    curve = tl.series()["by_answers"]
    assert len(curve) == 5
    assert (curve[0]["answers"], curve[-1]["answers"]) == (1, 29)
    assert [p["answers"] for p in curve] == sorted(p["answers"] for p in curve)
