"""A one-trajectory ``gymnasium.Env`` view of a batched ``VecEnv`` (for ``check_env`` and for users who need one)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv


class SingleEnvView(gym.Env):
    """Exposes a ``VecEnv`` with ``num_envs == 1`` as a ``gymnasium.Env``.

    The end of a simulated trajectory is a time limit, so it is reported as ``truncated=True`` with the
    terminal observation (not the auto-reset one) as ``obs``.

    .. code-block:: python

        from gymnasium.utils.env_checker import check_env
        check_env(SingleEnvView(vec_env))

    :param venv: a vectorised env with exactly one sub-env
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, venv: VecEnv) -> None:
        if venv.num_envs != 1:
            raise ValueError(f"venv: expected num_envs == 1, found {venv.num_envs}")
        self.venv = venv
        self.observation_space = venv.observation_space
        self.action_space = venv.action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.venv.seed(seed)
        return self.venv.reset()[0], {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, rewards, dones, infos = self.venv.step(np.asarray(action, dtype=np.float32)[None])
        info = dict(infos[0])
        if dones[0]:
            obs = info.pop("terminal_observation")[None]
            truncated = bool(info.pop("TimeLimit.truncated", True))
            return obs[0], float(rewards[0]), False, truncated, info
        return obs[0], float(rewards[0]), False, False, info
