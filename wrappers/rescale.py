"""A ``VecEnv`` wrapper that lets an agent act in ``[-1, 1]`` on an env whose actions are a bounded box.

SB3's Gaussian policies start with unit standard deviation around zero, so a box such as ``[5, 40] x [0, 40]``
(order target, bonus) is explored far too narrowly unless the agent acts in ``[-1, 1]`` (SB3's advice on action
spaces).  This is the batched counterpart of ``gymnasium.wrappers.RescaleAction``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn


def from_unit(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """``[-1, 1]`` actions (clipped) -> the box ``[low, high]``, affinely."""
    a = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
    return (low + 0.5 * (a + 1.0) * (high - low)).astype(np.float32)


def around_base(actions: np.ndarray, base: np.ndarray, scale: np.ndarray, low: np.ndarray,
                high: np.ndarray) -> np.ndarray:
    """``[-1, 1]`` actions (clipped) -> ``base + scale * a``, clipped to the box ``[low, high]``."""
    a = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
    return np.clip(np.asarray(base, np.float64) + scale * a, low, high).astype(np.float32)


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
        return from_unit(actions, self.low, self.high)

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(self.to_env(actions))

    def step_wait(self) -> VecEnvStepReturn:
        return self.venv.step_wait()

    def reset(self) -> VecEnvObs:
        return self.venv.reset()


class VecResidualAction(VecEnvWrapper):
    """Actions in ``[-1, 1]^d`` are bounded adjustments of a base policy: ``base(obs) + scale * a``, clipped to the box.

    A platform that knows its existing policy can keep a new one near the programs its logs contain, where a
    rebuilt world was fitted, instead of letting the agent roam the whole action box (where a simulator is
    extrapolating and can be exploited).

    :param venv: an env with a bounded ``Box`` action space whose observations are raw (unnormalised)
    :param base: batched ``obs (n, obs_dim) -> actions (n, act_dim)`` in the env's units
    :param scale: the largest adjustment per action dimension
    """

    def __init__(self, venv: VecEnv, base: Any, scale: Any) -> None:
        space = venv.action_space
        if not isinstance(space, spaces.Box) or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"venv: expected a bounded Box action space, found {space}")
        if not callable(base):
            raise TypeError(f"base: expected a callable obs -> actions, found {base!r}")
        self.scale = np.broadcast_to(np.asarray(scale, np.float64), space.shape).copy()
        if not (np.isfinite(self.scale).all() and (self.scale > 0).all()):
            raise ValueError(f"scale: expected positive finite adjustments, found {self.scale.tolist()}")
        self.base, self.low, self.high = base, space.low.astype(np.float64), space.high.astype(np.float64)
        super().__init__(venv, action_space=spaces.Box(-1.0, 1.0, shape=space.shape, dtype=np.float32))
        self._obs: np.ndarray | None = None

    def to_env(self, actions: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``[-1, 1]`` actions (clipped) at raw observations ``obs`` -> the wrapped env's units."""
        return around_base(actions, self.base(obs), self.scale, self.low, self.high)

    def step_async(self, actions: np.ndarray) -> None:
        assert self._obs is not None, "reset() must be called before step()"
        self.venv.step_async(self.to_env(actions, self._obs))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        self._obs = np.asarray(obs)
        return obs, rewards, dones, infos

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self._obs = np.asarray(obs)
        return obs
