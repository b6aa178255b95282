"""A/B test of a platform policy in a ground-truth world: random control/treatment split, relative changes, 95% CIs.

The paper's online test (§5.2) reports, per city, the change in finished orders (FOs) and drivers' income (TDIs)
of the treatment group over the control group.  Here the world is known, so the same test can be run for every
policy: drivers are split at random, the control group gets the logged policy, the treatment group the new one, and
each driver's totals over the test episode are compared.

The confidence interval of a relative change ``mean_T / mean_C - 1`` of two independent groups uses the delta
method: ``Var(R) ~= R^2 (s_T^2 / (n_T m_T^2) + s_C^2 / (n_C m_C^2))``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

#: two-sided 95% normal quantile
Z95 = 1.959963984540054


def relative_change(treatment: np.ndarray, control: np.ndarray, z: float = Z95) -> dict[str, float]:
    """``100 (mean_T / mean_C - 1)`` with its delta-method confidence interval (independent groups)."""
    t, c = np.asarray(treatment, np.float64).ravel(), np.asarray(control, np.float64).ravel()
    for name, x in (("treatment", t), ("control", c)):
        if x.size < 2:
            raise ValueError(f"{name}: expected at least 2 units, found {x.size}")
    mt, mc = t.mean(), c.mean()
    if mc == 0:
        raise ValueError("control: expected a non-zero mean, found 0 (a relative change is undefined)")
    ratio = mt / mc
    var_t = t.var(ddof=1) / (t.size * mt**2) if mt != 0 else 0.0
    se = abs(ratio) * np.sqrt(var_t + c.var(ddof=1) / (c.size * mc**2))
    return {"treatment_mean": float(mt), "control_mean": float(mc), "delta_pct": float(100 * (ratio - 1)),
            "ci_low": float(100 * (ratio - 1 - z * se)), "ci_high": float(100 * (ratio - 1 + z * se)),
            "n_treatment": int(t.size), "n_control": int(c.size)}


def driver_totals(run: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-driver totals over an episode of :meth:`DriverWorld.rollout`: ``fos``, ``tdi``, ``bonus`` (paid), ``reward``."""
    from sb3_demer.worlds.driver import income, platform_reward

    n, horizon = run["obs"].shape[:2]
    obs, a, b = (run[g].reshape(n * horizon, -1) for g in ("obs", "act_a", "act_b"))
    met = b[:, 0] >= a[:, 0]
    per_step = {"fos": b[:, 0], "tdi": income(obs, a, b), "bonus": a[:, 1] * met, "reward": platform_reward(obs, a, b)}
    return {k: v.astype(np.float64).reshape(n, horizon).sum(axis=1) for k, v in per_step.items()}


def ab_test(world: Any, policy: Callable[[np.ndarray], np.ndarray] | None,
            control: Callable[[np.ndarray], np.ndarray] | None = None, period: str = "test", seed: int = 0,
            treatment_share: float = 0.5) -> dict[str, Any]:
    """A/B test ``policy`` against ``control`` (``None``: the logged policy) in a :class:`DriverWorld`.

    Drivers are assigned at random (stratified by city) with ``treatment_share`` in treatment; both groups live
    one episode of ``world.horizon`` days of ``period``.

    :return: ``{"cities": {name: {"fos": change, "tdi": change, "bonus": change}}, "total": {...}}`` where each
        change is a :func:`relative_change` dict
    """
    from sb3_demer.worlds.driver import CITIES

    if not 0.0 < treatment_share < 1.0:
        raise ValueError(f"treatment_share: expected a value in (0, 1), found {treatment_share}")
    rng = np.random.default_rng((seed, 7))
    treat = rng.random(world.n_drivers) < treatment_share
    t_idx, c_idx = np.flatnonzero(treat), np.flatnonzero(~treat)
    t_tot = driver_totals(world.rollout(policy, period, seed, drivers=t_idx))
    c_tot = driver_totals(world.rollout(control, period, seed + 1, drivers=c_idx))
    t_city, c_city = world.city[t_idx], world.city[c_idx]
    out: dict[str, Any] = {"cities": {}, "period": period, "seed": seed}
    for ci, city in enumerate(CITIES):
        out["cities"][city.name] = {k: relative_change(t_tot[k][t_city == ci], c_tot[k][c_city == ci])
                                    for k in ("fos", "tdi", "bonus", "reward")}
    out["total"] = {k: relative_change(t_tot[k], c_tot[k]) for k in ("fos", "tdi", "bonus", "reward")}
    return out


def ab_markdown(results: dict[str, dict[str, Any]]) -> str:
    """One table per policy: city rows, ΔFOs / ΔTDIs / Δbonus cost (%) with 95% CIs, and a Total row."""
    cell = lambda d: f"{d['delta_pct']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]"  # noqa: E731
    lines = []
    for name, res in results.items():
        lines += [f"**{name}** (treatment) vs the logged policy (control)", "",
                  "| city | drivers T/C | ΔFOs % [95% CI] | ΔTDIs % [95% CI] | Δbonus cost % [95% CI] |",
                  "|---|---|---|---|---|"]
        rows = [*res["cities"].items(), ("Total", res["total"])]
        for city, r in rows:
            lines.append(f"| {city} | {r['fos']['n_treatment']}/{r['fos']['n_control']} | {cell(r['fos'])} | "
                         f"{cell(r['tdi'])} | {cell(r['bonus'])} |")
        lines.append("")
    return "\n".join(lines)
