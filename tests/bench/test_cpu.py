"""bench.cpu: the CPU of a bench's processes, a worker started in between included."""

from __future__ import annotations

import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor

from bench import cpu


def _burn(seconds: float) -> float:
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass
    return time.process_time()


def test_a_worker_started_between_two_snapshots_counts_under_its_parent() -> None:
    before = cpu.snapshot()
    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
    try:
        assert pool.submit(_burn, 0.4).result(timeout=60) >= 0.4
        spent = cpu.diff(before, cpu.snapshot())  # the worker is still up
    finally:
        pool.shutdown()
    assert 0.4 <= spent["bench worker"] < 5.0, spent
    assert "python" not in spent and spent["bench"] >= 0.0
