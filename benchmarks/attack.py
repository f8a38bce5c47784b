"""The outside attack of issue 15, replayed against a real ``oscl serve`` (run by hand).

    python benchmarks/attack.py                                   # SQLite
    python benchmarks/attack.py --postgres postgresql+psycopg://postgres@127.0.0.1:5432/test

Starts ``oscl serve`` (no ``--dev``) on a free port, as the other service benchmarks
do (``_live.start_server``), and runs, one after the other:

- finding 1: anonymous 60 MiB bodies of ``[[],[],…]`` to the routes that take a small
  JSON body (with a ``Content-Length``, and chunked);
- finding 3: 40 concurrent sign-ins with random names;
- finding 6: a robot's 60 MiB ``features`` list, 60 MiB ``points`` list, and a batch of
  3.6 M tiny objects.

For each it prints what the server answered and how fast (the slowest refusal, from
the first byte sent), the growth of the server's resident memory over its level
before the attack (sampled every 10 ms), and the worst ``/healthz`` latency seen by
another client polling it throughout. Targets: refused in ≤ 100 ms, RSS growth
≤ 100 MiB, ``/healthz`` ≤ 250 ms. With ``--postgres URL`` a fresh database is created
on that server for the run (and dropped after), beside the SQLite run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import secrets
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _live import API, BenchError, Server, rss_bytes, start_server

MiB = 2**20
TARGET_MS, TARGET_RSS_MIB, TARGET_HEALTHZ_MS = 100.0, 100.0, 250.0
BODY = 60 * MiB


# --------------------------------------------------------------------------- watching
def _poll_healthz(url: str, ready: Any, stop: Any, out: Any) -> None:
    """Another client: ``GET /healthz`` every 20 ms until ``stop``; sends the latencies.

    Run in its own process, so that the attacking threads of this one (and their GIL)
    cannot delay it: what it measures is the server.
    """
    seen: list[float] = []
    with httpx.Client(base_url=url, timeout=60.0) as c:
        c.get("/healthz")  # connected
        ready.set()
        while not stop.is_set():
            t0 = time.perf_counter()
            with contextlib.suppress(httpx.HTTPError):
                c.get("/healthz")
            seen.append(time.perf_counter() - t0)
            time.sleep(0.02)
    out.send(seen)


@dataclass
class Watch:
    """Samples the server's RSS (a thread) and another client's ``/healthz`` (a process)."""

    url: str
    pid: int
    rss: list[int] = field(default_factory=list)
    healthz_s: list[float] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)

    def _sample_rss(self) -> None:
        while not self._stop.is_set():
            r = rss_bytes(self.pid)
            if r is not None:
                self.rss.append(r)
            time.sleep(0.01)

    @contextlib.contextmanager
    def during(self) -> Iterator[Watch]:
        ctx = multiprocessing.get_context("spawn")
        ready, stop, (receive, send) = ctx.Event(), ctx.Event(), ctx.Pipe(duplex=False)
        poller = ctx.Process(target=_poll_healthz, args=(self.url, ready, stop, send), daemon=True)
        poller.start()
        if not ready.wait(60):
            raise BenchError("the /healthz poller did not start")
        sampler = threading.Thread(target=self._sample_rss, daemon=True)
        sampler.start()
        time.sleep(0.3)  # a baseline before the attack
        try:
            yield self
        finally:
            time.sleep(0.5)  # what the attack left behind
            self._stop.set()
            stop.set()
            self.healthz_s = receive.recv()
            poller.join()
            sampler.join()


# --------------------------------------------------------------------------- raw HTTP
def _send_raw(
    url: str, path: str, headers: dict[str, str], chunks: Iterator[bytes], chunked: bool
) -> tuple[int, float]:
    """POST a streamed body over a plain socket; (status, seconds to the status line).

    The body is sent from a thread while this one waits for the answer, as an
    attacker's client would: the server may answer (and close) long before the body ends.
    """
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)))
    lines = [f"POST {path} HTTP/1.1", f"Host: {host}:{port}", "Connection: close"]
    lines += [f"{k}: {v}" for k, v in headers.items()]
    if chunked:
        lines.append("Transfer-Encoding: chunked")
    head = ("\r\n".join(lines) + "\r\n\r\n").encode()

    def pump() -> None:
        with contextlib.suppress(OSError):
            sock.sendall(head)
            for c in chunks:
                sock.sendall(f"{len(c):x}\r\n".encode() + c + b"\r\n" if chunked else c)
            if chunked:
                sock.sendall(b"0\r\n\r\n")

    t0 = time.perf_counter()
    sender = threading.Thread(target=pump, daemon=True)
    sender.start()
    got = b""
    try:
        while b"\r\n" not in got:
            part = sock.recv(4096)
            if not part:
                break
            got += part
    except OSError:
        pass
    took = time.perf_counter() - t0
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)
    sock.close()
    sender.join(timeout=30)
    try:
        status = int(got.split(b" ", 2)[1])
    except (IndexError, ValueError):
        status = 0  # the connection ended without an answer
    return status, took


def _repeat(
    head: bytes, item: bytes, tail: bytes, total: int = BODY
) -> tuple[int, Callable[[], Iterator[bytes]]]:
    """(exact length, a generator of 64 KiB chunks) of ``head + item * k + tail``."""
    block = item * (65_536 // len(item))
    n = (total - len(head) - len(tail)) // len(block)

    def gen() -> Iterator[bytes]:
        yield head
        for _ in range(n):
            yield block
        yield tail

    return len(head) + n * len(block) + len(tail), gen


# --------------------------------------------------------------------------- scenarios
@dataclass
class Result:
    name: str
    statuses: Counter[int]
    slowest_ms: float
    rss_growth_mib: float
    healthz_worst_ms: float

    def ok(self) -> bool:
        return (
            self.slowest_ms <= TARGET_MS
            and self.rss_growth_mib <= TARGET_RSS_MIB
            and self.healthz_worst_ms <= TARGET_HEALTHZ_MS
        )


def _measure(server: Server, name: str, attack: Callable[[], list[tuple[int, float]]]) -> Result:
    assert server.process is not None
    w = Watch(server.url, server.process.pid)
    with w.during():
        base = max(w.rss) if w.rss else 0
        outcomes = attack()
    return Result(
        name,
        Counter(s for s, _ in outcomes),
        1000 * max(t for _, t in outcomes),
        (max(w.rss) - base) / MiB if w.rss else float("nan"),
        1000 * max(w.healthz_s) if w.healthz_s else float("nan"),
    )


def finding_1(server: Server) -> list[Result]:
    out = []
    length, gen = _repeat(b"[", b"[],", b"[]]")
    for path in (
        f"{API}/queries/1/answer",
        f"{API}/objects/1/label",
        f"{API}/users",
        f"{API}/keys",
    ):
        for chunked in (False, True):
            headers = {"Content-Type": "application/json"}
            if not chunked:
                headers["Content-Length"] = str(length)
            how = "chunked" if chunked else "Content-Length"
            out.append(
                _measure(
                    server,
                    f"1: anonymous 60 MiB [[],…] to {path.removeprefix(API)} ({how})",
                    lambda p=path, h=headers, c=chunked: [_send_raw(server.url, p, h, gen(), c)],
                )
            )
    return out


def finding_3(server: Server, n: int = 40) -> list[Result]:
    # One connection per attacker, opened before the clock starts.
    clients = [httpx.Client(base_url=server.url, timeout=120.0) for _ in range(n)]
    for c in clients:
        c.get("/healthz")
    go = threading.Barrier(n)

    def one(c: httpx.Client) -> tuple[int, float]:
        form = {"username": "u" + secrets.token_hex(6), "password": secrets.token_hex(8)}
        go.wait()
        t0 = time.perf_counter()
        r = c.post(f"{API}/auth/token", data=form)
        return r.status_code, time.perf_counter() - t0

    every: list[tuple[int, float]] = []

    def attack() -> list[tuple[int, float]]:
        with ThreadPoolExecutor(n) as pool:
            every.extend(pool.map(one, clients))
        # A checked name (401) takes one password check by design (and a refusal as
        # long, for the timing); the fast answer asked for is the 503 of the others.
        return [o for o in every if o[0] != 401] or every

    res = _measure(server, f"3: {n} concurrent sign-ins, random names", attack)
    res.statuses = Counter(s for s, _ in every)
    checked = [t for s, t in every if s == 401]
    if checked:
        res.name += f" (checked: {1000 * max(checked):.0f} ms)"
    for c in clients:
        c.close()
    return [res]


def finding_6(server: Server) -> list[Result]:
    assert server.api_key
    key = {"X-API-Key": server.api_key, "Content-Type": "application/json"}
    cases = [
        ("60 MiB features list", f"{API}/objects", _repeat(b'{"features": [', b"0,", b"0]}")),
        (
            "60 MiB points list",
            f"{API}/objects",
            _repeat(b'{"points": [', b"[0.5,0.5,0.5],", b"[0.5,0.5,0.5]]}"),
        ),
        (
            "batch of 3.6 M tiny objects",
            f"{API}/objects/batch",
            _repeat(b'{"objects": [', b'{"features":[0]},', b'{"features":[0]}]}'),
        ),
    ]
    out = []
    for name, path, (length, gen) in cases:
        headers = {**key, "Content-Length": str(length)}
        out.append(
            _measure(
                server,
                f"6: robot's {name}",
                lambda p=path, h=headers, g=gen: [_send_raw(server.url, p, h, g(), False)],
            )
        )
    return out


# --------------------------------------------------------------------------- the run
def _print(store: str, results: list[Result]) -> None:
    print(
        f"\n{store}: targets refused ≤ {TARGET_MS:.0f} ms, RSS ≤ +{TARGET_RSS_MIB:.0f} MiB, "
        f"/healthz ≤ {TARGET_HEALTHZ_MS:.0f} ms"
    )
    print(
        f"{'scenario':<62} {'answers':<16} {'slowest ms':>10} {'RSS +MiB':>9} "
        f"{'healthz ms':>10}  ok"
    )
    for r in results:
        answers = ", ".join(f"{n}×{s}" for s, n in sorted(r.statuses.items()))
        print(
            f"{r.name:<62} {answers:<16} {r.slowest_ms:>10.1f} {r.rss_growth_mib:>9.1f} "
            f"{r.healthz_worst_ms:>10.1f}  {'yes' if r.ok() else 'NO'}"
        )


def run(store: str, env: dict[str, str]) -> list[Result]:
    with start_server(env=env) as server:
        results = [*finding_1(server), *finding_3(server), *finding_6(server)]
    _print(store, results)
    return results


@contextlib.contextmanager
def fresh_database(url: str) -> Iterator[str]:
    """A new database on the PostgreSQL server of ``url``, dropped afterwards."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    base = make_url(url)
    name = f"oscl_attack_{secrets.token_hex(4)}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield base.set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--postgres", metavar="URL", help="also run against this PostgreSQL server")
    p.add_argument("--json", type=Path, help="write the results here")
    args = p.parse_args()
    everything: dict[str, Any] = {}
    try:
        everything["sqlite"] = run("SQLite", {})
        if args.postgres:
            with fresh_database(args.postgres) as url:
                everything["postgresql"] = run("PostgreSQL", {"OSCL_DATABASE_URL": url})
    except BenchError as exc:
        sys.exit(f"attack: {exc}")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    k: [r.__dict__ | {"statuses": dict(r.statuses)} for r in v]
                    for k, v in everything.items()
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
