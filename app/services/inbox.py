"""The forwarded writes' codec: a command as an inbox row, and its outcome back.

An ``--role api`` process forwards each write to the owner of its stream through
the store (:mod:`app.db.inbox`). A command travels as its ``kind`` (the class name),
a JSON ``body`` of its fields and one ``blob`` of raw bytes: each object's feature
vector (little-endian float32, as the store keeps it) and its media, one after the
other, the body naming each part's offset and length. Nothing is pickled: a row is
plain data that only this module turns back into one of the frozen records of
:mod:`app.services.commands`, field by field, so a row written by another program
can at worst be refused, never run.

The owner answers in the same transaction that applied the command: ``ok`` and the
command's result as JSON (records are JSON already, numbers and ISO times), or the
error as ``{"type", "message", "retry_after"}``, which :func:`decode_error` makes the
same exception class again (one of :data:`ERRORS`; any other as a 503).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from oscl_core.exceptions import (
    DimensionMismatchError,
    InvalidInputError,
    InvalidParameterError,
    NonFiniteInputError,
    OsclError,
    StateError,
    UnknownVertexError,
)

from ..errors import (
    AuthError,
    Conflict,
    Forbidden,
    Misconfigured,
    NotFound,
    NotOwner,
    ServiceError,
    Unavailable,
)
from .commands import (
    Answer,
    Claim,
    Command,
    Configure,
    ImportLabels,
    Insert,
    LabelMany,
    Lease,
    NewObject,
    Release,
    RenameLabel,
    SetLabel,
)
from .labelset import LabelSet

__all__ = [
    "ERRORS",
    "decode",
    "decode_error",
    "decode_result",
    "encode",
    "encode_error",
    "encode_result",
]

# The exceptions an outcome may name, by class name (what a refusal can be).
ERRORS: dict[str, type[Exception]] = {
    cls.__name__: cls
    for cls in (
        NotFound,
        Conflict,
        AuthError,
        Forbidden,
        Unavailable,
        NotOwner,
        Misconfigured,
        ServiceError,
        InvalidInputError,
        InvalidParameterError,
        DimensionMismatchError,
        NonFiniteInputError,
        UnknownVertexError,
        StateError,
        OsclError,
    )
}
VECTOR_DTYPE = np.dtype("<f4")


def encode(command: Command) -> tuple[str, dict[str, Any], bytes | None]:
    """``(kind, body, blob)`` of a command. An :class:`Insert`'s vectors must be ready
    (arrays, not futures: the api process computes features before it forwards)."""
    kind = type(command).__name__
    match command:
        case Insert():
            blob = bytearray()
            objects = []
            for o in command.objects:
                x = np.ascontiguousarray(o.vector, dtype=VECTOR_DTYPE).reshape(-1)
                vector = [len(blob), x.nbytes]
                blob += x.tobytes()
                media: list[list[Any]] = []
                for name, ctype, data in o.media:
                    media.append([name, ctype, len(blob), len(data)])
                    blob += data
                objects.append(
                    {
                        "stream": o.stream,
                        "kind": o.kind,
                        "source_ref": o.source_ref,
                        "ground_truth": o.ground_truth,
                        "vector": vector,
                        "media": media,
                    }
                )
            return kind, {"objects": objects}, bytes(blob)
        case Answer():
            body: dict[str, Any] = {
                "query_id": command.query_id,
                "label": command.label,
                "user_id": command.user_id,
            }
        case SetLabel():
            body = {
                "object_id": command.object_id,
                "label": command.label,
                "user_id": command.user_id,
            }
        case LabelMany():
            body = {"labels": [list(p) for p in command.labels], "user_id": command.user_id}
        case ImportLabels():
            body = {"items": [list(i) for i in command.items], "user_id": command.user_id}
        case Claim():
            body = {
                "stream": command.stream,
                "user_id": command.user_id,
                "skip": sorted(command.skip),
            }
        case Lease() | Release():
            body = {"query_id": command.query_id, "user_id": command.user_id}
        case Configure():
            body = {
                "stream": command.stream,
                "learner": command.learner,
                "budget": command.budget,
                "labels": None if command.labels is None else command.labels.public(),
                "archived": command.archived,
            }
        case RenameLabel():
            body = {
                "stream": command.stream,
                "old": command.old,
                "new": command.new,
                "merge": command.merge,
                "user_id": command.user_id,
            }
        case _:  # pragma: no cover - every command is matched above
            raise TypeError(f"no codec for {kind}")
    return kind, body, None


def decode(kind: str, body: dict[str, Any], blob: bytes | None) -> Command:
    """The command of an inbox row; :class:`InvalidInputError` if it is not one."""
    try:
        return _decode(kind, body, blob or b"")
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InvalidInputError(f"a forwarded {kind!r} command is malformed: {exc!r}") from exc


def _decode(kind: str, b: dict[str, Any], blob: bytes) -> Command:
    def part(at: list[int]) -> bytes:
        start, n = int(at[0]), int(at[1])
        if start < 0 or n < 0 or start + n > len(blob):
            raise ValueError(f"part {start}+{n} outside a blob of {len(blob)} bytes")
        return blob[start : start + n]

    def uid(v: Any) -> int | None:
        return None if v is None else int(v)

    match kind:
        case "Insert":
            objects = []
            for o in b["objects"]:
                x = np.frombuffer(part(o["vector"]), dtype=VECTOR_DTYPE).astype(np.float32)
                media = tuple((str(n), str(t), part([s, ln])) for n, t, s, ln in o["media"])
                objects.append(
                    NewObject(
                        stream=str(o["stream"]),
                        vector=x,
                        kind=str(o["kind"]),
                        source_ref=o["source_ref"],
                        ground_truth=o["ground_truth"],
                        media=media,
                    )
                )
            return Insert(tuple(objects))
        case "Answer":
            return Answer(int(b["query_id"]), str(b["label"]), uid(b["user_id"]))
        case "SetLabel":
            label = b["label"]
            return SetLabel(
                int(b["object_id"]), None if label is None else str(label), uid(b["user_id"])
            )
        case "LabelMany":
            pairs = tuple((int(o), str(lb)) for o, lb in b["labels"])
            return LabelMany(pairs, uid(b["user_id"]))
        case "ImportLabels":
            items = tuple((int(o), str(lb), str(k)) for o, lb, k in b["items"])
            return ImportLabels(items, uid(b["user_id"]))
        case "Claim":
            stream = b["stream"]
            return Claim(
                None if stream is None else str(stream),
                int(b["user_id"]),
                frozenset(int(i) for i in b["skip"]),
            )
        case "Lease":
            return Lease(int(b["query_id"]), int(b["user_id"]))
        case "Release":
            return Release(int(b["query_id"]), int(b["user_id"]))
        case "Configure":
            labels = b["labels"]
            return Configure(
                str(b["stream"]),
                b["learner"],
                None if b["budget"] is None else float(b["budget"]),
                None if labels is None else LabelSet.parse(labels["labels"], labels["closed"]),
                b["archived"],
            )
        case "RenameLabel":
            return RenameLabel(
                str(b["stream"]), str(b["old"]), str(b["new"]), bool(b["merge"]), uid(b["user_id"])
            )
    raise ValueError(f"no command kind {kind!r}")


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, frozenset | set):
        return sorted(value)
    if hasattr(value, "isoformat"):
        return value.isoformat()
    raise TypeError(f"{type(value).__name__} is not JSON")


def encode_result(result: Any) -> str:
    """A command's result as the owner writes it (JSON)."""
    return json.dumps(result, default=_plain, separators=(",", ":"))


def decode_result(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def encode_error(exc: BaseException) -> str:
    """A refusal as the owner writes it: its class (by name), message and Retry-After."""
    name = type(exc).__name__
    if name not in ERRORS:  # a subclass the api need not know: its nearest known base
        name = next((c.__name__ for c in type(exc).__mro__ if c.__name__ in ERRORS), name)
    return json.dumps(
        {"type": name, "message": str(exc), "retry_after": getattr(exc, "retry_after", None)}
    )


def decode_error(text: str) -> Exception:
    """The exception an owner's refusal names (a 503 for one it cannot name)."""
    doc = json.loads(text)
    cls = ERRORS.get(str(doc.get("type")))
    message = str(doc.get("message", ""))
    if cls is None:
        return Unavailable(f"the stream's owner failed the command: {message}")
    if issubclass(cls, Unavailable):
        return cls(message, retry_after=int(doc.get("retry_after") or 1))
    return cls(message)
