"""The smallest confounded world, whose truth is exact: users with a persistent type that the logged policy aims at.

Each episode (user) has a hidden type ``h ~ N(0, 1)`` that never changes (:func:`switching_typed_logs`: one that
may switch).  The observation is the step and the last response (:func:`transition`, exact and known).  The logged
platform action is ``a = h + N(0, 0.5^2)`` when ``confounded`` (aimed at the type), else ``N(0, 0.5^2)``; the
response is ``b = h + effect a + N(0, 0.3^2)`` when confounded, else ``b = a + N(0, 0.3^2)``.  The platform earns
``b`` (:func:`reward`).  On confounded logs every model of the response given the action sees a slope of about
``effect + 0.8`` where the truth is ``effect``; a constant policy ``a = c`` gains ``effect c`` per step over the
logged one in truth.  Used by the certificate's tests and ``benchmarks/deconfounding.py``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

NOISE_A, NOISE_B = 0.5, 0.3


def transition(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """The known dynamics: a step counter and the last response."""
    return np.concatenate([obs[:, :1] + 1.0, act_b], axis=1).astype(np.float32)


def reward(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """The response."""
    return np.asarray(act_b[:, 0], np.float64)


def typed_logs(n: int, horizon: int, confounded: bool, effect: float = 0.0, seed: int = 0,
               binary: bool = False) -> tuple[Any, np.ndarray]:
    """``n`` logged episodes of ``horizon`` steps (a :class:`~sb3_demer.data.TrajectoryDataset`) and the hidden types
    behind them ``(n,)``; ``binary``: the type is -1 or 1 with equal probability instead of ``N(0, 1)`` (same mean
    and variance; :func:`exact_log_likelihood` is then not the truth's)."""
    data, types = switching_typed_logs(n, horizon, 0.0, confounded, effect, seed, binary)
    return data, types[:, 0]


def switching_typed_logs(n: int, horizon: int, switch: float, confounded: bool = True, effect: float = 0.0,
                         seed: int = 0, binary: bool = False) -> tuple[Any, np.ndarray]:
    """:func:`typed_logs` whose users' type is drawn anew, from the same law, with probability ``switch`` at each
    step after the first (an interest that moves within a session): the logs and each step's type ``(n, horizon)``
    (``switch = 0``: exactly :func:`typed_logs`' logs)."""
    from sb3_demer.data import TrajectoryDataset

    rng = np.random.default_rng(seed)

    def draw(size: int) -> np.ndarray:
        return rng.choice([-1.0, 1.0], size) if binary else rng.normal(0.0, 1.0, size)

    h = draw(n)
    types = np.zeros((n, horizon))
    obs = np.zeros((n, horizon, 2), np.float32)
    act_a, act_b = np.zeros((n, horizon, 1), np.float32), np.zeros((n, horizon, 1), np.float32)
    o = np.zeros((n, 2), np.float32)
    for t in range(horizon):
        if switch and t > 0:
            h = np.where(rng.random(n) < switch, draw(n), h)
        a = (h if confounded else 0.0) + rng.normal(0.0, NOISE_A, n)
        b = (h + effect * a if confounded else a) + rng.normal(0.0, NOISE_B, n)
        obs[:, t], act_a[:, t, 0], act_b[:, t, 0], types[:, t] = o, a, b, h
        o = transition(o, a[:, None], b[:, None])
    return TrajectoryDataset.from_arrays(obs, act_a, act_b), types


def exact_log_likelihood(data: Any, effect: float) -> float:
    """The true model's ``log p(b_t | a_<=t, b_<t)`` per step of confounded logs (a Kalman filter of the type)."""
    a, b = data.act_a[:, :, 0].astype(float), data.act_b[:, :, 0].astype(float)
    precision, weighted, out = np.ones(a.shape[0]), np.zeros(a.shape[0]), []
    for t in range(a.shape[1]):
        precision, weighted = precision + 1 / NOISE_A ** 2, weighted + a[:, t] / NOISE_A ** 2
        mean, var = weighted / precision + effect * a[:, t], 1 / precision + NOISE_B ** 2
        out.append(-0.5 * np.log(2 * np.pi * var) - 0.5 * (b[:, t] - mean) ** 2 / var)
        precision, weighted = precision + 1 / NOISE_B ** 2, weighted + (b[:, t] - effect * a[:, t]) / NOISE_B ** 2
    return float(np.mean(out))


def persistence(data: Any) -> float:
    """The coefficient of ``a_t`` on the mean of the responses before ``t - 1`` (beside the last one and a constant):
    clearly positive where the logged policy aims at a type that persists, about 0 where nothing persists."""
    a, b, horizon = data.act_a[:, :, 0], data.act_b[:, :, 0], data.horizon
    x = np.concatenate([np.stack([np.ones(a.shape[0]), b[:, t - 1], b[:, : t - 1].mean(1)], 1)
                        for t in range(2, horizon)])
    return float(np.linalg.lstsq(x, np.concatenate([a[:, t] for t in range(2, horizon)]), rcond=None)[0][2])
