"""Shared fixtures: where the team's shared data lives, and small helpers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
CONFORMANCE = SHARED / "conformance"


def conformance_stream(name: str) -> dict[str, np.ndarray]:
    """Arrays of ``shared/conformance/<name>.npz``; skips the test when absent."""
    path = CONFORMANCE / f"{name}.npz"
    if not path.exists():
        pytest.skip(f"conformance stream {path} is not present (shared/ is not beside the repo)")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def need(path: Path) -> Path:
    """``path``, or skip the test when the team's shared data is not there."""
    if not path.exists():
        pytest.skip(f"{path} is not present (shared/data is not beside the repo)")
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
