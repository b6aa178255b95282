"""Run an experiment's training jobs, several at a time in separate processes, under one progress bar.

Each job is ``fn(*args, queue=..., job=i)``; it reports its step count through :class:`ProgressReporter`
(at most one message per half second, and at the end of every rollout).  Worker processes are spawned (no forked
torch state) and each should set one torch thread: two processes with several threads each on a 2-core machine run
many times slower.  ``engine="ray"`` runs the same jobs as Ray tasks of one CPU each instead, on this machine or on
a cluster (the ``[ray]`` extra; :mod:`sb3_demer.tune` for searches).
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from sb3_demer.progress import progress_bar as progress_bar_for

RAY_MISSING = ("Ray Tune is not installed; it comes with the optional extra: pip install -e \".[ray]\" (or pip "
               "install \"sb3-demer[ray]\")")


def require_ray() -> Any:
    """The ``ray`` module, or an ``ImportError`` naming the extra that installs it."""
    try:
        import ray
        from ray import tune  # noqa: F401
    except ImportError as err:
        raise ImportError(RAY_MISSING) from err
    return ray


class ProgressReporter(BaseCallback):
    """Sends a job's step count to the parent process: at the end of each rollout, and from ``on_step`` at most
    every ``interval`` seconds (SUP calls it once per epoch, an adversarial agent once per simulated step).

    :param queue: the parent's queue
    :param job: this job's index
    :param interval: seconds between messages sent from ``on_step``
    """

    def __init__(self, queue: Any, job: int, interval: float = 0.5) -> None:
        super().__init__()
        self.queue, self.job, self.last, self.interval, self.sent_at = queue, job, -1, interval, 0.0

    def _on_step(self) -> bool:
        if time.monotonic() - self.sent_at >= self.interval:
            self._send()
        return True

    def _on_rollout_end(self) -> None:
        self._send()

    def _on_training_end(self) -> None:
        self._send()

    def _send(self) -> None:
        self.sent_at = time.monotonic()
        if self.model.num_timesteps != self.last:
            self.last = self.model.num_timesteps
            self.queue.put((self.job, self.last))


#: where :func:`run_jobs` runs jobs
ENGINES = ("process", "ray")


def run_jobs(fn: Callable[..., Any], jobs: Sequence[tuple], totals: Sequence[int], workers: int,
             progress_bar: bool, desc: str, engine: str = "process", address: str | None = None) -> list[Any]:
    """``[fn(*args, queue=q, job=i) for i, args in enumerate(jobs)]``, ``workers`` at a time.

    :param totals: steps of each job, for the progress bar
    :param workers: processes (1: run in this process, without a queue: each job shows its own bar); with Ray: at
        most this many jobs at once on this machine (a cluster runs as many as its CPUs allow)
    :param engine: ``"process"`` (worker processes of this machine) or ``"ray"`` (Ray tasks of one CPU each)
    :param address: with Ray, an existing cluster (``None``: Ray starts in-process on this machine)
    """
    if engine not in ENGINES:
        raise ValueError(f"engine: expected one of {ENGINES}, found {engine!r}")
    if engine == "ray":
        return _run_ray(fn, jobs, totals, workers, progress_bar, desc, address)
    if workers <= 1:
        return [fn(*args) for args in jobs]
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    manager = ctx.Manager()
    pool = ctx.Pool(min(workers, len(jobs)), initializer=_worker_init)
    # SIGTERM (kill, timeout, a scheduler) becomes an exception here, so that the workers are stopped with us
    # instead of being re-parented and running on; Ctrl-C already arrives as KeyboardInterrupt.
    previous = signal.signal(signal.SIGTERM, _terminated) if threading.current_thread() is threading.main_thread() \
        else None
    pending: list[Any] = []
    try:
        queue = manager.Queue()
        done = [0] * len(jobs)
        with progress_bar_for(sum(totals), progress_bar, "step", desc) as bar:
            pending = [pool.apply_async(fn, args, {"queue": queue, "job": i}) for i, args in enumerate(jobs)]
            while not all(p.ready() for p in pending):
                time.sleep(0.5)
                while not queue.empty():
                    job, steps = queue.get()
                    bar.update(max(0, steps - done[job]))
                    done[job] = max(done[job], steps)
                for i, p in enumerate(pending):
                    if p.ready() and done[i] < totals[i]:  # a job that stopped early (SUP) counts as complete
                        bar.update(totals[i] - done[i])
                        done[i] = totals[i]
            results = [p.get() for p in pending]
        pool.close()  # close and join (not terminate): the workers exit cleanly and leak no semaphores
        return results
    except BaseException as err:
        finished = sum(p.ready() for p in pending)
        pool.terminate()
        print(f"{desc}: stopped ({type(err).__name__}) with {finished} of {len(jobs)} jobs finished; the workers were "
              "stopped; what finished jobs saved is kept", file=sys.stderr)
        raise
    finally:
        pool.join()
        manager.shutdown()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run_ray(fn: Callable[..., Any], jobs: Sequence[tuple], totals: Sequence[int], workers: int,
             progress_bar: bool, desc: str, address: str | None) -> list[Any]:
    """The jobs as Ray tasks of one CPU each (one torch thread), their progress through a Ray queue."""

    ray = require_ray()
    from ray.util.queue import Queue

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else max(1, workers), include_dashboard=False,
                 logging_level="ERROR")
    refs: list[Any] = []
    try:
        queue = Queue()
        task = ray.remote(num_cpus=1, max_retries=1)(fn)
        refs = [task.remote(*args, queue=queue, job=i) for i, args in enumerate(jobs)]
        index = {ref: i for i, ref in enumerate(refs)}
        done, pending = [0] * len(jobs), list(refs)
        with progress_bar_for(sum(totals), progress_bar, "step", desc) as bar:
            while pending:
                ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.5)
                while not queue.empty():
                    job, steps = queue.get()
                    bar.update(max(0, steps - done[job]))
                    done[job] = max(done[job], steps)
                for ref in ready:  # a job that stopped early (SUP) counts as complete
                    i = index[ref]
                    bar.update(max(0, totals[i] - done[i]))
                    done[i] = max(done[i], totals[i])
        return ray.get(refs)
    except BaseException as err:
        for ref in refs:
            ray.cancel(ref, force=True)
        print(f"{desc}: stopped ({type(err).__name__}); the Ray tasks were cancelled; what finished jobs saved is "
              "kept", file=sys.stderr)
        raise
    finally:
        if started:
            ray.shutdown()


def _worker_init() -> None:
    """In each worker: SIGTERM (the pool's terminate) exits through the interpreter's shutdown, so that what a job
    holds (e.g. a progress bar's lock) is released instead of being reported as leaked."""
    signal.signal(signal.SIGTERM, _terminated)


class Terminated(SystemExit):
    """Raised in the parent process when it receives SIGTERM while jobs run (exit status 128 + 15)."""


def _terminated(signum: int, frame: Any) -> None:
    raise Terminated(128 + signum)
