"""The server's feature processes end when the server is killed.

A ``ProcessPoolExecutor`` worker that has coded a crop does not notice its parent's
SIGKILL (or the OOM killer) by itself: it stayed, idle for good with its
dictionaries, beside multiprocessing's resource tracker (every live test that killed a
server with raw input left two such processes). The pool's initializer starts
:func:`app.services.features._exit_with_parent`, which ends it instead.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

_SERVER = """
import sys, time
import numpy as np
from app.services.features import FeatureService
from app.settings import Settings

svc = FeatureService(Settings(feature_workers=1, data_dir=sys.argv[1]))
points = np.random.default_rng(0).normal(size=(300, 4)).astype(np.float32)
svc.lidar(points).result()  # a crop coded: the worker is past its start-up
print(*svc._pool._processes, flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"  # a zombie has exited (an init that does not reap keeps it)


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads process states from /proc")
def test_a_feature_process_ends_soon_after_the_server_is_killed(tmp_path: Path) -> None:
    server = subprocess.Popen(
        [sys.executable, "-c", _SERVER, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    assert server.stdout is not None
    with server.stdout:
        workers = [int(p) for p in server.stdout.readline().split()]
    assert len(workers) == 1
    server.send_signal(signal.SIGKILL)
    server.wait()
    try:
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.1)
        assert not any(_alive(p) for p in workers), "a feature process outlived its server"
    finally:
        for p in workers:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
