"""Declarative validation of hyper-parameters and input vectors.

Each estimator lists its parameters once in a table of :class:`Param` entries
and calls :func:`validate_params` from ``__init__``; inputs go through
:func:`as_vector` / :func:`as_matrix` before anything is stored.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .exceptions import (
    DimensionMismatchError,
    InvalidInputError,
    InvalidParameterError,
    NonFiniteInputError,
)

__all__ = ["Flag", "Options", "Param", "as_matrix", "as_vector", "check_dtype", "validate_params"]


@dataclass(frozen=True, slots=True)
class Param:
    """A numeric parameter: its type and its allowed interval.

    ``low_open`` / ``high_open`` make an end of the interval exclusive.
    """

    kind: type
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def check(self, name: str, value: Any) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise InvalidParameterError(f"{name} must be a number, got {value!r}")
        if self.kind is int and not float(value).is_integer():
            raise InvalidParameterError(f"{name} must be an integer, got {value!r}")
        if not math.isfinite(float(value)):
            raise InvalidParameterError(f"{name} must be finite, got {value!r}")
        low, high = self.low, self.high
        if low is not None and (value <= low if self.low_open else value < low):
            op = ">" if self.low_open else ">="
            raise InvalidParameterError(f"{name} must be {op} {low}, got {value!r}")
        if high is not None and (value >= high if self.high_open else value > high):
            op = "<" if self.high_open else "<="
            raise InvalidParameterError(f"{name} must be {op} {high}, got {value!r}")


@dataclass(frozen=True, slots=True)
class Options:
    """A parameter that takes one of a few named values."""

    choices: tuple[str, ...]

    def check(self, name: str, value: Any) -> None:
        if value not in self.choices:
            raise InvalidParameterError(
                f"{name} must be one of {', '.join(map(repr, self.choices))}; got {value!r}"
            )


@dataclass(frozen=True, slots=True)
class Flag:
    """A boolean switch."""

    def check(self, name: str, value: Any) -> None:
        if not isinstance(value, (bool, np.bool_)):
            raise InvalidParameterError(f"{name} must be True or False, got {value!r}")


def validate_params(table: Mapping[str, Param | Options | Flag], values: Mapping[str, Any]) -> None:
    """Check every named value against its entry of ``table``."""
    for name, rule in table.items():
        rule.check(name, values[name])


def check_dtype(dtype: Any) -> np.dtype[np.floating[Any]]:
    """Return ``dtype`` as a numpy float32/float64 dtype, or raise."""
    try:
        dt = np.dtype(dtype)
    except TypeError as exc:
        raise InvalidParameterError(f"dtype must be float32 or float64, got {dtype!r}") from exc
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise InvalidParameterError(f"dtype must be float32 or float64, got {dt}")
    return dt  # type: ignore[no-any-return]  # numpy's dtype() is typed as Any here


def as_vector(x: Any, dim: int | None, dtype: np.dtype[Any]) -> NDArray[Any]:
    """Validate one feature vector and return it as a contiguous array of ``dtype``.

    Raises :class:`DimensionMismatchError` for a wrong shape or length and
    :class:`NonFiniteInputError` for NaN/inf. The caller's array is never modified.
    """
    try:
        arr = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"feature vector is not numeric: {exc}") from exc
    if arr.dtype.kind not in "biuf":
        raise InvalidInputError(f"feature vector must be numeric, got dtype {arr.dtype}")
    if arr.ndim != 1:
        raise DimensionMismatchError(f"feature vector must be 1-D, got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise DimensionMismatchError("feature vector is empty")
    if dim is not None and arr.shape[0] != dim:
        raise DimensionMismatchError(
            f"feature vector has {arr.shape[0]} dimensions, this stream has {dim}"
        )
    with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf
        out = np.ascontiguousarray(arr, dtype=dtype)
    if not np.isfinite(out).all():
        raise NonFiniteInputError("feature vector holds NaN or infinity (or overflows the dtype)")
    return out


def as_matrix(X: Any, dtype: Any, what: str = "feature matrix") -> NDArray[Any]:
    """Validate an ``(n, d)`` matrix (n >= 1, d >= 1, finite); ``what`` names it in errors."""
    arr = np.asarray(X)
    if arr.dtype.kind not in "biuf":
        raise InvalidInputError(f"{what} must be numeric, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise DimensionMismatchError(f"{what} must be (n, d) with n, d >= 1, got {arr.shape}")
    with np.errstate(over="ignore"):
        out = np.ascontiguousarray(arr, dtype=dtype)
    if not np.isfinite(out).all():
        raise NonFiniteInputError(f"{what} holds NaN or infinity (or overflows the dtype)")
    return out
