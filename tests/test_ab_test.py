"""The true-world A/B test: relative changes, their delta-method intervals and the per-city split."""

import numpy as np
import pytest

from sb3_demer.evaluation.ab_test import ab_markdown, ab_test, driver_totals, relative_change
from sb3_demer.worlds import driver as W


def test_relative_change_by_hand():
    t, c = np.array([2.0, 4.0, 6.0]), np.array([1.0, 3.0])
    r = relative_change(t, c)
    ratio = 4.0 / 2.0
    se = ratio * np.sqrt(np.var(t, ddof=1) / (3 * 16.0) + np.var(c, ddof=1) / (2 * 4.0))
    assert r["delta_pct"] == pytest.approx(100.0)
    assert r["ci_low"] == pytest.approx(100 * (ratio - 1 - 1.959963984540054 * se))
    assert r["ci_high"] == pytest.approx(100 * (ratio - 1 + 1.959963984540054 * se))
    assert (r["n_treatment"], r["n_control"]) == (3, 2)


def test_interval_covers_the_true_change_about_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    true_delta = 10.0
    hits = 0
    for _ in range(400):
        c = rng.gamma(4.0, 5.0, 300)
        t = rng.gamma(4.0, 5.0 * 1.1, 300)
        r = relative_change(t, c)
        hits += r["ci_low"] <= true_delta <= r["ci_high"]
    assert 0.91 <= hits / 400 <= 0.99


def test_relative_change_rejects_degenerate_groups():
    with pytest.raises(ValueError, match="treatment"):
        relative_change(np.array([1.0]), np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="control: expected a non-zero mean"):
        relative_change(np.array([1.0, 2.0]), np.zeros(3))


def test_ab_test_reports_every_city_and_the_effect_of_a_known_policy():
    world = W.DriverWorld(scale=0.1, horizon=5, seed=3)
    no_bonus = lambda obs: np.stack([obs[:, W.I_LAST_FOS], np.zeros(len(obs))], axis=1)  # noqa: E731
    res = ab_test(world, no_bonus, seed=0)
    assert set(res["cities"]) == {"A", "B", "C"}
    n_t = sum(r["fos"]["n_treatment"] for r in res["cities"].values())
    n_c = sum(r["fos"]["n_control"] for r in res["cities"].values())
    assert n_t + n_c == world.n_drivers and res["total"]["fos"]["n_treatment"] == n_t
    # no bonus is ever paid, so the bonus cost falls by exactly 100%; bonuses move drivers, so FOs fall too
    assert res["total"]["bonus"]["delta_pct"] == pytest.approx(-100.0)
    assert res["total"]["bonus"]["ci_high"] == pytest.approx(-100.0)
    assert res["total"]["fos"]["ci_high"] < 0
    assert "| Total |" in ab_markdown({"no bonus": res})
    with pytest.raises(ValueError, match="treatment_share"):
        ab_test(world, no_bonus, treatment_share=1.0)


def test_driver_totals_add_up_the_days():
    world = W.DriverWorld(scale=0.01, horizon=4, seed=1)
    run = world.rollout(None, seed=2)
    tot = driver_totals(run)
    assert tot["fos"] == pytest.approx(run["act_b"][..., 0].sum(axis=1))
    met = run["act_b"][..., 0] >= run["act_a"][..., 0]
    assert tot["bonus"] == pytest.approx((run["act_a"][..., 1] * met).sum(axis=1))
    assert tot["reward"] == pytest.approx(tot["fos"] - W.BONUS_COST * tot["bonus"])
