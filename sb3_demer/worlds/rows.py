"""What the ground-truth worlds share as response models: one hidden state per row, carried from call to call.

A simulator calls ``start_episodes(rows)`` when trajectories restart; the next call gives those rows a fresh state
(a new driver, a new user) and keeps the others'.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


class RowStates:
    """Per-row hidden states of a true world's response model.

    :param seed: seed of the world's randomness (:attr:`rng`)
    """

    def __init__(self, seed: int = 0) -> None:
        self.reset(seed)

    def reset(self, seed: int) -> None:
        """Restart the randomness from ``seed`` (e.g. to evaluate policies on common random numbers) and forget every
        row's state."""
        self.rng = np.random.default_rng(seed)
        self.state: dict[str, np.ndarray] | None = None
        self._restart = np.zeros(0, np.int64)  # rows whose episode restarts at the next call

    def start_episodes(self, rows: np.ndarray | None = None) -> None:
        """Rows ``rows`` (``None``: every row) start a new episode, from a fresh hidden state, at their next call."""
        if rows is None:
            self.state = None
        else:
            self._restart = np.union1d(self._restart, np.asarray(rows, np.int64))

    def states(self, n: int, fresh: Callable[[np.ndarray], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        """The states of ``n`` rows for this call: all fresh (``fresh(rows)`` for the row indices) at the first call or
        when the number of rows changes, else the kept ones with the restarted rows made fresh."""
        if self.state is None or next(iter(self.state.values())).shape[0] != n:
            self.state, self._restart = fresh(np.arange(n)), np.zeros(0, np.int64)
        elif self._restart.size:
            for k, v in fresh(self._restart).items():
                self.state[k][self._restart] = v
            self._restart = np.zeros(0, np.int64)
        return self.state
