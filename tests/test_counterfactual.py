"""Counterfactual fidelity: dose-response curves, reward slopes and return-prediction errors, on hand cases."""

import numpy as np
import pytest
import torch as th

from sb3_demer.evaluation.counterfactual import dose_response, dose_response_markdown, return_errors, slope_errors


class Linear:
    """``a_B = k * a_A[:, 0] + noise``: a world whose dose-response is known."""

    def __init__(self, k, noise=0.1):
        self.k, self.noise = k, noise

    def predict_action_b(self, obs, act_a, deterministic=False, generator=None):
        eps = th.randn(obs.shape[0], 1, generator=generator).numpy()
        return (self.k * act_a[:, :1] + self.noise * eps).astype(np.float32)


def test_dose_response_recovers_known_slopes_per_group():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(400, 2)).astype(np.float32)
    base = np.full((400, 2), 5.0, np.float32)
    groups = np.where(obs[:, 0] > 0, "high", "low")
    reward = lambda o, a, b: b[:, 0] - 0.5 * a[:, 0]  # noqa: E731
    clip = lambda a: np.clip(a, 0.0, 8.0)  # noqa: E731
    res = dose_response({"truth": Linear(2.0), "model": Linear(1.0)}, obs, base, {0: np.array([-2.0, 0.0, 2.0, 4.0])},
                        reward, clip, groups, n_samples=10)
    truth = res["worlds"]["truth"]["0"]
    assert set(truth) == {"high", "low", "all"}
    # mean response k * clip(5 + offset): the last offset is clipped at 8
    np.testing.assert_allclose([v[0] for v in truth["all"]["act_b"]], [6.0, 10.0, 14.0, 16.0], atol=0.05)
    np.testing.assert_allclose(truth["all"]["reward"], [4.5, 7.5, 10.5, 12.0], atol=0.05)
    slopes = slope_errors(res, "truth")
    assert slopes["truth"]["0/all"]["error"] == pytest.approx(0.0, abs=1e-9)
    # reward slope: (k - 0.5) within the unclipped offsets, flattened by the clip at 8
    expected = np.polyfit([-2, 0, 2, 4], [1.5 * 3, 1.5 * 5, 1.5 * 7, 1.5 * 8], 1)[0]
    assert slopes["truth"]["0/low"]["slope"] == pytest.approx(expected, abs=0.02)
    model_expected = np.polyfit([-2, 0, 2, 4], [0.5 * 3, 0.5 * 5, 0.5 * 7, 0.5 * 8], 1)[0]
    assert slopes["model"]["0/all"]["error"] == pytest.approx(model_expected - expected, abs=0.02)
    text = dose_response_markdown(res, {"0": "target"}, "truth")
    assert "target shifted by" in text and "| model |" in text


def test_return_errors_by_hand():
    out = return_errors({"sim": {"a": 110.0, "b": 45.0}}, {"a": 100.0, "b": 50.0})
    assert out["sim"]["relative_error"] == {"a": pytest.approx(0.1), "b": pytest.approx(-0.1)}
    assert out["sim"]["mean_abs_relative_error"] == pytest.approx(0.1)
