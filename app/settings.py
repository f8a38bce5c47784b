"""Service settings: one pydantic-settings class, read from ``OSCL_*`` environment variables.

Every field can be set as ``OSCL_<FIELD>`` (``OSCL_DATABASE_URL``, ``OSCL_DEV``, …).
The core never reads the environment; only this module does (STYLE 11), the XDG
base-directory variable behind ``cache_dir``'s default included.
"""

from __future__ import annotations

import math
import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from oscl_core.evaluation.experiment import ExperimentConfig as _PAPER  # the learners' own defaults

__all__ = ["Settings", "get_settings"]


def _xdg_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/oscl``, or ``~/.cache/oscl`` where it is unset or empty."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "oscl"


class Settings(BaseSettings):
    """Configuration of one ``oscl serve`` process."""

    model_config = SettingsConfigDict(env_prefix="OSCL_", extra="ignore")

    data_dir: Path = Field(Path("oscl-data"), description="where the SQLite file lives")
    database_url: str | None = Field(
        None, description="SQLAlchemy URL; default sqlite:///<data_dir>/oscl.db"
    )
    dev: bool = Field(
        False,
        description="development mode: creates the account dev/dev and the robot key "
        "'oscl-dev-key' on start-up. Never use it on a network.",
    )

    # Learning. New streams get ``learner``: "active", the default learner (asks by
    # novelty within ``budget``, labels from the nearest answers), or "exemplar", the
    # paper's method; a stream keeps the learner and parameters it was created with.
    learner: Literal["active", "exemplar"] = "active"
    budget: float = Field(
        _PAPER.budget,
        gt=0,
        le=1,
        description="active: the share of a stream's objects to ask about",
    )
    # The clusterer (the paper's parameter names and defaults).
    kernel: Literal["icb", "cosine", "gaussian"] = "icb"
    xi: float = Field(_PAPER.xi, ge=0)
    sigma: float = Field(_PAPER.sigma, gt=0)
    omega: int = Field(_PAPER.omega, ge=1)
    q: float = Field(_PAPER.q, gt=0, le=1)
    tau: float = Field(_PAPER.tau_omega, ge=0)  # one τ for both schedules

    # Features computed by the server for RGB-D crops and point clouds.
    dictionaries: Path | None = Field(None, description="HMP dictionaries .npz (default set)")
    cache_dir: Path = Field(
        default_factory=_xdg_cache_dir,
        description="where the default HMP dictionaries are learned once and kept if the "
        "shipped app/data/hmp-default.npz is missing ($XDG_CACHE_HOME/oscl, else ~/.cache/oscl)",
    )
    resolution_deg: float = Field(0.2, gt=0, description="LiDAR range-image resolution")
    feature_workers: int | None = Field(
        None,
        ge=1,
        description="processes computing HMP features (default: one per CPU this server may "
        "use, at most 8; each holds about 300 MiB; RGB-D ingest went from 9.8 to 17.7 crops/s "
        "with 1 → 2 on two cores)",
    )
    # A distributed worker pool (``oscl worker``) instead of the local processes.
    broker_url: str | None = Field(
        None,
        description="AMQP URL of the RabbitMQ that feeds `oscl worker` processes "
        "(amqp://user:password@host:5672/vhost); unset: features are computed by this "
        "server's own processes and no broker is needed",
    )
    broker_queue: str = Field(
        "oscl.features",
        min_length=1,
        max_length=200,
        description="the durable job queue (a quorum queue; `<name>.dead` holds the jobs "
        "that crashed a worker twice until a worker answers them with a 422)",
    )
    broker_max_queue: int = Field(
        64,
        ge=1,
        description="jobs waiting or running (in the broker's queue, or this server's own "
        "unanswered ones) beyond which a raw object's post gets 503 with Retry-After",
    )
    job_time_limit_s: float = Field(
        60.0,
        gt=0,
        description="a worker's limit for one job; past it the job's process is killed and "
        "the job counts as having crashed the worker (twice: 422)",
    )
    broker_reply_timeout_s: float = Field(
        300.0,
        gt=0,
        description="how long a post waits for its features from the pool before a 503 "
        "(the job expires from the queue then too)",
    )
    max_image_pixels: int = Field(1_000_000, ge=1)
    max_points: int = Field(500_000, ge=1)

    # Limits and timing.
    max_body_bytes: int = Field(
        64 * 2**20, ge=1024, description="largest body of a robot's POST /objects[/batch]"
    )
    small_body_bytes: int = Field(
        16 * 2**10,
        ge=1024,
        description="largest body of every other route (answers, labels, accounts, sign-in)",
    )
    max_json_values: int = Field(
        3_000_000,
        ge=1000,
        description="most JSON values (numbers, strings, lists…) in one robot body, counted "
        "while it streams in: what parsing it may cost (~32 bytes of memory each)",
    )
    max_batch: int = Field(256, ge=1, description="objects per POST /objects/batch")
    max_dim: int = Field(200_000, ge=1, description="longest accepted feature vector")
    lease_s: float = Field(120.0, gt=0, description="how long a claimed query stays leased")
    token_ttl_s: float = Field(12 * 3600.0, gt=0, description="bearer token / session lifetime")
    writer_threads: int = Field(
        1,
        ge=1,
        description="threads of the clusterer's kernels; 1 keeps the other core for HTTP and "
        "the store (numba's parallel loops stall badly when the cores are shared)",
    )
    commit_batch: int = Field(
        512, ge=1, description="most commands the writer groups into one transaction"
    )
    sqlite_synchronous: Literal["FULL", "NORMAL"] = Field(
        "FULL", description="FULL survives power loss; NORMAL only process crashes"
    )
    ws_queue: int = Field(1000, ge=1, description="events buffered per WebSocket client")
    cookie_secure: bool = Field(
        False,
        description="always mark the session cookie Secure (it is anyway on a request that "
        "came over HTTPS, directly or from a trusted proxy)",
    )
    trusted_proxies: str = Field(
        "",
        description="comma-separated addresses (or networks) of reverse proxies whose "
        "X-Forwarded-For / X-Forwarded-Proto are believed; none by default",
    )
    sign_in_concurrency: int = Field(
        1,
        ge=1,
        description="password checks at once (Argon2id: 64 MiB and ~0.5 s of a core each); "
        "a sign-in that finds them all busy gets 503 with Retry-After at once",
    )
    sign_in_failures: int = Field(
        10, ge=1, description="failed sign-ins per account name per window, then 429"
    )
    sign_in_failures_per_address: int = Field(
        100, ge=1, description="failed sign-ins per client address per window, then 429"
    )
    sign_in_window_s: float = Field(300.0, gt=0, description="window of the sign-in throttle")
    ws_recheck_s: float = Field(
        15.0,
        gt=0,
        description="how often an open WebSocket's credential is checked again (expiry, "
        "changes made by another process); revocations made here close it at once",
    )

    # Roles (PostgreSQL only). "all": this one process is the whole service and owns the
    # whole store, as always (SQLite or PostgreSQL). "writer": owns streams through
    # per-stream leases (app.db.leases), applies their commands, serves no HTTP writes
    # of its own. "api": no graphs in memory; auth, validation, reads, pages, WebSocket;
    # each write is forwarded to its stream's owner through the store's inbox.
    role: Literal["all", "api", "writer"] = Field(
        "all",
        description="all (one process, the default), api or writer (PostgreSQL only: "
        "stateless API replicas in front of writers that own streams)",
    )
    stream_lease_s: float = Field(
        5.0,
        gt=0,
        description="a writer's lease on a stream lasts this long unless renewed; another "
        "writer takes a stream whose lease expired",
    )
    heartbeat_s: float = Field(
        1.0, gt=0, description="how often a writer renews its stream leases (role writer)"
    )
    import_chunk_rows: int = Field(
        1024, ge=1, description="most rows of a label import sent in one writer command"
    )
    import_slice_s: float = Field(
        0.2,
        ge=0,
        description="how long one writer command of a label import applies rows before it "
        "gives the writer back (posts and answers go first; the import's next command goes "
        "on): under the default learner a known label is an answer, one pass over the stream",
    )
    forward_timeout_s: float = Field(
        10.0,
        gt=0,
        description="how long an api process waits for a stream's owner to commit a "
        "forwarded write before answering 503 with Retry-After",
    )

    log_level: str = "INFO"
    log_format: Literal["json", "text"] = "json"

    @model_validator(mode="after")
    def _resolve(self) -> Settings:
        if self.database_url is None:
            self.database_url = f"sqlite:///{(self.data_dir / 'oscl.db').as_posix()}"
        if self.role != "all" and self.database_url.startswith("sqlite"):
            raise ValueError(
                f"role {self.role!r} needs PostgreSQL (OSCL_DATABASE_URL); "
                "an SQLite store is served by one process, role all"
            )
        if self.role == "writer" and self.heartbeat_s >= self.stream_lease_s:
            raise ValueError("heartbeat_s must be shorter than stream_lease_s")
        return self

    @property
    def url(self) -> str:
        assert self.database_url is not None  # set by the validator
        return self.database_url

    @property
    def proxies(self) -> list[str]:
        """``trusted_proxies`` as a list."""
        return [p.strip() for p in self.trusted_proxies.split(",") if p.strip()]

    @property
    def is_sqlite(self) -> bool:
        return self.url.startswith("sqlite")

    @property
    def feature_processes(self) -> int:
        """``feature_workers``, or one per CPU this process may use (:func:`usable_cpus`), ≤ 8."""
        return self.feature_workers or min(8, usable_cpus())


#: A container's CPU quota: cgroup v2's file ("max 100000" or "200000 100000"), and
#: cgroup v1's two ("-1" for none, then the period in µs).
CGROUP_CPU_MAX = Path("/sys/fs/cgroup/cpu.max")
CGROUP_V1_CPU = Path("/sys/fs/cgroup/cpu")


def _cpu_quota() -> float | None:
    """CPUs' worth of time this container may use per period; None if unlimited or unknown."""
    try:
        if CGROUP_CPU_MAX.exists():
            quota, period = CGROUP_CPU_MAX.read_text().split()[:2]
        else:
            quota = (CGROUP_V1_CPU / "cpu.cfs_quota_us").read_text().strip()
            period = (CGROUP_V1_CPU / "cpu.cfs_period_us").read_text().strip()
        if quota in ("max", "-1") or int(period) <= 0:
            return None
        return int(quota) / int(period)
    except (OSError, ValueError):  # no such files here, or ones we cannot read
        return None


def usable_cpus() -> int:
    """The CPUs this process may run on, lowered to a container's CPU quota if it has one.

    Only the quota of this process's own cgroup is read (not its parents', nor a
    systemd ``CPUQuota=`` set above it).
    """
    # Linux has the affinity mask (taskset, cpusets); elsewhere, all CPUs.
    affinity = getattr(os, "sched_getaffinity", None)
    n = len(affinity(0)) if affinity is not None else os.cpu_count() or 1
    quota = _cpu_quota()
    if quota is not None:
        n = min(n, max(1, math.ceil(quota)))
    return max(1, n)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (cached; tests build their own ``Settings``)."""
    return Settings()
