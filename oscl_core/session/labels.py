"""The simplest label set a session can use: every label is its own spelling.

A service gives its sessions a richer set (aliases, case folding, keys, a closed
vocabulary) through the :class:`~oscl_core.session.changes.LabelVocabulary`
protocol; this one is the default, and what the core's own tests use.

>>> s = PlainLabels().grown("mug").grown("cup").grown("mug")
>>> s.names, s.canonical("cup"), s.find("bowl")
(('mug', 'cup'), 'cup', None)
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from ..labelling.learner import check_label

__all__ = ["PlainLabels"]


@dataclass(frozen=True)
class PlainLabels:
    """An open set of exact spellings that grows by every new answer."""

    names: tuple[str, ...] = ()

    @property
    def closed(self) -> bool:
        return False

    def grown(self, text: str) -> PlainLabels:
        check_label(text)
        return self if text in self.names else PlainLabels((*self.names, text))

    def canonical(self, text: str) -> str:
        return check_label(text)

    def find(self, text: str) -> str | None:
        return text if text in self.names else None

    def mapping(self, used: Iterable[str]) -> dict[str, str]:
        return {}

    def public(self) -> dict[str, Any]:
        return {"closed": False, "labels": [{"name": n} for n in self.names]}

    def to_json(self) -> str:
        return json.dumps(self.public(), sort_keys=True)
