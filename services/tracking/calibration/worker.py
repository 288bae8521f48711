"""Where self-calibration refits run: in the step, on a thread, or in a worker process.

``inline``: the step that makes a refit due runs it (``OnlineChannelCalibrator.refit``),
so a run is deterministic; on a city-size site that step takes seconds. The live
service hands refits to a ``Refitter`` instead: the scheduler submits a copy of the
calibrator (``refit_job``) and a later step adopts the fit once it is ready.

A ``Refitter`` has one worker, started at the first refit: a thread (``"thread"``; the fit
shares the loop's GIL, which its large numpy operations release, so a step waits for it
in slices) or a process
(``"process"``, the default: spawned, not forked from a process that runs a bus, and
niced by ``nice``, 19 by default: on a busy machine the refit takes only the CPU the
platform leaves idle, so a refit on a city's sensors, seconds of a core, does not take
its time from the tracking loops; on a saturated machine a refit takes longer instead).
A worker that dies breaks its pool: the refit it ran fails, the pool is replaced (counted
``refit_worker_crashes``, logged) and the next refit starts a new worker. ``close`` stops
a worker process without waiting for the refit it runs (a thread finishes it).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import time
from collections import Counter
from concurrent.futures import (
    BrokenExecutor,
    Executor,
    Future,
    ProcessPoolExecutor,
    ThreadPoolExecutor,
)
from dataclasses import dataclass
from typing import Literal

from services.tracking.calibration.fit import ChannelFit
from services.tracking.calibration.online import OnlineChannelCalibrator

__all__ = ["REFIT_MODES", "Pending", "RefitMode", "Refitter", "Solved", "make_refitter"]

log = logging.getLogger("parkwise.tracking")

RefitMode = Literal["inline", "thread", "process"]
REFIT_MODES: tuple[RefitMode, ...] = ("inline", "thread", "process")
WORKER_NICE = 19  # the lowest priority: a refit takes what the platform leaves idle


@dataclass(frozen=True)
class Solved:
    """A refit's outcome: the fit (None: the data did not suffice) and its own time (s)."""

    fit: ChannelFit | None
    took_s: float


def solve(job: OnlineChannelCalibrator) -> Solved:
    """Run a refit job (``OnlineChannelCalibrator.refit_job``) where the refitter runs it."""
    t0 = time.perf_counter()
    fit = job.solve()
    return Solved(fit, time.perf_counter() - t0)


def _start_worker(nice: int) -> None:
    with contextlib.suppress(OSError):
        os.nice(nice)


@dataclass(frozen=True)
class Pending:
    """A refit submitted and not yet adopted."""

    future: Future[Solved]
    pool: Executor
    submitted_s: float  # perf_counter at submission

    def done(self) -> bool:
        """Whether its outcome is known (``Refitter.collect`` then returns at once)."""
        return self.future.done()


class Refitter:
    """Runs refits off the tracking loop, one at a time, in a thread or a process (module doc)."""

    def __init__(self, mode: Literal["thread", "process"] = "process", *, nice: int = WORKER_NICE):
        if mode not in ("thread", "process"):
            raise ValueError(f"a Refitter runs refits on a thread or a process, not {mode!r}")
        self.mode = mode
        self.nice = nice
        self.counters: Counter[str] = Counter()
        self._pool: Executor | None = None

    @property
    def started(self) -> bool:
        """Whether a worker is up (it starts at the first refit)."""
        return self._pool is not None

    def _executor(self) -> Executor:
        if self._pool is None:
            if self.mode == "thread":
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="parkwise-refit")
            else:
                self._pool = ProcessPoolExecutor(
                    1,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_start_worker,
                    initargs=(self.nice,),
                )
            self.counters["refit_workers_started"] += 1
        return self._pool

    def _broken(self, pool: Executor, exc: BaseException) -> None:
        """The worker of ``pool`` died: count it once, drop the pool (the next refit starts
        another)."""
        if pool is not self._pool:
            return  # already replaced
        self.counters["refit_worker_crashes"] += 1
        log.warning("refit worker died; starting another", extra={"error": repr(exc)})
        self._pool = None
        pool.shutdown(wait=False, cancel_futures=True)

    def submit(self, job: OnlineChannelCalibrator) -> Pending:
        """Start a refit of ``job`` (a ``refit_job``); ``collect`` its outcome once done."""
        pool = self._executor()
        try:
            future = pool.submit(solve, job)
        except BrokenExecutor as exc:  # died since the last refit
            self._broken(pool, exc)
            pool = self._executor()
            future = pool.submit(solve, job)
        self.counters["refits_submitted"] += 1
        return Pending(future, pool, time.perf_counter())

    def collect(self, pending: Pending) -> Solved | None:
        """The outcome of a done refit; None when it failed (counted, logged)."""
        try:
            solved = pending.future.result(timeout=0)
        except BrokenExecutor as exc:
            self.counters["refits_failed"] += 1
            self._broken(pending.pool, exc)
            return None
        except Exception:
            self.counters["refits_failed"] += 1
            log.exception("refit failed")
            return None
        self.counters["refits_done"] += 1
        return solved

    def close(self) -> None:
        """Stop the worker (module doc); a later refit starts another."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if isinstance(pool, ProcessPoolExecutor):  # a refit can be dropped: stop it now
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                with contextlib.suppress(OSError, AttributeError):
                    proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)  # the worker reaped
        else:
            pool.shutdown(wait=False, cancel_futures=True)


def make_refitter(mode: RefitMode) -> Refitter | None:
    """The refitter of a mode: None for ``inline`` (refits run in the step)."""
    return None if mode == "inline" else Refitter(mode)
