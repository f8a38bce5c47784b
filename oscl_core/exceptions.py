"""The one error hierarchy of :mod:`oscl_core`.

Every error the library raises on purpose derives from :class:`OsclError`, so a
caller (the web layer maps these to HTTP status codes in one place) can catch
the whole family::

    OsclError
    ├── InvalidParameterError   (also a ValueError)  a hyper-parameter out of range
    ├── InvalidInputError       (also a ValueError)  a vector or label the library refuses
    │   ├── DimensionMismatchError                    wrong length or shape
    │   ├── NonFiniteInputError                       NaN or infinity in the input
    │   └── MalformedFileError                        a data file that cannot be read
    ├── UnknownVertexError      (also a KeyError)     a vertex id that does not exist
    └── StateError                                    saved state that cannot be loaded

    OsclWarning (UserWarning)
    └── ConvergenceWarning                            an iteration stopped before converging

A method that raises leaves the object's state exactly as it was before the call.
"""

from __future__ import annotations

__all__ = [
    "ConvergenceWarning",
    "DimensionMismatchError",
    "InvalidInputError",
    "InvalidParameterError",
    "MalformedFileError",
    "NonFiniteInputError",
    "OsclError",
    "OsclWarning",
    "StateError",
    "UnknownVertexError",
]


class OsclError(Exception):
    """Base class of every error raised on purpose by ``oscl_core``."""


class InvalidParameterError(OsclError, ValueError):
    """A hyper-parameter is of the wrong type or out of its allowed range."""


class InvalidInputError(OsclError, ValueError):
    """An input vector, matrix or label is refused."""


class DimensionMismatchError(InvalidInputError):
    """An input has the wrong number of dimensions or the wrong length."""


class NonFiniteInputError(InvalidInputError):
    """An input holds NaN or an infinity."""


class MalformedFileError(InvalidInputError):
    """A data file (scan, label, image, dictionary) is missing, truncated or malformed.

    The message names the file and the problem.
    """


class UnknownVertexError(OsclError, KeyError):
    """A vertex id that has not been inserted (or was deleted)."""

    def __str__(self) -> str:  # KeyError quotes its argument; a message reads better
        return str(self.args[0]) if self.args else "unknown vertex"


class StateError(OsclError):
    """Saved state arrays are missing, inconsistent or of another version."""


class OsclWarning(UserWarning):
    """Base class of the warnings of ``oscl_core``."""


class ConvergenceWarning(OsclWarning):
    """An iterative solver stopped at its iteration limit before converging."""
