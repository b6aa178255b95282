"""Run an experiment's training jobs, several at a time in separate processes, under one progress bar.

Each job is ``fn(*args, queue=..., job=i)``; it reports its step count through :class:`ProgressReporter`
(one message per rollout, or per epoch for SUP).  Worker processes are spawned (no forked torch state) and each
should set one torch thread: two processes with several threads each on a 2-core machine run many times slower.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from sb3_demer.progress import progress_bar as progress_bar_for


def iteration_steps(method: str, n_generator_steps: int, n_envs: int, horizon: int) -> int:
    """Simulated steps of one reconstruction iteration, as the trainer's ``steps_per_iteration`` counts them.

    ``K`` generator steps x learning agents x ``N`` trajectories x ``T`` steps; GAIL learns one agent, the others
    two (SUP simulates nothing: its budget counts logged samples instead).
    """
    return n_generator_steps * (1 if method == "GAIL" else 2) * n_envs * horizon


class ProgressReporter(BaseCallback):
    """Sends a job's step count to the parent process (after each rollout; after each epoch for SUP)."""

    def __init__(self, queue: Any, job: int) -> None:
        super().__init__()
        self.queue, self.job, self.last = queue, job, -1

    def _on_step(self) -> bool:
        from sb3_demer.baselines import SUP

        if isinstance(self.model, SUP):
            self._send()
        return True

    def _on_rollout_end(self) -> None:
        self._send()

    def _send(self) -> None:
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
