"""A stream's label set: the labels supervisors choose from, matched case-insensitively.

Each label has a canonical ``name`` (what the store keeps), ``aliases`` (other
spellings that mean it), a fixed hotkey ``key`` (1–9, or none) and a ``colour``.
A text *resolves* to a label when it equals the label's name or one of its aliases
after stripping and case folding: ``C1``, ``c1`` and `` c1 `` are one label.

An *open* set (the default) grows from the answers: an answer no label resolves to
adds one, with the lowest free key and the next colour. A *closed* set refuses it
(:class:`~oscl_core.exceptions.InvalidInputError`, naming the labels it has).

A set is a value: every edit returns a new set and leaves this one as it was, so
the writer adopts it only once the command that made it has succeeded.

Example
-------
>>> s = LabelSet().grown("Car")
>>> s = s.grown("tram")
>>> s.resolve("CAR"), s.resolve("bus")
('Car', None)
>>> [(d.name, d.key) for d in s.merged("tram", "car").labels]
[('Car', 1)]
>>> s.merged("tram", "car").resolve("Tram")
'Car'
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from oscl_core.exceptions import InvalidInputError
from oscl_core.labelling.learner import MAX_LABEL_LENGTH

from ..errors import Conflict, NotFound

__all__ = ["KEYS", "PALETTE", "LabelDef", "LabelSet", "fold"]

KEYS = range(1, 10)
# Ten distinguishable colours (matplotlib's tab10) handed out in order to grown labels.
PALETTE = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
_COLOUR = re.compile(r"^#[0-9a-fA-F]{6}$")
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")
MAX_ALIASES = 50


def fold(text: str) -> str:
    """The form two spellings of one label share: stripped, case-folded."""
    return text.strip().casefold()


def _text(value: Any, what: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise InvalidInputError(f"{what} must be a non-empty string, got {value!r}")
    text = value.strip()
    if len(text) > MAX_LABEL_LENGTH:
        raise InvalidInputError(f"{what} may have at most {MAX_LABEL_LENGTH} characters")
    if _CONTROL.search(text):
        raise InvalidInputError(f"{what} {text!r} holds a control character")
    return text


@dataclass(frozen=True)
class LabelDef:
    """One label of a set."""

    name: str
    aliases: tuple[str, ...] = ()
    key: int | None = None
    colour: str | None = None

    def public(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "aliases": list(self.aliases),
            "key": self.key,
            "colour": self.colour,
        }


@dataclass(frozen=True)
class LabelSet:
    """The labels of one stream (see the module docstring); validated on construction."""

    labels: tuple[LabelDef, ...] = ()
    closed: bool = False
    _index: dict[str, int] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        keys: dict[int, str] = {}
        for i, d in enumerate(self.labels):
            if len(d.aliases) > MAX_ALIASES:
                raise InvalidInputError(f"label {d.name!r} has more than {MAX_ALIASES} aliases")
            for text in (d.name, *d.aliases):
                other = self._index.setdefault(fold(text), i)
                if other != i:
                    raise InvalidInputError(
                        f"{text!r} names both {self.labels[other].name!r} and {d.name!r} "
                        "(labels match case-insensitively)"
                    )
            if d.key is not None:
                if d.key in keys:
                    raise InvalidInputError(
                        f"key {d.key} is given to both {keys[d.key]!r} and {d.name!r}"
                    )
                keys[d.key] = d.name

    # ------------------------------------------------------------ building
    @classmethod
    def parse(cls, labels: Sequence[Mapping[str, Any]], closed: bool = False) -> LabelSet:
        """A set from plain data (an API body, the stored JSON); refuses bad entries by name.

        (No bound on the number of labels here: a set grown from answers has as many as
        were given; the API bounds a set given whole.)"""
        out = []
        for i, raw in enumerate(labels):
            name = _text(raw.get("name"), f"label {i + 1}'s name")
            aliases: list[str] = []
            for a in raw.get("aliases") or ():
                alias = _text(a, f"an alias of {name!r}")
                if fold(alias) != fold(name) and fold(alias) not in map(fold, aliases):
                    aliases.append(alias)
            key = raw.get("key")
            if key is not None and (isinstance(key, bool) or key not in KEYS):
                raise InvalidInputError(f"the key of {name!r} must be 1–9 or none, got {key!r}")
            colour = raw.get("colour")
            if colour is not None:
                if not isinstance(colour, str) or not _COLOUR.match(colour):
                    raise InvalidInputError(
                        f"the colour of {name!r} must be #rrggbb, got {colour!r}"
                    )
                colour = colour.lower()
            out.append(LabelDef(name, tuple(aliases), key, colour))
        return cls(tuple(out), bool(closed))

    @classmethod
    def from_json(cls, text: str | None) -> LabelSet:
        """The stored form (``streams.label_set``); None is the empty open set."""
        if not text:
            return cls()
        doc = json.loads(text)
        return cls.parse(doc.get("labels", []), doc.get("closed", False))

    def to_json(self) -> str:
        return json.dumps(self.public(), sort_keys=True, separators=(",", ":"))

    def public(self) -> dict[str, Any]:
        return {"closed": self.closed, "labels": [d.public() for d in self.labels]}

    # ------------------------------------------------------------- reading
    def __len__(self) -> int:
        return len(self.labels)

    def find(self, text: str) -> LabelDef | None:
        """The label ``text`` names (its name or an alias, in any case), or None."""
        i = self._index.get(fold(text))
        return None if i is None else self.labels[i]

    def resolve(self, text: str) -> str | None:
        """The canonical name of the label ``text`` names, or None."""
        d = self.find(text)
        return None if d is None else d.name

    def canonical(self, text: str) -> str:
        """What an answer ``text`` is stored as: its label's name, or itself (stripped)
        if the set is open and has no such label yet; a closed set refuses it."""
        name = self.resolve(text)
        if name is not None:
            return name
        label = _text(text, "a label")
        if self.closed:
            known = ", ".join(repr(d.name) for d in self.labels[:20]) or "none"
            more = f" and {len(self.labels) - 20} more" if len(self.labels) > 20 else ""
            raise InvalidInputError(
                f"{label!r} is not in this stream's label set, which is closed "
                f"(its labels: {known}{more})"
            )
        return label

    def mapping(self, used: Iterable[str]) -> dict[str, str]:
        """For labels in use (exact stored texts), the ones the set names otherwise:
        ``{stored text: canonical name}`` (what a rename, merge or new alias relabels)."""
        out = {}
        for text in set(used):
            name = self.resolve(text)
            if name is not None and name != text:
                out[text] = name
        return out

    # -------------------------------------------------------------- edits
    def grown(self, text: str) -> LabelSet:
        """This set with a label for ``text`` if none names it yet (lowest free key,
        the next colour of :data:`PALETTE`); ``text`` is refused if the set is closed."""
        name = self.canonical(text)
        if self.find(name) is not None:
            return self
        taken = {d.key for d in self.labels}
        key = next((k for k in KEYS if k not in taken), None)
        colour = PALETTE[len(self.labels) % len(PALETTE)]
        return replace(self, labels=(*self.labels, LabelDef(name, (), key, colour)))

    def renamed(self, old: str, new: str) -> LabelSet:
        """``old``'s label called ``new`` (key and colour kept; the old name becomes an
        alias, so answers in the old spelling still land on it). ``new`` may differ only
        in case; a ``new`` that names another label is refused: merge instead."""
        i = self._at(old)
        name = _text(new, "the new name")
        j = self._index.get(fold(name))
        if j is not None and j != i:
            raise Conflict(
                f"{name!r} is already the label {self.labels[j].name!r}; merge "
                f"{self.labels[i].name!r} into it instead"
            )
        d = self.labels[i]
        aliases = [a for a in d.aliases if fold(a) != fold(name)]
        if fold(d.name) != fold(name):
            aliases.append(d.name)
        labels = list(self.labels)
        labels[i] = LabelDef(name, tuple(aliases), d.key, d.colour)
        return replace(self, labels=tuple(labels))

    def merged(self, source: str, target: str) -> LabelSet:
        """``source``'s label folded into ``target``'s: its name and aliases become
        aliases of the target, which keeps its key and colour (or takes the source's key
        if it had none)."""
        i, j = self._at(source), self._at(target)
        if i == j:
            raise Conflict(f"{source!r} and {target!r} are one label already")
        s, t = self.labels[i], self.labels[j]
        aliases = [*t.aliases, s.name, *s.aliases]
        merged = LabelDef(t.name, tuple(aliases), t.key if t.key is not None else s.key, t.colour)
        labels = [merged if k == j else d for k, d in enumerate(self.labels) if k != i]
        return replace(self, labels=tuple(labels))

    def _at(self, text: str) -> int:
        i = self._index.get(fold(text)) if isinstance(text, str) else None
        if i is None:
            raise NotFound(f"no label {text!r} in this stream's label set")
        return i
