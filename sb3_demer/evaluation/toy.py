"""Fidelity of a reconstruction of the artificial world (§5.1), measured against its known rules.

Every metric uses held-out logged episodes; the true hidden action ``a_h`` is used here only, never in training.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_demer.data import TrajectoryDataset
from sb3_demer.evaluation.metrics import spearman
from sb3_demer.worlds import toy

#: Counterfactual platform programs the logs never contained, plus the learned pi_a ("learned").
ROLLOUT_POLICIES = ("learned", "const_0", "const_0.5", "const_1", "uniform")


def affine_fit(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares ``y ~ x @ w + b`` for ``x (n, k)``, ``y (n,)``: ``(fitted (n,), multiple correlation R, MAE)``.

    The hidden action is identified only up to such a map, so recovery is judged after the best one.
    """
    design = np.concatenate([x, np.ones((x.shape[0], 1))], axis=1).astype(np.float64)
    coef, *_ = np.linalg.lstsq(design, y.astype(np.float64), rcond=None)
    fitted = design @ coef
    r = float(np.corrcoef(fitted, y)[0, 1]) if np.std(fitted) > 0 and np.std(y) > 0 else 0.0
    return fitted, r, float(np.mean(np.abs(fitted - y)))


def _platform(name: str, model: Any, rng: np.random.Generator, n: int, horizon: int) -> Callable:
    if name == "learned":
        return lambda o: model.predict_action_a(o, deterministic=True)
    if name.startswith("const_"):
        value = float(name.split("_", 1)[1])
        return lambda o: np.full((o.shape[0], 1), value, np.float32)
    if name == "uniform":
        draws = rng.uniform(0.0, 1.0, size=(horizon, n, 1)).astype(np.float32)
        step = iter(range(horizon))
        return lambda o: draws[next(step)]
    raise ValueError(f"platform: unknown rollout policy {name!r}, expected one of {ROLLOUT_POLICIES}")


def rollout_learned_world(model: Any, init: np.ndarray, platform: Callable, horizon: int = toy.HORIZON) -> np.ndarray:
    """``v`` trajectories ``(n, T + 1)`` of the reconstruction (mean responses) driven by ``platform``."""
    start = getattr(model, "start_episodes", None)  # a world with a hidden memory: every row a new episode
    if start is not None:
        start(None)
    o = init.astype(np.float32)
    vs = [o[:, 2].copy()]
    for _ in range(horizon):
        a = np.clip(np.asarray(platform(o), np.float32), 0.0, 1.0)
        b = model.predict_action_b(o, a, deterministic=True)
        o = toy.toy_transition(o, a, b)
        vs.append(o[:, 2].copy())
    return np.stack(vs, axis=1)


def toy_metrics(model: Any, test: TrajectoryDataset, test_hidden: np.ndarray, seed: int = 0,
                rollouts: bool = True) -> dict[str, Any]:
    """All toy fidelity numbers of one reconstruction on held-out episodes.

    * ``pi_p_error``: mean ``|pi_a(o) - pi_p(o)|`` (deterministic ``pi_a``) over held-out states (only for
      reconstructions that learn a platform policy; SUP and GAIL replay the logged one);
    * ``pi_d_error``: mean ``|pi_hb(o, a_p) - a_d|`` (hidden action at its mean) given the true ``(o, a_p)``;
    * ``hidden_corr`` / ``hidden_r`` / ``hidden_affine_mae`` (models with ``predict_hidden``): Pearson correlation of
      the learned ``a_H`` with the true ``a_h`` (1-dim ``a_H``), the multiple correlation and the mean absolute error
      after the best affine map, ``hidden_abs_corr`` its absolute value (the sign of ``a_H`` is arbitrary), and
      ``hidden_spearman``, the rank correlation (recovery up to a monotone map);
    * ``rollout_v_error``: per platform policy, mean ``|v_t - v_hat_t|`` over ``t = 1..T`` between the true world and
      the reconstruction started from the same held-out states (``"learned"`` only where ``pi_a`` is learned).

    :param test_hidden: true ``a_h`` of the held-out episodes ``(n, T, 1)``
    """
    obs, act_a, act_b = test.flat()
    learns_platform = getattr(model, "learns_platform", False)
    memory = getattr(model, "hidden_memory", False)  # then predictions follow each episode, its memory carried
    along = model.predict_episodes(test) if memory else None
    predicted = along[0][test.mask] if along is not None else model.predict_action_b(obs, act_a)
    out: dict[str, Any] = {"pi_d_error": float(np.mean(np.abs(predicted[:, 0] - act_b[:, 0])))}
    if learns_platform:
        true_p = toy.pi_p(obs[:, 0], obs[:, 1], obs[:, 2])
        out["pi_p_error"] = float(np.mean(np.abs(model.predict_action_a(obs)[:, 0] - true_p)))
    if getattr(model, "hidden_dim", 0) > 0:
        a_h = test_hidden[test.mask][:, 0]
        hidden = along[1][test.mask] if along is not None else model.predict_hidden(obs, act_a)
        _, r, mae = affine_fit(hidden, a_h)
        out["hidden_r"] = r
        out["hidden_affine_mae"] = mae
        out["hidden_corr"] = float(np.corrcoef(hidden[:, 0], a_h)[0, 1]) if hidden.shape[1] == 1 else r
        # a_H is identified only up to an invertible map, whose sign is arbitrary: average |corr| over seeds
        out["hidden_abs_corr"] = abs(out["hidden_corr"])
        if hidden.shape[1] == 1:  # recovery up to any monotone map, not only an affine one
            out["hidden_spearman"] = spearman(hidden[:, 0], a_h)
    if rollouts:
        init = test.obs[:, 0]
        errors = {}
        for name in ROLLOUT_POLICIES if learns_platform else ROLLOUT_POLICIES[1:]:
            horizon = test.horizon
            true_run = toy.rollout_true_world(init, _platform(name, model, np.random.default_rng(seed), len(init),
                                                                horizon), horizon=horizon)
            learned_v = rollout_learned_world(model, init, _platform(name, model, np.random.default_rng(seed),
                                                                     len(init), horizon), horizon=horizon)
            errors[name] = float(np.mean(np.abs(true_run["v"][:, 1:] - learned_v[:, 1:])))
        out["rollout_v_error"] = errors
    return out
