"""Settings that derive a value from the machine."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from app.settings import Settings


def test_feature_workers_default_to_the_cpus_the_server_may_use(
    tmp_path: Path, clean_env: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 2, 5})
    assert Settings(data_dir=tmp_path).feature_processes == 3
    assert Settings(data_dir=tmp_path, feature_workers=1).feature_processes == 1
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: set(range(64)))
    assert Settings(data_dir=tmp_path).feature_processes == 8  # ~300 MiB each
    monkeypatch.setenv("OSCL_FEATURE_WORKERS", "4")
    assert Settings(data_dir=tmp_path).feature_processes == 4
    with pytest.raises(ValidationError, match="feature_workers"):
        Settings(data_dir=tmp_path, feature_workers=0)
