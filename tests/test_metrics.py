"""Each fidelity metric against a hand-computable case."""

import math

import numpy as np
import pytest
import torch as th

from sb3_demer import DEMER, GAIL, MAIL, SUP, TrajectoryDataset
from sb3_demer.evaluation import metrics as M
from sb3_demer.worlds import toy
from tests.conftest import small_model_kwargs


def test_pearson_spearman_known_series():
    assert M.pearson([1, 2, 3, 4], [2, 4, 6, 8]) == pytest.approx(1.0)
    assert M.pearson([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # x = (1, 2, 3), y = (1, 3, 2): cov = 0.5 (sample), var = 1 each -> 0.5
    assert M.pearson([1, 2, 3], [1, 3, 2]) == pytest.approx(0.5)
    assert M.pearson([1, 1, 1], [1, 2, 3]) == 0.0
    assert M.spearman([10, 20, 30, 40], [1, 5, 100, 1000]) == pytest.approx(1.0)  # monotone, not linear
    assert M.spearman([1, 2, 2, 3], [1, 2, 2, 3]) == pytest.approx(1.0)  # ties averaged
    with pytest.raises(ValueError, match="equal-length"):
        M.pearson([1, 2], [1, 2, 3])


def test_wasserstein_and_histogram_error_known_samples():
    assert M.wasserstein1([0, 0, 0], [1, 1, 1]) == pytest.approx(1.0)
    assert M.wasserstein1([0, 1], [0, 1]) == pytest.approx(0.0)
    assert M.wasserstein1([0, 2], [1, 1]) == pytest.approx(1.0)  # |F diff| = 1/2 on [0, 2]
    d = M.distribution_error([0.1, 0.1, 0.6, 0.6], [0.1, 0.6, 0.6, 0.6], bins=np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(d["sim_share"], [0.5, 0.5])
    np.testing.assert_allclose(d["real_share"], [0.25, 0.75])
    np.testing.assert_allclose(d["abs_error"], [0.25, 0.25])
    assert d["total_abs_error"] == pytest.approx(0.5)
    assert d["wasserstein1"] == pytest.approx(0.25 * 0.5)


def _constant_data(n=50, horizon=4):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, horizon, 2)).astype(np.float32)
    act_a = rng.normal(size=(n, horizon, 1)).astype(np.float32)
    act_b = rng.normal(2.0, 0.5, size=(n, horizon, 1)).astype(np.float32)
    return TrajectoryDataset.from_arrays(obs, act_a, act_b)


def _zero_response_net(model, mean_norm, log_std):
    """Make the joint policy a known Gaussian: constant mean (normalised units) and std."""
    policy = model.world.joint_policy
    with th.no_grad():
        for p in policy.action_net.parameters():
            p.zero_()
        policy.action_net.bias.fill_(mean_norm)
        policy.log_std.fill_(log_std)


def test_log_likelihood_of_a_known_gaussian():
    data = _constant_data()
    step = lambda o, a, b: o  # noqa: E731
    model = MAIL(data, step, **small_model_kwargs())
    _zero_response_net(model, 0.0, math.log(0.7))
    obs, act_a, act_b = data.flat()
    norm = model.spec.act_b_norm
    z = (act_b[:, 0] - norm.mean[0]) / norm.std[0]
    sigma = 0.7 * norm.std[0]  # raw-unit std
    expected = -0.5 * (z / 0.7) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(model.log_prob_b(obs, act_a, act_b), expected, rtol=1e-4, atol=1e-4)
    ll = M.log_likelihood(model, data)
    assert ll["response"] == pytest.approx(float(expected.mean()), abs=1e-4)
    assert ll["n_samples"] == 1 and ll["platform"] is not None


def test_monte_carlo_marginal_matches_closed_form():
    """With a_B = c * a_H + noise the marginal over the hidden action is Gaussian with variance c^2 s_h^2 + s_b^2."""
    data = _constant_data()
    model = DEMER(data, lambda o, a, b: o, **small_model_kwargs(net_arch=[4]))
    policy = model.world.joint_policy
    ex = policy.mlp_extractor
    with th.no_grad():
        for p in ex.confounder.mean_net.parameters():
            p.zero_()  # mu_h = 0
        ex.confounder.log_std.fill_(math.log(0.8))
        lin = ex.policy_net[0]  # Linear(obs_act + hidden -> 4), then tanh: make latent = tanh(k * a_H) ~ k a_H
        lin.weight.zero_()
        lin.bias.zero_()
        lin.weight[0, -1] = 0.01
        for p in policy.action_net.parameters():
            p.zero_()
        policy.action_net.weight[0, 0] = 100.0  # a_B (normalised) = 100 * tanh(0.01 a_H) ~ a_H
        policy.log_std.fill_(math.log(0.6))
    obs, act_a, act_b = data.flat()
    lp = model.log_prob_b(obs, act_a, act_b, n_samples=20000, seed=0)
    norm = model.spec.act_b_norm
    z = (act_b[:, 0] - norm.mean[0]) / norm.std[0]
    var = 0.8**2 + 0.6**2
    closed = -0.5 * z**2 / var - 0.5 * math.log(2 * math.pi * var) - math.log(norm.std[0])
    np.testing.assert_allclose(lp.mean(), closed.mean(), atol=0.01)
    np.testing.assert_allclose(lp, closed, atol=0.05)
    assert M.log_likelihood(model, data, n_samples=16)["n_samples"] == 16


def test_open_loop_simulation_and_trend():
    data, _ = toy.generate_toy_data(30, seed=0)
    true_response = lambda o, a: toy.true_response(o, a)[1]  # noqa: E731
    sim = M.simulate_open_loop(true_response, data, toy.toy_transition)
    # the true world replayed with its own logged actions reproduces the logs exactly
    np.testing.assert_allclose(sim.obs, data.obs, atol=1e-5)
    np.testing.assert_allclose(sim.act_b, data.act_b, atol=1e-5)
    trend = M.trend_correlation(sim, data, 0)
    assert trend["pearson"] == pytest.approx(1.0)
    # a response shifted by 0.5 under a transition that ignores it: the trend line is shifted, not decorrelated
    follow_truth = lambda o, a, b: toy.toy_transition(o, a, true_response(o, a))  # noqa: E731
    shifted = M.simulate_open_loop(lambda o, a: true_response(o, a) + 0.5, data, follow_truth)
    t2 = M.trend_correlation(shifted, data, lambda o, a, b: b[:, 0])
    assert t2["pearson"] == pytest.approx(1.0)  # a constant shift keeps the trend
    np.testing.assert_allclose(np.array(t2["sim_trend"]) - np.array(t2["real_trend"]), 0.5, atol=1e-5)


def test_policy_return_and_rank_agreement():
    data, _ = toy.generate_toy_data(40, seed=0)
    truth = lambda o, a: toy.true_response(o, a)[1]  # noqa: E731
    reward = lambda o, a, b: b[:, 0]  # noqa: E731
    init, lengths = data.obs[:, 0], data.lengths
    returns = [M.policy_return(truth, lambda o, c=c: np.full((o.shape[0], 1), c), reward, init, lengths,
                               toy.toy_transition) for c in (0.0, 0.5, 1.0)]
    # return = sum_t a_d; with a constant program it is the sum of dV + c + a_h
    assert returns[0] < returns[1] < returns[2]
    assert M.spearman(returns, [0, 1, 2]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="reward_fn: expected [0-9]+ finite rewards .* non-finite at step 0"):
        M.policy_return(truth, lambda o: np.zeros((o.shape[0], 1)), lambda o, a, b: b[:, 0] * np.nan, init,
                        lengths, toy.toy_transition)


def test_baselines_share_the_interface(toy_data, tmp_path):
    train, test, _ = toy_data
    obs, act_a, _ = test.flat()
    gail = GAIL(train, toy.toy_transition, **small_model_kwargs())
    assert [a.name for a in gail.trainer.agents] == ["pi_hb"] and gail.trainer.discriminator.tasks == ("hb",)
    assert gail.steps_per_iteration == 2 * 16 * 8
    gail.learn(2 * gail.steps_per_iteration)
    sup = SUP(train, toy.toy_transition, seed=0, patience=3)
    sup.learn(50 * train.n_steps)
    assert sup.n_epochs_trained >= 1 and np.isfinite(sup.best_val_nll)
    for model in (gail, sup):
        assert model.predict_action_b(obs, act_a).shape == (obs.shape[0], 1)
        with pytest.raises(NotImplementedError, match="learns no platform policy"):
            model.predict_action_a(obs)
        path = tmp_path / f"{model.method_name}.zip"
        model.save(path)
        loaded = type(model).load(path, transition=toy.toy_transition)
        np.testing.assert_array_equal(loaded.predict_action_b(obs, act_a), model.predict_action_b(obs, act_a))
        env = loaded.make_env(reward_fn=lambda o, a, b: b[:, 0])
        env.reset(seed=0)
        env.step(env.action_space.sample())
    with pytest.raises(ValueError, match="hidden_dim: GAIL has no hidden confounder"):
        GAIL(train, toy.toy_transition, hidden_dim=1)


def test_sup_early_stop_improves_held_out_likelihood(toy_data):
    train, test, _ = toy_data
    sup = SUP(train, toy.toy_transition, seed=0)
    before = M.log_likelihood(sup, test)["response"]
    sup.learn(30 * train.n_steps)
    after = M.log_likelihood(sup, test)["response"]
    assert after > before + 0.5


def test_fidelity_report_writes_tables_and_figures(toy_data, tmp_path):
    train, test, _ = toy_data
    models = {"SUP": SUP(train, toy.toy_transition, seed=0), "DEMER": DEMER(train, toy.toy_transition,
                                                                             **small_model_kwargs())}
    models["SUP"].learn(5 * train.n_steps)
    res = M.fidelity_report(models, train, test, toy.toy_transition, {"a_d": 0}, str(tmp_path), n_samples=8)
    assert set(res) == {"SUP", "DEMER"}
    assert res["DEMER"]["log_likelihood"]["test"]["n_samples"] == 8
    text = (tmp_path / "report.md").read_text()
    assert "| SUP |" in text and "trend Pearson a_d" in text
    for name in ("distribution_a_d.png", "distribution_error_a_d.png", "fidelity.json"):
        assert (tmp_path / name).stat().st_size > 100


def test_autocorrelation_episode_totals_and_dynamics_by_hand():
    # two episodes, one response dimension: x = (1, 2, 3, 4) and (4, 3, 2, 1), episode 2 one step short
    act_b = np.array([[1.0, 2.0, 3.0, 4.0], [4.0, 3.0, 2.0, 1.0]])[..., None]
    data = TrajectoryDataset.from_arrays(np.zeros((2, 4, 1)), np.zeros((2, 4, 1)), act_b, lengths=[4, 3])
    # within-episode: (-1.5, -0.5, 0.5, 1.5) and (1, 0, -1); the pairs of both episodes are pooled
    lag1 = np.corrcoef([-1.5, -0.5, 0.5, 1.0, 0.0], [-0.5, 0.5, 1.5, 0.0, -1.0])[0, 1]
    assert M.autocorrelation(data, 0, lags=(1,)) == [pytest.approx(lag1)]
    assert M.autocorrelation(data, 0, lags=(1,), within=False)[0] == pytest.approx(
        np.corrcoef([1, 2, 3, 4, 3], [2, 3, 4, 3, 2])[0, 1])
    lag2 = M.autocorrelation(data, 0, lags=(2,))[0]  # pairs (-1.5, .5), (-.5, 1.5), (1, -1)
    assert lag2 == pytest.approx(np.corrcoef([-1.5, -0.5, 1.0], [0.5, 1.5, -1.0])[0, 1])
    np.testing.assert_allclose(M.episode_totals(data, 0), [10.0, 9.0])
    flat = TrajectoryDataset.from_arrays(np.zeros((2, 4, 1)), np.zeros((2, 4, 1)), np.ones((2, 4, 1)) * 2,
                                         lengths=[4, 3])
    dyn = M.dynamics_fidelity(flat, data, 0, lags=(1,))
    assert dyn["autocorr_sim"] == [0.0] and dyn["autocorr_real"] == [pytest.approx(lag1)]  # constant: 0
    assert dyn["totals"]["wasserstein1"] == pytest.approx(np.mean(np.abs(np.sort([8.0, 6.0]) - [9.0, 10.0])))
