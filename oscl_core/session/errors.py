"""What a labelling session refuses, beside the core's input errors.

Both derive from :class:`~oscl_core.exceptions.OsclError`, and a refused command
changes nothing (the session checks before it mutates)::

    OsclError
    ├── UnknownItemError  (also a KeyError)  an object or query the session does not hold
    └── SessionConflict                      valid, but the state forbids it now
                                              (answered, withdrawn, leased, archived)
"""

from __future__ import annotations

from ..exceptions import OsclError

__all__ = ["SessionConflict", "UnknownItemError"]


class UnknownItemError(OsclError, KeyError):
    """An object or query id that this session does not hold."""

    def __str__(self) -> str:  # KeyError quotes its argument; a message reads better
        return str(self.args[0]) if self.args else "unknown item"


class SessionConflict(OsclError):
    """The command is well formed, but the session's state forbids it now."""
