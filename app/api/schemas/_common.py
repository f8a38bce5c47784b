"""What the schemas share: the name patterns, the printable-text check, the field types."""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StringConstraints

__all__ = [
    "NAME_PATTERN",
    "PRINTABLE_SCHEMA",
    "STREAM_PATTERN",
    "AccountName",
    "Base64",
    "FiniteFloat",
    "LabelText",
    "NonNegative",
    "Printable",
    "Ref",
    "StreamName",
    "Strict",
]

STREAM_PATTERN = r"^[A-Za-z0-9_.:-]{1,100}$"
NAME_PATTERN = r"^[A-Za-z0-9_.@-]{1,100}$"
# Control characters (C0, DEL, C1): a NUL cannot even be stored by PostgreSQL (its
# refusal failed a whole group commit), and none belongs in a label or a name. The
# JSON Schema carries the pattern; the check itself says which rule was broken.
_CONTROL = r"\x00-\x1f\x7f-\x9f"
_PRINTABLE_PATTERN = f"^[^{_CONTROL}]*$"
_CONTROL_RE = re.compile(f"[{_CONTROL}]")


def _printable(text: object) -> object:
    # Before any stripping: "mug\n" is refused as the schema's pattern says, not trimmed.
    if not isinstance(text, str):
        return text
    bad = _CONTROL_RE.search(text)
    if bad is not None:
        raise ValueError(
            f"control characters are not allowed (found U+{ord(bad.group()):04X} at {bad.start()})"
        )
    return text


Printable = BeforeValidator(_printable)
PRINTABLE_SCHEMA = Field(json_schema_extra={"pattern": _PRINTABLE_PATTERN})

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[int, Field(ge=0, le=100_000)]
LabelText = Annotated[
    str,
    StringConstraints(strip_whitespace=True, min_length=1, max_length=200),
    Printable,
    PRINTABLE_SCHEMA,
]
StreamName = Annotated[str, StringConstraints(pattern=STREAM_PATTERN)]
Ref = Annotated[str, StringConstraints(max_length=200), Printable, PRINTABLE_SCHEMA]
Base64 = Annotated[str, StringConstraints(min_length=1)]
AccountName = Annotated[str, StringConstraints(pattern=NAME_PATTERN)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")
