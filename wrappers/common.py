"""Types and checks shared by the simulators and by ``sb3_demer``; this package depends on no part of ``sb3_demer``.

``sb3_demer`` imports from here (never the other way), so the rebuilt worlds' central types live in one place:

* :data:`Transition` -- the user's predefined transition ``transition(obs, act_a, act_b) -> next_obs``;
* :data:`SimReward` -- the reward of an agent's simulator (the discriminator's, in normalised units);
* :data:`PlatformReward` -- the user's platform reward ``reward_fn(obs, act_a, act_b) -> (n,)``;
* :class:`WorldSpec` -- what a simulator needs to know of the logged data (``sb3_demer.data.DataSpec`` is one).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy

#: ``transition(obs, act_a, act_b) -> next_obs``, batched numpy arrays in raw units
#: (``(n, obs_dim)``, ``(n, act_a_dim)``, ``(n, act_b_dim)`` -> ``(n, obs_dim)``).
Transition = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: ``reward(obs_n, act_a_n, act_b_n | None) -> (n,)`` in normalised units (``None``: the platform task).
SimReward = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"], np.ndarray]
#: ``reward_fn(obs, act_a, act_b) -> (n,)``, batched, raw units: the platform's objective in a rebuilt world.
PlatformReward = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: ``sample(x_n, generator) -> actions_n``: the other agent's batched actions (normalised units).
Sampler = Callable[[np.ndarray, "th.Generator | None"], np.ndarray]


class _Norm(Protocol):
    def normalize(self, x: np.ndarray) -> np.ndarray: ...

    def denormalize(self, x: np.ndarray) -> np.ndarray: ...


class WorldSpec(Protocol):
    """What the simulators read of the logged data: dimensions, start states, lengths, normalisers, ranges."""

    obs_dim: int
    act_a_dim: int
    act_b_dim: int
    init_obs: np.ndarray
    lengths: np.ndarray
    obs_norm: _Norm
    act_a_norm: _Norm
    act_b_norm: _Norm
    act_a_low: np.ndarray
    act_a_high: np.ndarray
    act_b_low: np.ndarray
    act_b_high: np.ndarray


def box(low: np.ndarray, high: np.ndarray) -> spaces.Box:
    """Float32 box from per-dimension bounds."""
    return spaces.Box(low=np.asarray(low, np.float32), high=np.asarray(high, np.float32), dtype=np.float32)


def unbounded_box(dim: int) -> spaces.Box:
    return spaces.Box(low=-np.inf, high=np.inf, shape=(dim,), dtype=np.float32)


def check_transition_output(next_obs: Any, n: int, obs_dim: int) -> np.ndarray:
    """Validate what a user transition returned for a batch of ``n`` states."""
    arr = np.asarray(next_obs)
    if arr.shape != (n, obs_dim):
        raise ValueError(f"transition: expected next_obs of shape {(n, obs_dim)}, found {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise TypeError(f"transition: expected numeric next_obs, found dtype {arr.dtype}")
    if not np.isfinite(arr).all():
        raise ValueError("transition: expected finite next_obs, found NaN/inf")
    return arr.astype(np.float32, copy=False)


def check_reward_output(reward: Any, n: int, where: str = "", name: str = "reward_fn") -> np.ndarray:
    """Validate what a user reward function returned for a batch of ``n`` rows: one finite number per row.

    :param where: appended to the error message (e.g. ``" at step 3"``)
    :param name: the function named in the error message
    :return: the rewards as float64 ``(n,)``
    """
    arr = np.asarray(reward, dtype=np.float64).reshape(-1)
    if arr.shape != (n,) or not np.isfinite(arr).all():
        what = "rewards" if name == "reward_fn" else "values"
        raise ValueError(f"{name}: expected {n} finite {what} (one per row), found shape {arr.shape} with "
                         f"{int((~np.isfinite(arr)).sum())} non-finite{where}")
    return arr


class PolicySampler:
    """Batched actions of an SB3 actor-critic policy, drawn with the caller's own torch generator.

    Sampling with an explicit generator keeps a seeded env reproducible whatever else uses torch's global RNG
    (``generator=None`` uses the global one).  An instance is a :data:`Sampler`.

    :param policy: an SB3 policy with a diagonal Gaussian action distribution
    :param action_space: actions are clipped to it, as SB3 does before ``env.step``
    """

    def __init__(self, policy: BasePolicy, action_space: spaces.Box) -> None:
        self.policy = policy
        self.low = th.as_tensor(action_space.low)
        self.high = th.as_tensor(action_space.high)

    @th.no_grad()
    def __call__(self, obs: np.ndarray, generator: th.Generator | None, deterministic: bool = False) -> np.ndarray:
        """:param obs: normalised observations ``(n, obs_dim)`` -> actions ``(n, act_dim)``"""
        dist = self.policy.get_distribution(th.as_tensor(obs, device=self.policy.device)).distribution
        action = dist.mean.cpu()
        if not deterministic:
            action = action + dist.stddev.cpu() * th.randn(action.shape, generator=generator)
        return th.clamp(action, self.low, self.high).numpy()
