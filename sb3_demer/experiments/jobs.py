"""Run an experiment's training jobs, several at a time in separate processes, under one progress bar.

Each job is ``fn(*args, queue=..., job=i)``; it reports its step count through :class:`ProgressReporter`
(at most one message per half second, and at the end of every rollout).  Worker processes are spawned (no forked torch state) and each
should set one torch thread: two processes with several threads each on a 2-core machine run many times slower.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from sb3_demer.progress import progress_bar as progress_bar_for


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


def run_jobs(fn: Callable[..., Any], jobs: Sequence[tuple], totals: Sequence[int], workers: int,
             progress_bar: bool, desc: str) -> list[Any]:
    """``[fn(*args, queue=q, job=i) for i, args in enumerate(jobs)]``, ``workers`` at a time.

    :param totals: steps of each job, for the progress bar
    :param workers: processes (1: run in this process, without a queue: each job shows its own bar)
    """
    if workers <= 1:
        return [fn(*args) for args in jobs]
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    manager = ctx.Manager()
    queue = manager.Queue()
    done = [0] * len(jobs)
    with ctx.Pool(min(workers, len(jobs))) as pool, progress_bar_for(sum(totals), progress_bar, "step", desc) as bar:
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
    manager.shutdown()
    return results
