"""The forwarded writes' codec (``app.services.inbox``): every command there and back.

A command goes into the store as JSON fields and one raw blob; what comes back must
be the same frozen record, the feature vectors bit for bit, and a row that is not a
command is a clear 422, never code that runs.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.errors import Conflict, NotFound, NotOwner, Unavailable
from app.services import commands as c
from app.services.inbox import (
    decode,
    decode_error,
    decode_result,
    encode,
    encode_error,
    encode_result,
)
from app.services.labelset import LabelSet
from oscl_core.exceptions import DimensionMismatchError, InvalidInputError


def _roundtrip(cmd: c.Command) -> c.Command:
    kind, body, blob = encode(cmd)
    # Through JSON text, as the inbox stores it.
    return decode(kind, json.loads(json.dumps(body)), blob)


def test_an_insert_keeps_its_vectors_bit_for_bit_and_its_media() -> None:
    rng = np.random.default_rng(3)
    x1 = rng.standard_normal(7).astype(np.float32)
    x2 = np.array([np.float32(1e-45), -0.0, 3.5], dtype=np.float32)
    cmd = c.Insert(
        (
            c.NewObject("s1", x1, source_ref="f/1", ground_truth="car"),
            c.NewObject(
                "s1", x2, kind="rgbd", media=(("rgb", "image/png", b"\x89PNG\x00"), ("d", "x", b""))
            ),
        )
    )
    back = _roundtrip(cmd)
    assert isinstance(back, c.Insert)
    assert [o.stream for o in back.objects] == ["s1", "s1"]
    for o, want in zip(back.objects, (x1, x2), strict=True):
        assert isinstance(o.vector, np.ndarray)
        assert o.vector.dtype == np.float32
        assert o.vector.tobytes() == want.tobytes()
    assert back.objects[0].source_ref == "f/1"
    assert back.objects[0].ground_truth == "car"
    assert back.objects[1].kind == "rgbd"
    assert back.objects[1].media == (("rgb", "image/png", b"\x89PNG\x00"), ("d", "x", b""))


@pytest.mark.parametrize(
    "cmd",
    [
        c.Answer(4, "car", 2),
        c.Answer(4, "car", None),
        c.SetLabel(9, None, 1),
        c.SetLabel(9, "bike", None),
        c.LabelMany(((1, "a"), (2, "b")), 3),
        c.ImportLabels(((1, "a", "human"), (2, "b", "suggestion")), None),
        c.Claim(None, 5, frozenset({3, 1})),
        c.Claim("s1", 5),
        c.Lease(7, 5),
        c.Release(7, 5),
        c.Configure("s1", "active", 0.25, None, False),
        c.Configure("s2", labels=LabelSet.parse([{"name": "car", "aliases": ["auto"]}], True)),
        c.RenameLabel("s1", "car", "vehicle", True, 2),
    ],
    ids=lambda cmd: type(cmd).__name__,
)
def test_every_other_command_comes_back_equal(cmd: c.Command) -> None:
    assert _roundtrip(cmd) == cmd


@pytest.mark.parametrize(
    ("kind", "body", "blob"),
    [
        ("Answer", {"query_id": "x", "label": "a", "user_id": 1}, None),
        ("Answer", {"label": "a"}, None),
        ("Nope", {}, None),
        ("__import__", {"name": "os"}, None),
        (
            "Insert",
            {
                "objects": [
                    {
                        "stream": "s",
                        "kind": "features",
                        "source_ref": None,
                        "ground_truth": None,
                        "vector": [0, 400],
                        "media": [],
                    }
                ]
            },
            b"\x00" * 16,
        ),
    ],
    ids=["bad-int", "missing", "unknown-kind", "not-code", "blob-too-short"],
)
def test_a_row_that_is_no_command_is_a_422_naming_it(
    kind: str, body: dict[str, object], blob: bytes | None
) -> None:
    with pytest.raises(InvalidInputError) as caught:
        decode(kind, body, blob)
    assert f"a forwarded {kind!r} command is malformed" in str(caught.value)


def test_outcomes_come_back_as_the_same_result_and_the_same_error_class() -> None:
    from datetime import UTC, datetime

    result = {"id": np.int64(3), "x": np.float32(0.5), "at": datetime(2026, 1, 2, tzinfo=UTC)}
    assert decode_result(encode_result(result)) == {
        "id": 3,
        "x": 0.5,
        "at": "2026-01-02T00:00:00+00:00",
    }
    assert decode_result(encode_result(None)) is None
    for exc in (
        NotFound("no object 4"),
        Conflict("already answered"),
        DimensionMismatchError("stream 's' holds 4-dimensional vectors, got 3"),
    ):
        back = decode_error(encode_error(exc))
        assert type(back) is type(exc)
        assert str(back) == str(exc)
    lost = decode_error(encode_error(NotOwner("taken over", retry_after=5)))
    assert isinstance(lost, NotOwner)
    assert lost.retry_after == 5

    class Odd(Conflict):
        pass

    assert type(decode_error(encode_error(Odd("odd")))) is Conflict  # its nearest known base
    unknown = decode_error(json.dumps({"type": "KeyboardInterrupt", "message": "x"}))
    assert isinstance(unknown, Unavailable)
