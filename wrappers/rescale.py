"""A ``VecEnv`` wrapper that lets an agent act in ``[-1, 1]`` on an env whose actions are a bounded box.

SB3's Gaussian policies start with unit standard deviation around zero, so a box such as ``[5, 40] x [0, 40]``
(order target, bonus) is explored far too narrowly unless the agent acts in ``[-1, 1]`` (SB3's advice on action
spaces).  This is the batched counterpart of ``gymnasium.wrappers.RescaleAction``.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn


class VecRescaleAction(VecEnvWrapper):
    """Actions in ``[-1, 1]^d`` are mapped affinely onto the wrapped env's finite ``Box`` action space.

    :param venv: an env with a bounded ``Box`` action space
    """

    def __init__(self, venv: VecEnv) -> None:
        space = venv.action_space
        if not isinstance(space, spaces.Box) or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"venv: expected a bounded Box action space, found {space}")
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)
        unit = spaces.Box(-1.0, 1.0, shape=space.shape, dtype=np.float32)
        super().__init__(venv, action_space=unit)

    def to_env(self, actions: np.ndarray) -> np.ndarray:
        """``[-1, 1]`` actions (clipped) -> the wrapped env's units."""
        a = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
        return (self.low + 0.5 * (a + 1.0) * (self.high - self.low)).astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(self.to_env(actions))

    def step_wait(self) -> VecEnvStepReturn:
        return self.venv.step_wait()

    def reset(self) -> VecEnvObs:
        return self.venv.reset()
