"""Feature extraction on the RabbitMQ worker pool, over real HTTP and a real broker.

Live ``oscl serve`` processes with ``OSCL_BROKER_URL`` and ``oscl worker`` processes
share a queue of their own (a fresh name per test) on the RabbitMQ at
``127.0.0.1:5672`` (guest/guest). Without a reachable RabbitMQ these tests are
skipped, unless ``OSCL_REQUIRE_RABBITMQ=1`` (CI), where they fail.

* Two workers turn the robots' RGB-D PNGs and point clouds into exactly the offline
  features (the equality of ``test_raw_input.py``), one set of dictionaries loaded
  once per worker, and a replaced dictionaries file is used without a restart.
  A robot's posts are inserted in the order they arrived, whatever order the
  workers finish them in.
* A worker SIGKILLed mid-job: the job is delivered again and the object
  acknowledged (and stored) exactly once.
* A full queue: 503 with ``Retry-After``. The broker unreachable: posts get 503
  (those waiting too) and nothing that was acknowledged is lost; once it is back,
  posts are taken again.
* A crafted point cloud that runs past the job time limit on two deliveries ends as
  a 422 for that object, and the worker serves the next one.
* A worker finds the server's dictionaries by their digest (its own copy at another
  path, its store); one without them answers 500 naming the digest, not retried.
* A worker's extraction process killed alone mid-job: the worker lives on, the job is
  delivered again (and stored once); killed on both deliveries, the object is a 422.
* SIGTERM: the running job is finished, answered and acknowledged, no new job is taken
  (the next one stays queued for another worker), and the worker exits 0.
* A worker cut off from the broker reconnects by itself and codes what was queued.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import io
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx
import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from app.services.remote import POLL_EVERY_S
from oscl_core.features.hmp import HMPDictionaries
from oscl_core.features.pipeline import FeatureExtractor
from tests.support.api import OBJECTS, ok

from .conftest import REPO, Backend, Live, LiveServer
from .test_raw_input import (  # noqa: F401 - the module's dictionaries fixture
    _lidar_objects,
    _reference,
    _rgbd_objects,
    dictionaries,
)

pytestmark = pytest.mark.slow

T = TypeVar("T")
BROKER = "amqp://guest:guest@127.0.0.1:5672/"
WAIT_S = 120.0


# ------------------------------------------------------------------ the broker
def _run_async(coro: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run`` on a thread of its own: the browser tests' Playwright keeps an
    event loop running in the main thread for the rest of the session."""
    out: list[T] = []
    err: list[BaseException] = []

    def target() -> None:
        try:
            out.append(asyncio.run(coro))
        except BaseException as exc:
            err.append(exc)

    t = threading.Thread(target=target)
    t.start()
    t.join()
    if err:
        raise err[0]
    return out[0]


def _rabbitmq_unreachable() -> str | None:
    import aio_pika

    async def probe() -> None:
        connection = await aio_pika.connect(BROKER, timeout=5)
        await connection.close()

    try:
        _run_async(probe())
    except Exception as exc:
        return (
            f"RabbitMQ at 127.0.0.1:5672 (guest/guest) is unreachable: {type(exc).__name__}: {exc}"
        )
    return None


@pytest.fixture(scope="module")
def rabbitmq() -> str:
    reason = _rabbitmq_unreachable()
    if reason is not None:
        if os.environ.get("OSCL_REQUIRE_RABBITMQ") == "1":
            pytest.fail(f"OSCL_REQUIRE_RABBITMQ=1 but {reason}")
        pytest.skip(reason)
    return BROKER


def _queue_depths(name: str) -> tuple[int, int]:
    """(ready jobs in the queue, in its dead-letter queue); (0, 0) before they exist."""
    import aio_pika

    async def depths() -> tuple[int, int]:
        connection = await aio_pika.connect(BROKER, timeout=5)
        try:
            channel = await connection.channel()
            q = await channel.declare_queue(name, passive=True)
            d = await channel.declare_queue(f"{name}.dead", passive=True)
            return (
                int(q.declaration_result.message_count or 0),
                int(d.declaration_result.message_count or 0),
            )
        finally:
            await connection.close()

    try:
        return _run_async(depths())
    except aio_pika.exceptions.ChannelNotFoundEntity:
        return 0, 0


def _delete_queues(name: str) -> None:
    import aio_pika

    async def delete() -> None:
        connection = await aio_pika.connect(BROKER, timeout=5)
        try:
            channel = await connection.channel()
            for q in (name, f"{name}.dead"):
                await channel.queue_delete(q)
        finally:
            await connection.close()

    with contextlib.suppress(Exception):
        _run_async(delete())


@pytest.fixture
def queue(rabbitmq: str) -> Iterator[str]:
    name = f"oscl.test.{secrets.token_hex(6)}"
    yield name
    _delete_queues(name)


# ------------------------------------------------------------------ workers
class Worker:
    """One ``oscl worker`` subprocess (its own process group) logging to a file."""

    def __init__(self, log: Path, env: dict[str, str]) -> None:
        self.log = log
        with log.open("wb") as fh:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "app.cli", "worker"],
                cwd=REPO,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=fh,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.wait_for("worker ready")

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def count(self, needle: str) -> int:
        return self.text().count(needle)

    def wait_for(self, needle: str, times: int = 1, timeout: float = WAIT_S) -> None:
        deadline = time.monotonic() + timeout
        while self.count(needle) < times:
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"oscl worker exited with {self.proc.returncode}:\n{self.text()}"
                )
            if time.monotonic() > deadline:
                raise AssertionError(f"the worker never logged {needle!r} x{times}:\n{self.text()}")
            time.sleep(0.05)

    def extraction_pid(self, starts: int) -> int:
        """The pid of the worker's ``starts``-th extraction process, once it has started."""
        needle = "extraction process started"
        self.wait_for(needle, starts)
        line = [ln for ln in self.text().splitlines() if needle in ln][starts - 1]
        return int(line.split(" pid=")[1].split()[0])

    def kill9(self) -> None:
        """SIGKILL the worker and its extraction process, no goodbye to the broker."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(30)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.kill9()


class Pool:
    """A test's workers on its queue; all SIGKILLed at teardown."""

    def __init__(self, root: Path, queue: str, **settings: str) -> None:
        self.root = root
        base = {k: v for k, v in os.environ.items() if not k.startswith("OSCL_")}
        self.env = {
            **base,
            "OSCL_BROKER_URL": BROKER,
            "OSCL_BROKER_QUEUE": queue,
            "OSCL_LOG_FORMAT": "text",
            "OSCL_LOG_LEVEL": "INFO",
            **{f"OSCL_{k.upper()}": v for k, v in settings.items()},
        }
        self.workers: list[Worker] = []

    def start(self) -> Worker:
        w = Worker(self.root / f"worker-{len(self.workers) + 1}.log", self.env)
        self.workers.append(w)
        return w

    def close(self) -> None:
        for w in self.workers:
            w.close()


@pytest.fixture
def pool(tmp_path: Path, queue: str) -> Iterator[Callable[..., Pool]]:
    made: list[Pool] = []

    def make(**settings: str) -> Pool:
        p = Pool(tmp_path, queue, **settings)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    holder = Live(Backend("sqlite"), tmp_path)
    try:
        yield holder
    finally:
        for s in holder.servers:
            s.close()


def _server(live: Live, queue: str, path: Path, **settings: str) -> LiveServer:
    base = {"broker_url": BROKER, "broker_queue": queue, "dictionaries": str(path)}
    return live.server(sqlite=True, **{**base, **settings})


# --------------------------------------------------------------- the inputs
def _sphere(n: int, seed: int = 5) -> np.ndarray:
    """``n`` points all around the sensor: a range image of the whole sphere (slow)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return (v * rng.uniform(2.0, 30.0, (n, 1))).astype(np.float32)


def _cloud_doc(points: np.ndarray, stream: str, ref: str) -> dict[str, Any]:
    raw = np.ascontiguousarray(points, dtype="<f4").tobytes()
    return {
        "points_f32": base64.b64encode(raw).decode(),
        "point_fields": points.shape[1],
        "stream": stream,
        "source_ref": ref,
    }


def _post_later(
    server: LiveServer, key: str, doc: dict[str, Any], done: dict[str, Any]
) -> threading.Thread:
    def post() -> None:
        with httpx.Client(base_url=server.url, headers={"X-API-Key": key}, timeout=WAIT_S) as c:
            try:
                r = c.post(OBJECTS, json=doc)
                done["status"], done["body"] = r.status_code, r.json()
            except httpx.HTTPError as exc:
                done["error"] = exc
            done["at"] = time.monotonic()

    t = threading.Thread(target=post)
    t.start()
    return t


def _objects(server: LiveServer, key: str, stream: str) -> list[dict[str, Any]]:
    with server.robot(key) as c:
        data: list[dict[str, Any]] = ok(c.get(OBJECTS, params={"stream": stream, "limit": 500}))[
            "data"
        ]
        return data


# -------------------------------------------------------------------- tests
def test_two_workers_cluster_raw_input_as_the_offline_features(
    live: Live,
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811 - the fixture imported above
    tmp_path: Path,
) -> None:
    # A copy the test replaces later (the fixture's file is the module's).
    dict_path = tmp_path / "dictionaries.npz"
    shutil.copy(dictionaries, dict_path)
    workers = pool()
    a, b = workers.start(), workers.start()
    server = _server(live, queue, dict_path)
    key = server.add_key("robot")
    server.start()
    lidar, rgbd = _lidar_objects(), _rgbd_objects()
    acked: dict[str, list[dict[str, Any]]] = {"lidar": [], "rgbd": []}
    with server.robot(key) as robot:
        for doc, _ in lidar:
            acked["lidar"].append(ok(robot.post(OBJECTS, json=doc), 201))
        # RGB-D in batches of 4: the two workers finish a batch's jobs in any order.
        docs = [doc for doc, _ in rgbd]
        for i in range(0, len(docs), 4):
            body = ok(robot.post(f"{OBJECTS}/batch", json={"objects": docs[i : i + 4]}), 201)
            acked["rgbd"].extend(body["data"])
        listed = {
            name: ok(robot.get(OBJECTS, params={"stream": name, "limit": 500}))["data"]
            for name in acked
        }

    fx = FeatureExtractor(HMPDictionaries.load(dict_path))
    with threadpool_limits(1):
        offline = {
            "lidar": [fx.lidar(points) for _, points in lidar],
            "rgbd": [fx.rgbd(*crop) for _, crop in rgbd],
        }
    for name, acks in acked.items():
        assert [a["vertex"] for a in acks] == list(range(len(acks)))
        vertex_of = {a["id"]: a["vertex"] for a in acks}
        after, final = _reference(offline[name])
        got = [(a["role"], vertex_of[a["cluster"]]) for a in acks]
        assert got == after, f"stream {name}: the pool clustered other features"
        by_vertex = sorted(listed[name], key=lambda o: o["vertex"])
        assert [vertex_of[o["cluster"]] for o in by_vertex] == final
    # Both workers took jobs; each loaded the dictionaries once for all of them.
    for w in (a, b):
        assert w.count("job done") > 0, w.text()
        assert "dictionary_loads=2" not in w.text()

    # A new dictionaries file (the same shapes, other atoms): used without a restart.
    with np.load(dict_path) as z:
        arrays = {k: z[k] for k in z.files}
    for k in arrays:
        if k.endswith("_first"):
            arrays[k] = arrays[k][:, ::-1].copy()
    replacement = tmp_path / "new.npz"
    np.savez(replacement, **arrays)
    os.replace(replacement, dict_path)
    doc, crop = rgbd[3]
    with server.robot(key) as robot:
        for _ in range(2):  # both workers (round robin) see a job with the new digest
            ok(robot.post(OBJECTS, json={**doc, "stream": "rgbd-new"}), 201)
    new = FeatureExtractor(HMPDictionaries.load(dict_path))
    with threadpool_limits(1):
        x_new, x_old = new.rgbd(*crop), offline["rgbd"][3]
    assert not np.allclose(x_new, x_old)
    assert sum(w.count("dictionary_loads=2") for w in (a, b)) >= 1
    # Both posts got the same (new) feature: the second is the first's satellite.
    stored = _objects(server, key, "rgbd-new")
    roles = [o["role"] for o in sorted(stored, key=lambda o: o["vertex"])]
    assert roles == ["center", "satellite"]

    # Order: a slow post, then a fast one from the same robot once the slow one is on a
    # worker; the other worker finishes the fast one first, yet it is inserted second.
    started = a.count("job started") + b.count("job started")
    done_before = [w.count("job done") for w in (a, b)]
    slow: dict[str, Any] = {}
    t = _post_later(server, key, _cloud_doc(_sphere(150_000), "order", "slow"), slow)

    def a_or_b() -> int:
        return a.count("job started") + b.count("job started") - started

    deadline = time.monotonic() + WAIT_S
    while a_or_b() < 1 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert a_or_b() == 1, "the slow job never started"
    # Posted after the slow one reached a worker; coded at once by the other worker.
    _, points = _lidar_objects()[0]
    with server.robot(key) as robot:
        fast = ok(robot.post(OBJECTS, json=_cloud_doc(points, "order", "fast")), 201)
        fast_at = time.monotonic()
    t.join(WAIT_S)
    assert slow.get("status") == 201, slow
    assert (slow["body"]["vertex"], fast["vertex"]) == (0, 1)
    assert slow["at"] <= fast_at, "the fast post was answered before the earlier slow one"
    # Each worker did one of the two jobs: the fast one was not queued behind the slow one.
    assert [w.count("job done") - n for w, n in zip((a, b), done_before, strict=True)] == [1, 1]


def test_a_worker_killed_mid_job_the_job_is_delivered_again_and_stored_once(
    live: Live,
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    workers = pool()
    first = workers.start()
    server = _server(live, queue, dictionaries)
    key = server.add_key("robot")
    server.start()
    points = _sphere(150_000)
    done: dict[str, Any] = {}
    t = _post_later(server, key, _cloud_doc(points, "kill", "k-1"), done)
    first.wait_for("job started")
    first.kill9()
    assert "job done" not in first.text()
    second = workers.start()
    t.join(WAIT_S)
    assert done.get("status") == 201, done
    second.wait_for("job done")
    assert "delivery=2" in second.text(), second.text()
    stored = _objects(server, key, "kill")
    assert [(o["id"], o["source_ref"]) for o in stored] == [(done["body"]["id"], "k-1")]
    assert _queue_depths(queue) == (0, 0)
    # The feature is the one computed offline: the same cloud again is its satellite.
    with server.robot(key) as robot:
        again = ok(robot.post(OBJECTS, json=_cloud_doc(points, "kill", "k-2")), 201)
    assert (again["role"], again["cluster"]) == ("satellite", done["body"]["id"])
    assert len(_objects(server, key, "kill")) == 2


class _Proxy:
    """A TCP relay on loopback to RabbitMQ: the broker, as far as a server can tell."""

    def __init__(self, port: int = 0) -> None:
        self._listener = socket.create_server(("127.0.0.1", port))
        self.port = self._listener.getsockname()[1]
        self._socks: list[socket.socket] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", 5672))
            except OSError:
                client.close()
                continue
            with self._lock:
                self._socks += [client, upstream]
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(src, dst), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
            src.close()

    def close(self) -> None:
        # shutdown() wakes the thread blocked in accept(); close() alone would not,
        # and the socket would go on listening.
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)
        self._listener.close()
        with self._lock:
            for s in self._socks:
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()
            self._socks.clear()


def _healthz_broker(client: Any, until: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
    """``/healthz``'s ``feature_broker`` once ``until`` holds (the server polls the broker
    every POLL_EVERY_S); the process itself stays ``ok`` throughout."""
    deadline = time.monotonic() + WAIT_S
    while True:
        r = client.get("/healthz")
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "ok", r.text
        broker: dict[str, Any] = r.json()["feature_broker"]
        if until(broker) or time.monotonic() > deadline:
            return broker
        time.sleep(0.1)


def test_a_full_queue_or_the_broker_down_503_and_nothing_acknowledged_is_lost(
    live: Live,
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    proxy = _Proxy()
    port = proxy.port
    url = f"amqp://guest:guest@127.0.0.1:{port}/"
    server = _server(live, queue, dictionaries, broker_url=url, broker_max_queue="2")
    key = server.add_key("robot")
    server.start()
    lidar = [
        _cloud_doc(points, "down", f"d-{i}") for i, (_, points) in enumerate(_lidar_objects()[:8])
    ]
    workers = pool()
    workers.start()
    acked = []
    with server.robot(key) as robot:
        for doc in lidar[:3]:
            acked.append(ok(robot.post(OBJECTS, json=doc), 201))
        broker = _healthz_broker(robot, lambda b: (b["workers"] or 0) >= 1)
        assert (broker["status"], broker["queue"]) == ("ok", queue), broker
        # With no worker, two posts wait in the queue: it is full (the bound is 2).
        workers.close()
        waiting: list[dict[str, Any]] = [{}, {}]
        threads = [_post_later(server, key, lidar[3 + k], waiting[k]) for k in range(2)]
        deadline = time.monotonic() + WAIT_S
        while _queue_depths(queue)[0] < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(2 * POLL_EVERY_S)  # the server's view of the depth
        r = robot.post(OBJECTS, json=lidar[5])
        assert r.status_code == 503, r.text
        assert "bound is 2" in r.json()["detail"], r.text
        assert int(r.headers["Retry-After"]) >= 1
        # The broker goes away: the waiting posts and a new one get 503.
        proxy.close()
        for t in threads:
            t.join(WAIT_S)
        assert [w.get("status") for w in waiting] == [503, 503], waiting
        r = robot.post(OBJECTS, json=lidar[5])
        assert r.status_code == 503, r.text
        assert "broker" in r.json()["detail"], r.text
        broker = _healthz_broker(robot, lambda b: b["status"] == "unreachable")
        assert "broker" in broker["problem"], broker  # and the process is still "ok"
        assert int(r.headers["Retry-After"]) >= 1
        # Objects with a feature vector need no broker.
        ok(robot.post(OBJECTS, json={"features": [1.0, 2.0], "stream": "vectors"}), 201)
        # The broker back (at the same address): once a worker has drained the two
        # orphaned jobs (their replies are dropped), posts are taken again.
        proxy = _Proxy(port)
        workers.start()
        try:
            deadline = time.monotonic() + WAIT_S
            while True:
                r = robot.post(OBJECTS, json=lidar[6])
                if r.status_code == 201 or time.monotonic() > deadline:
                    break
                assert r.status_code == 503, r.text
                time.sleep(0.5)
            acked.append(ok(r, 201))
        finally:
            proxy.close()
    stored = _objects(server, key, "down")
    assert [o["source_ref"] for o in stored] == [a["source_ref"] for a in acked]
    assert [o["vertex"] for o in stored] == [0, 1, 2, 3]
    assert _queue_depths(queue) == (0, 0)


def test_a_crop_that_crashes_extraction_twice_ends_as_a_422(
    live: Live,
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    # A full-sphere cloud at 0.1°: a 3600 × 1800 range image, seconds of coding,
    # beyond the worker's 1 s time limit on both deliveries.
    workers = pool(job_time_limit_s="1")
    w = workers.start()
    server = _server(live, queue, dictionaries, resolution_deg="0.1")
    key = server.add_key("robot")
    server.start()
    with server.robot(key) as robot:
        r = robot.post(OBJECTS, json=_cloud_doc(_sphere(150_000), "poison", "p-1"))
        assert r.status_code == 422, r.text
        assert "crashed a feature worker twice" in r.json()["detail"]
        assert w.count("job crashed its extraction process") == 2, w.text()
        assert _queue_depths(queue) == (0, 0), "the poison job is still queued"
        # The worker goes on with the next object.
        _, points = _lidar_objects()[0]
        ok(robot.post(OBJECTS, json=_cloud_doc(points, "poison", "p-2")), 201)
    assert [o["source_ref"] for o in _objects(server, key, "poison")] == ["p-2"]


def test_a_worker_finds_the_servers_dictionaries_by_digest_or_refuses_naming_them(
    live: Live,
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
    tmp_path: Path,
) -> None:
    """A worker with a copy of the server's set at another path serves its jobs. With other
    bytes at the server's path (same size and time: the server keeps its digest), a worker
    without a copy answers 500 naming the digest and where to put the file, and the job is
    not given back; once the file is in that worker's store by digest, it serves."""
    with np.load(dictionaries) as z:
        arrays = {k: z[k] for k in z.files}
    server_file = tmp_path / "server" / "d.npz"
    server_file.parent.mkdir()
    np.savez(server_file, **arrays)  # uncompressed: another set of these shapes, same size
    digest = hashlib.sha256(server_file.read_bytes()).hexdigest()
    copy = tmp_path / "worker-1" / "mine.npz"
    copy.parent.mkdir()
    shutil.copy(server_file, copy)
    first = pool(dictionaries=str(copy), cache_dir=str(tmp_path / "cache-1")).start()
    assert f"{copy} ({digest[:12]}" in first.text(), "the worker names its own sets"
    server = _server(live, queue, server_file)
    key = server.add_key("robot")
    server.start()
    _, points = _lidar_objects()[0]
    with server.robot(key) as robot:
        ok(robot.post(OBJECTS, json=_cloud_doc(points, "digest", "d-1")), 201)
    first.kill9()

    other = {k: v[:, ::-1].copy() if k.endswith("_first") else v for k, v in arrays.items()}
    buf = io.BytesIO()
    np.savez(buf, **other)
    st = server_file.stat()
    assert len(buf.getvalue()) == st.st_size
    with server_file.open("r+b") as fh:
        fh.write(buf.getvalue())
    os.utime(server_file, ns=(st.st_atime_ns, st.st_mtime_ns))
    store = tmp_path / "cache-2" / "dictionaries"
    second = pool(cache_dir=str(tmp_path / "cache-2")).start()
    with server.robot(key) as robot:
        r = robot.post(OBJECTS, json=_cloud_doc(points, "digest", "d-2"))
        assert r.status_code == 500, r.text
        said = r.json()["detail"]
        assert f"has not the server's dictionaries (SHA-256 {digest[:12]}" in said
        assert f"{server_file.resolve()} on this worker is not the server's" in said
        assert str(store / f"{digest}.npz") in said
        assert second.count("job refused: this worker has not the server's dictionaries") == 1
        assert _queue_depths(queue) == (0, 0), "the refused job was given back"
        store.mkdir(parents=True)
        shutil.copy(copy, store / f"{digest}.npz")
        ok(robot.post(OBJECTS, json=_cloud_doc(points, "digest", "d-3")), 201)
    assert [o["source_ref"] for o in _objects(server, key, "digest")] == ["d-1", "d-3"]


def test_a_queue_of_that_name_declared_otherwise_is_a_503_naming_it(
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    import aio_pika

    from app.errors import Unavailable
    from app.services.remote import RemoteFeatureService
    from app.settings import Settings

    async def classic() -> None:
        connection = await aio_pika.connect(BROKER, timeout=5)
        try:
            await (await connection.channel()).declare_queue(queue, durable=True)
        finally:
            await connection.close()

    _run_async(classic())
    svc = RemoteFeatureService(
        Settings(broker_url=BROKER, broker_queue=queue, dictionaries=dictionaries)
    )
    try:
        _, points = _lidar_objects()[0]
        with pytest.raises(Unavailable, match=f"cannot use the queue '{queue}'"):
            svc.lidar(points).result(WAIT_S)
    finally:
        svc.close()


# ------------------------------------------------------- jobs of several crops
def _send_job(
    queue: str,
    crops: list[tuple[str, str, dict[str, np.ndarray]]],
    dict_path: Path,
    resolution: float,
    until: Callable[[dict[str, list[tuple[int, bytes]]]], bool],
) -> dict[str, list[tuple[int, bytes]]]:
    """Queue one job of ``crops`` as a server does, and collect its replies (per crop id:
    (status, body or error) in arrival order) until ``until`` holds or WAIT_S passed."""
    import aio_pika

    from app.worker.protocol import encode_job, job_queue_arguments

    digest = hashlib.sha256(dict_path.read_bytes()).hexdigest()
    body, headers = encode_job(crops, str(dict_path), digest, resolution)

    async def run() -> dict[str, list[tuple[int, bytes]]]:
        got: dict[str, list[tuple[int, bytes]]] = {c[0]: [] for c in crops}
        connection = await aio_pika.connect(BROKER, timeout=5)
        try:
            channel = await connection.channel(publisher_confirms=True)
            await channel.declare_queue(queue, durable=True, arguments=job_queue_arguments(queue))
            reply = await channel.declare_queue(exclusive=True, auto_delete=True)
            changed = asyncio.Event()

            async def on_reply(m: Any) -> None:
                status = int(m.headers["status"])
                got[m.correlation_id].append(
                    (status, m.body if status == 200 else str(m.headers["error"]).encode())
                )
                changed.set()

            await reply.consume(on_reply, no_ack=True)
            await channel.default_exchange.publish(
                aio_pika.Message(
                    body,
                    headers=headers,
                    correlation_id="job-1",
                    reply_to=reply.name,
                    delivery_mode=aio_pika.DeliveryMode.PERSISTENT,
                    expiration=WAIT_S,
                ),
                routing_key=queue,
            )
            deadline = time.monotonic() + WAIT_S
            while not until(got) and time.monotonic() < deadline:
                changed.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(changed.wait(), 1.0)
            await asyncio.sleep(0.5)  # a late extra reply would show here
        finally:
            await connection.close()
        return got

    return _run_async(run())


def _kitti_crops(n: int) -> list[np.ndarray]:
    return [points for _, points in _lidar_objects()[:n]]


def test_a_job_of_several_crops_with_a_poison_one_fails_that_crop_only(
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    """[fine, poison, fine] in one job: the job crashes twice (the time limit), is split
    into one job per crop, and only the poison crop ends as a 422 (after two crashes
    of its own); its neighbours get their features, equal to the offline ones."""
    w = pool(job_time_limit_s="1").start()
    a, c = _kitti_crops(2)
    crops = [
        ("fine-a", "lidar", {"points": a}),
        ("poison", "lidar", {"points": _sphere(150_000)}),
        ("fine-c", "lidar", {"points": c}),
    ]
    got = _send_job(
        queue,
        crops,
        dictionaries,
        0.1,
        until=lambda g: bool(g["poison"] and g["fine-c"]),
    )
    assert [s for s, _ in got["poison"]] == [422], got["poison"]
    assert "crashed a feature worker twice" in got["poison"][0][1].decode()
    fx = FeatureExtractor(HMPDictionaries.load(dictionaries), resolution_deg=0.1)
    with threadpool_limits(1):
        offline = {"fine-a": fx.lidar(a), "fine-c": fx.lidar(c)}
    for name, x in offline.items():
        # fine-a was answered on each delivery before the crash, and once more alone.
        assert got[name], name
        for status, feature in got[name]:
            assert status == 200
            assert np.array_equal(np.frombuffer(feature, "<f4"), x.astype(np.float32)), name
    assert len(got["fine-c"]) == 1, "fine-c came after the poison crop: only its own job"
    text = w.text()
    assert text.count("job crashed its extraction process") == 4, text
    assert text.count("is split into one job per crop") == 1, text
    assert text.count("poison job answered with 422") == 1, text
    assert _queue_depths(queue) == (0, 0)


def test_a_worker_killed_mid_way_through_a_job_of_several_crops(
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    """SIGKILL during the job's second crop: the job is delivered again to another
    worker, which answers every crop (the first one again: the server takes one reply
    per crop, ``test_a_second_reply_resolves_nothing``), and nothing stays queued."""
    workers = pool()
    first = workers.start()
    a, c = _kitti_crops(2)
    crops = [
        ("a", "lidar", {"points": a}),
        ("slow", "lidar", {"points": _sphere(150_000)}),
        ("c", "lidar", {"points": c}),
    ]
    killed: dict[str, Any] = {}

    def kill_then_restart() -> None:
        first.wait_for("job started")
        time.sleep(0.3)  # in the slow crop
        first.kill9()
        killed["second"] = workers.start()

    t = threading.Thread(target=kill_then_restart)
    t.start()
    got = _send_job(queue, crops, dictionaries, 0.2, until=lambda g: all(g.values()))
    t.join(WAIT_S)
    assert [s for s, _ in got["slow"]] == [200], got
    assert [s for s, _ in got["c"]] == [200], got
    assert {s for s, _ in got["a"]} == {200}
    assert "job done" not in first.text()
    second = killed["second"]
    second.wait_for("job done")
    assert "delivery=2" in second.text(), second.text()
    assert "crops=3" in second.text(), second.text()
    assert _queue_depths(queue) == (0, 0)


def test_crops_that_wait_for_a_busy_worker_leave_together_and_come_back_each_its_own(
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    """One worker, busy for seconds with a slow crop: the crops posted meanwhile wait in
    the server and leave in fewer jobs than crops (one job in flight per worker, one
    more ahead); each gets its own feature, the offline one."""
    from app.services.remote import AHEAD, RemoteFeatureService
    from app.settings import Settings
    from app.worker.protocol import MAX_CROPS

    pool().start()
    svc = RemoteFeatureService(
        Settings(broker_url=BROKER, broker_queue=queue, dictionaries=dictionaries)
    )
    clouds = [_sphere(150_000), *_kitti_crops(9)]
    try:
        futures = [svc.lidar(points) for points in clouds]
        got = [f.result(WAIT_S) for f in futures]
        sizes = list(svc.job_crops)
    finally:
        svc.close()
    assert sum(sizes) == len(clouds)
    assert max(sizes) <= MAX_CROPS
    # Before the slow crop is answered at most 1 + AHEAD jobs leave; the rest together.
    assert len(sizes) <= 1 + AHEAD + 1, sizes
    fx = FeatureExtractor(HMPDictionaries.load(dictionaries))
    with threadpool_limits(1):
        for x, points in zip(got, clouds, strict=True):
            assert np.array_equal(x, fx.lidar(points).astype(np.float32))


# ------------------------------------------- the extraction process, SIGTERM
def test_an_extraction_process_that_dies_alone_the_worker_lives_on(
    live: Live,
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    """SIGKILL the extraction process alone in the middle of a job: the worker logs the
    crash, gives the job back, takes it again (delivery 2) in a new process and the
    object is stored once. Killed on both deliveries: a 422 for that object, and the
    same worker serves the next one."""
    w = pool().start()
    server = _server(live, queue, dictionaries, resolution_deg="0.1")  # seconds a crop
    key = server.add_key("robot")
    server.start()
    slow = _sphere(150_000)
    done: dict[str, Any] = {}
    t = _post_later(server, key, _cloud_doc(slow, "crash", "c-1"), done)
    w.wait_for("job started")
    pid = w.extraction_pid(1)
    time.sleep(0.5)
    os.kill(pid, signal.SIGKILL)
    w.wait_for("job crashed its extraction process")
    t.join(WAIT_S)
    assert done.get("status") == 201, done
    assert w.proc.poll() is None, "the worker died with its extraction process"
    text = w.text()
    assert "delivery=2" in text.split("job crashed its extraction process")[1], text
    assert "died (exit code -9)" in text, text
    assert w.count("job done") == 1, text
    assert [o["source_ref"] for o in _objects(server, key, "crash")] == ["c-1"]
    assert _queue_depths(queue) == (0, 0)

    # Both deliveries crash: the delivery limit ends it as a 422, not a loop.
    t = _post_later(server, key, _cloud_doc(slow, "crash", "c-2"), done)
    for delivery in (1, 2):  # process 2 took the job; process 3 its second delivery
        w.wait_for("job started", 2 + delivery)
        pid = w.extraction_pid(1 + delivery)
        time.sleep(0.5)  # the job is in the process (it codes for seconds)
        os.kill(pid, signal.SIGKILL)
        w.wait_for("job crashed its extraction process", 1 + delivery)
    t.join(WAIT_S)
    assert done.get("status") == 422, done
    assert "crashed a feature worker twice" in done["body"]["detail"]
    assert w.proc.poll() is None
    assert _queue_depths(queue) == (0, 0), "the poison job is still queued"
    _, points = _lidar_objects()[0]
    with server.robot(key) as robot:
        ok(robot.post(OBJECTS, json=_cloud_doc(points, "crash", "c-3")), 201)
    assert [o["source_ref"] for o in _objects(server, key, "crash")] == ["c-1", "c-3"]


def test_sigterm_finishes_the_running_job_takes_no_other_and_exits_0(
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    """Two jobs queued, SIGTERM while the first is coded: its feature comes back (the
    offline one) and it is acknowledged, the second is not taken (it stays queued, no
    second "job started"), the worker exits 0; another worker then serves the second."""
    from app.services.remote import RemoteFeatureService
    from app.settings import Settings

    workers = pool()
    first = workers.start()
    svc = RemoteFeatureService(
        Settings(broker_url=BROKER, broker_queue=queue, dictionaries=dictionaries)
    )
    slow, (fast,) = _sphere(150_000), _kitti_crops(1)
    try:
        running = svc.lidar(slow)
        first.wait_for("job started")
        queued = svc.lidar(fast)
        deadline = time.monotonic() + WAIT_S
        while _queue_depths(queue)[0] < 1:  # the second job waits in the broker
            assert time.monotonic() < deadline, "the second job was never queued"
            time.sleep(0.05)
        assert "job done" not in first.text(), "the slow job was not slow enough"
        first.proc.send_signal(signal.SIGTERM)
        assert first.proc.wait(WAIT_S) == 0, first.text()
        feature = running.result(0)  # answered before the worker exited
        text = first.text()
        assert text.count("job started") == 1, text
        assert text.count("job done") == 1, text
        assert "worker stopping" in text, text
        assert "worker stopped jobs_done=1" in text, text
        assert not queued.done()
        assert _queue_depths(queue) == (1, 0), "the running job was not acknowledged"
        workers.start()
        other = queued.result(WAIT_S)
    finally:
        svc.close()
    fx = FeatureExtractor(HMPDictionaries.load(dictionaries))
    with threadpool_limits(1):
        assert np.array_equal(feature, fx.lidar(slow).astype(np.float32))
        assert np.array_equal(other, fx.lidar(fast).astype(np.float32))
    assert _queue_depths(queue) == (0, 0)


def test_a_worker_that_loses_the_broker_takes_jobs_again_once_it_is_back(
    pool: Callable[..., Pool],
    queue: str,
    dictionaries: Path,  # noqa: F811
) -> None:
    """The worker reaches RabbitMQ through a relay that is closed and opened again: the
    same process reconnects by itself and codes the job queued while it was away."""
    from app.services.remote import RemoteFeatureService
    from app.settings import Settings

    proxy = _Proxy()
    port = proxy.port
    w = pool(broker_url=f"amqp://guest:guest@127.0.0.1:{port}/").start()
    svc = RemoteFeatureService(
        Settings(broker_url=BROKER, broker_queue=queue, dictionaries=dictionaries)
    )
    a, b = _kitti_crops(2)
    try:
        first = svc.lidar(a).result(WAIT_S)
        w.wait_for("job done")
        time.sleep(0.5)  # its ack through the relay (else the job comes again: at least once)
        proxy.close()
        queued = svc.lidar(b)  # the server reaches the broker; no worker does
        deadline = time.monotonic() + WAIT_S
        while _queue_depths(queue)[0] < 1:
            assert time.monotonic() < deadline, "the job was never queued"
            time.sleep(0.05)
        time.sleep(1.0)
        assert not queued.done()
        assert w.proc.poll() is None, w.text()
        proxy = _Proxy(port)
        second = queued.result(WAIT_S)
    finally:
        proxy.close()
        svc.close()
    assert w.proc.poll() is None, w.text()
    assert w.count("worker ready") == 1, "the worker was started again"
    assert w.count("job done") == 2, w.text()
    fx = FeatureExtractor(HMPDictionaries.load(dictionaries))
    with threadpool_limits(1):
        assert np.array_equal(first, fx.lidar(a).astype(np.float32))
        assert np.array_equal(second, fx.lidar(b).astype(np.float32))
    assert _queue_depths(queue) == (0, 0)
