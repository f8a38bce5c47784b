"""The worker's extraction process (``app.worker.run.ExtractionProcess``), no broker.

A process that dies in the middle of a job (here SIGKILLed while it waits, in the job,
on a file that never comes) is a :class:`Crashed` for that job, and the next job gets a
fresh process; the worker itself goes on. What the worker does with the crashed job
(given back, then a 422 after the second delivery) is tested on RabbitMQ in
``tests/integration/test_worker_pool.py``.
"""

from __future__ import annotations

import asyncio
import os
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.worker.extract import REFUSED
from app.worker.protocol import encode_job
from app.worker.run import Crashed, ExtractionProcess

pytestmark = pytest.mark.slow  # two process starts (numba's imports)


async def _collect(ep: ExtractionProcess, body: bytes, headers: dict[str, Any], crops: int) -> Any:
    return [r async for r in ep.run(body, headers, crops, 30.0)]


def test_a_process_that_dies_mid_job_is_a_crash_and_the_next_job_gets_a_new_one(
    tmp_path: Path,
) -> None:
    fifo = tmp_path / "dictionaries.npz"
    os.mkfifo(fifo)
    points = {"points": np.zeros((4, 3), np.float32)}
    body, headers = encode_job([("a", "lidar", points)], str(fifo), "0" * 64, 0.2)
    ep = ExtractionProcess()
    try:
        opened: dict[str, int] = {}

        def kill_once_in_the_job() -> None:
            # Returns once the process has opened the FIFO to read it: it is in the job.
            opened["fd"] = os.open(fifo, os.O_WRONLY)
            assert ep._proc is not None
            assert ep._proc.pid is not None
            opened["pid"] = ep._proc.pid
            os.kill(ep._proc.pid, signal.SIGKILL)

        killer = threading.Thread(target=kill_once_in_the_job)
        killer.start()
        with pytest.raises(Crashed, match=r"died \(exit code -9\)"):
            asyncio.run(_collect(ep, body, headers, 1))
        killer.join(30)
        os.close(opened["fd"])
        assert ep.starts == 1
        assert ep._proc is None, "the dead process is forgotten"

        # The next job: a new process, which answers it (a malformed job: a 422).
        answers = asyncio.run(_collect(ep, b"\x00" * 3, headers, 1))
        assert ep.starts == 2
        assert ep._proc is not None
        assert ep._proc.pid != opened["pid"]
        [(status, message, loads, ms, stamps)] = answers
        assert (status, loads, ms, stamps) == (REFUSED, 0, 0.0, ())
        assert "a malformed job" in message
    finally:
        ep.close()
