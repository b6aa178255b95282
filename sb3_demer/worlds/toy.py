"""The artificial driver-program world of the paper (§5.1), with its hidden confounder.

Observation ``o = (tw, r, v)``: ``tw`` cycles ``1, 2, ..., 7, 1, ...`` (every episode starts at ``tw = 1``),
``r = 1 - 0.5 (v_0 - 9) / 1.2`` is a static factor and ``v`` the driver's key variable, ``v_0 ~ U(9 - 1.2, 9 + 1.2)``.
Three deterministic agents act each step (thresholds ``TP = 10``, ``TH = 8``):

.. math::

    a_p &= \\max(0, \\min(1, r (TP - v) tw / 7))                              && \\text{platform } \\pi_p \\\\
    a_h &= \\max(-1, \\min(0, r (TH - v - a_p / 2) tw / 7))                     && \\text{hidden confounder } \\pi_h \\\\
    a_d &= \\Delta V(tw) + a_p + a_h, \\quad \\Delta V = 1 (tw=5), -1 (tw=7), 0  && \\text{driver } \\pi_d

and ``v_{t+1} = v_t + a_d``.  Episodes last ``T = 8`` steps.  The logs hold ``(o, a_p, a_d)`` only, never ``a_h``;
:func:`generate_toy_data` returns ``a_h`` separately so that evaluation (never training) can use it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_demer.data import TrajectoryDataset

TP = 10.0
TH = 8.0
WAVE = 1.2
V_CENTER = 9.0
HORIZON = 8
OBS_NAMES = ("tw", "r", "v")


def delta_v(tw: np.ndarray) -> np.ndarray:
    """Intrinsic trend of the driver: +1 at ``tw = 5``, -1 at ``tw = 7``, else 0."""
    tw = np.asarray(tw)
    return np.where(tw == 5, 1.0, np.where(tw == 7, -1.0, 0.0))


def pi_p(tw: np.ndarray, r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The true platform rule (eq. for ``a_p``)."""
    return np.clip(r * (TP - v) * tw / 7.0, 0.0, 1.0)


def pi_h(tw: np.ndarray, r: np.ndarray, v: np.ndarray, a_p: np.ndarray) -> np.ndarray:
    """The true hidden confounder rule (eq. for ``a_h``)."""
    return np.clip(r * (TH - v - a_p / 2.0) * tw / 7.0, -1.0, 0.0)


def pi_d(tw: np.ndarray, a_p: np.ndarray, a_h: np.ndarray) -> np.ndarray:
    """The true driver rule (eq. for ``a_d``); it does not depend on ``r`` and ``v`` directly."""
    return delta_v(tw) + a_p + a_h


def true_response(obs: np.ndarray, act_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(a_h, a_d)`` of the true world for observations ``(n, 3)`` and platform actions ``(n, 1)``, each ``(n, 1)``."""
    tw, r, v = obs[:, 0], obs[:, 1], obs[:, 2]
    a_p = act_a[:, 0]
    a_h = pi_h(tw, r, v, a_p)
    return a_h[:, None], pi_d(tw, a_p, a_h)[:, None]


def toy_transition(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """The predefined transition handed to the reconstruction: ``tw`` cycles, ``r`` stays, ``v += a_d``.

    :param obs: ``(n, 3)`` as ``(tw, r, v)``; :param act_a: ``(n, 1)``; :param act_b: ``(n, 1)`` -> ``(n, 3)``
    """
    out = np.empty_like(obs, dtype=np.float32)
    out[:, 0] = np.mod(np.rint(obs[:, 0]).astype(np.int64), 7) + 1
    out[:, 1] = obs[:, 1]
    out[:, 2] = obs[:, 2] + act_b[:, 0]
    return out


def initial_obs(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` start states ``(tw=1, r, v_0)``."""
    v0 = rng.uniform(V_CENTER - WAVE, V_CENTER + WAVE, size=n)
    r = 1.0 - 0.5 * (v0 - V_CENTER) / WAVE
    return np.stack([np.ones(n), r, v0], axis=1).astype(np.float32)


PlatformPolicy = Callable[[np.ndarray], np.ndarray]


def rollout_true_world(init: np.ndarray, platform: PlatformPolicy | None = None,
                       horizon: int = HORIZON) -> dict[str, np.ndarray]:
    """Run the true world from start states ``(n, 3)``; ``platform`` maps ``(n, 3) -> (n, 1)`` (default ``pi_p``).

    Returns ``obs (n, T, 3)``, ``act_a``, ``act_h``, ``act_b`` ``(n, T, 1)`` and ``v (n, T + 1)``.
    """
    n = init.shape[0]
    obs = np.zeros((n, horizon, 3), np.float32)
    act_a, act_h, act_b = (np.zeros((n, horizon, 1), np.float32) for _ in range(3))
    o = init.astype(np.float32)
    for t in range(horizon):
        a = pi_p(o[:, 0], o[:, 1], o[:, 2])[:, None] if platform is None else np.asarray(platform(o), np.float32)
        a = np.clip(a, 0.0, 1.0).reshape(n, 1)
        h, d = true_response(o, a)
        obs[:, t], act_a[:, t], act_h[:, t], act_b[:, t] = o, a, h, d
        o = toy_transition(o, a, d)
    v = np.concatenate([obs[:, :, 2], o[:, 2:3]], axis=1)
    return {"obs": obs, "act_a": act_a, "act_h": act_h, "act_b": act_b, "v": v}


def generate_toy_data(n_episodes: int, seed: int = 0, horizon: int = HORIZON) -> tuple[TrajectoryDataset, np.ndarray]:
    """Logged episodes of the true world under ``pi_p``: ``(dataset of (o, a_p, a_d), a_h (n, T, 1))``."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes: expected >= 1, found {n_episodes}")
    run = rollout_true_world(initial_obs(n_episodes, np.random.default_rng(seed)), horizon=horizon)
    return TrajectoryDataset.from_arrays(run["obs"], run["act_a"], run["act_b"]), run["act_h"]


class ToyWorldEnv(gym.Env):
    """The true artificial world for a platform policy: the agent acts ``a_p``, true ``pi_h`` and ``pi_d`` respond.

    Observation ``(tw, r, v)``, action ``a_p`` in ``[0, 1]``, episodes of ``T = 8`` steps (a time limit, so
    ``truncated=True`` at the end).  ``info`` holds the hidden ``a_h`` and the response ``a_d``.

    .. code-block:: python

        env = ToyWorldEnv()
        obs, _ = env.reset(seed=0)
        obs, reward, terminated, truncated, info = env.step(np.array([0.5], np.float32))

    :param reward_fn: ``reward_fn(obs, act_a, act_b) -> (n,)``, batched; default: the response ``a_d``
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
        self.action_space = spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self.reward_fn = reward_fn or (lambda obs, act_a, act_b: act_b[:, 0])
        self._obs = np.zeros(3, np.float32)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._obs = initial_obs(1, self.np_random)[0]
        self._t = 0
        return self._obs.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs = self._obs[None]
        a = np.clip(np.asarray(action, np.float32).reshape(1, 1), 0.0, 1.0)
        h, d = true_response(obs, a)
        reward = float(np.asarray(self.reward_fn(obs, a, d)).reshape(-1)[0])
        self._obs = toy_transition(obs, a, d)[0]
        self._t += 1
        return self._obs.copy(), reward, False, self._t >= HORIZON, {"act_h": float(h[0, 0]), "act_b": float(d[0, 0])}
