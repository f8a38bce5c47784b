"""Settings that derive a value from the machine."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from app import settings as settings_module
from app.settings import Settings, usable_cpus


@pytest.fixture
def cpus(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """Three CPUs in the affinity mask; the returned path stands for cgroup v2's cpu.max
    (absent at first), and ``tmp_path / "v1"`` for cgroup v1's cpu folder."""
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 2, 5})
    cpu_max = tmp_path / "cpu.max"
    monkeypatch.setattr(settings_module, "CGROUP_CPU_MAX", cpu_max)
    monkeypatch.setattr(settings_module, "CGROUP_V1_CPU", tmp_path / "v1")
    return cpu_max


def test_feature_workers_default_to_the_cpus_the_server_may_use(
    tmp_path: Path, clean_env: None, monkeypatch: pytest.MonkeyPatch, cpus: Path
) -> None:
    assert Settings(data_dir=tmp_path).feature_processes == 3
    assert Settings(data_dir=tmp_path, feature_workers=1).feature_processes == 1
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: set(range(64)))
    assert Settings(data_dir=tmp_path).feature_processes == 8  # ~300 MiB each
    monkeypatch.setenv("OSCL_FEATURE_WORKERS", "4")
    assert Settings(data_dir=tmp_path).feature_processes == 4
    with pytest.raises(ValidationError, match="feature_workers"):
        Settings(data_dir=tmp_path, feature_workers=0)


def test_a_container_cpu_quota_lowers_the_count(cpus: Path) -> None:
    assert usable_cpus() == 3  # no cgroup file
    cpus.write_text("max 100000\n")
    assert usable_cpus() == 3
    cpus.write_text("150000 100000\n")  # 1.5 CPUs: two processes can use them
    assert usable_cpus() == 2
    cpus.write_text("50000 100000\n")
    assert usable_cpus() == 1
    cpus.write_text("800000 100000\n")  # more quota than CPUs
    assert usable_cpus() == 3
    cpus.write_text("garbage\n")
    assert usable_cpus() == 3
    cpus.write_text("100000 0\n")  # a period of 0 is not a quota
    assert usable_cpus() == 3


def test_a_cgroup_v1_quota_is_read_too(cpus: Path) -> None:
    v1 = cpus.parent / "v1"
    v1.mkdir()
    (v1 / "cpu.cfs_period_us").write_text("100000\n")
    (v1 / "cpu.cfs_quota_us").write_text("-1\n")
    assert usable_cpus() == 3
    (v1 / "cpu.cfs_quota_us").write_text("100000\n")
    assert usable_cpus() == 1
    cpus.write_text("max 100000\n")  # v2 wins where both exist
    assert usable_cpus() == 3


def test_without_an_affinity_mask_the_cpu_count_is_used(
    monkeypatch: pytest.MonkeyPatch, cpus: Path
) -> None:
    monkeypatch.delattr("os.sched_getaffinity")
    monkeypatch.setattr("os.cpu_count", lambda: 6)
    assert usable_cpus() == 6
    monkeypatch.setattr("os.cpu_count", lambda: None)
    assert usable_cpus() == 1


def test_the_cache_dir_follows_xdg_unless_set(
    tmp_path: Path, clean_env: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert Settings(data_dir=tmp_path).cache_dir == tmp_path / "xdg" / "oscl"
    monkeypatch.setenv("XDG_CACHE_HOME", "")  # empty is unset (XDG base directories)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert Settings(data_dir=tmp_path).cache_dir == tmp_path / "home" / ".cache" / "oscl"
    monkeypatch.setenv("OSCL_CACHE_DIR", str(tmp_path / "mine"))
    assert Settings(data_dir=tmp_path).cache_dir == tmp_path / "mine"
