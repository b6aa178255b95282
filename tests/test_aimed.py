"""Aimed logged actions (``sb3_demer.aimed``), a response fitted without them and a response linear in the action."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_demer import DEMER, SUP
from sb3_demer.aimed import find_aimed_actions
from sb3_demer.config import BCConfig, LikelihoodConfig, WorldConfig
from sb3_demer.data import TrajectoryDataset
from sb3_demer.training.likelihood import (
    actor_parameters,
    deviation_correction,
    pinned_response,
)
from sb3_demer.world import ReconstructedWorld, platform_input
from tests.test_discrete import ClickTransition, click_logs

CORNERS = np.array([[1.0, -1.0], [-1.0, 1.0]], np.float32)
EFFECT = 0.3  # the response's true slope in the first score


def transition(obs, act_a, act_b):
    return np.concatenate([obs[:, :1] + 1.0, np.zeros_like(obs[:, 1:])], axis=1).astype(np.float32)


def aim_or_explore_logs(n: int, horizon: int, aim: float, seed: int = 0):
    """Users of one of two kept types; the logged policy aims at the type's corner of the score box with probability
    ``aim``, else scores uniformly at random; the response is ``+1`` for the first type and ``-1`` for the second, plus ``EFFECT`` times the first
    score.  Returns the logs and which steps were aimed."""
    rng = np.random.default_rng(seed)
    h = rng.integers(0, 2, n)
    aimed = rng.random((n, horizon)) < aim
    explore = rng.uniform(-1, 1, (n, horizon, 2))
    target = np.clip(CORNERS[h][:, None] + rng.normal(0, 0.05, (n, horizon, 2)), -1, 1)
    act_a = np.where(aimed[..., None], target, explore).astype(np.float32)
    act_b = ((1.0 - 2.0 * h)[:, None] + EFFECT * act_a[..., 0] + rng.normal(0, 0.3, (n, horizon)))[..., None]
    obs = np.stack([np.broadcast_to(np.arange(horizon, dtype=np.float32), (n, horizon)), np.zeros((n, horizon))], -1)
    return TrajectoryDataset.from_arrays(obs.astype(np.float32), act_a, act_b.astype(np.float32)), aimed


def test_the_aimed_actions_are_found_and_logs_without_aim_have_almost_none():
    data, truth = aim_or_explore_logs(300, 10, 0.3, seed=0)
    detector = find_aimed_actions(data, seed=0)
    fresh, fresh_truth = aim_or_explore_logs(100, 10, 0.3, seed=5)
    for found, aimed in ((detector.logged, truth), (detector.aimed(fresh), fresh_truth)):  # its logs, and new ones
        recall, precision = (found & aimed).sum() / aimed.sum(), (found & aimed).sum() / found.sum()
        assert recall > 0.8 and precision > 0.8, (recall, precision)
    clean, _ = aim_or_explore_logs(300, 10, 0.0, seed=1)
    detector = find_aimed_actions(clean, seed=0)
    assert detector.logged.mean() < 0.03
    assert "aimed" in str(detector) and detector.null_share == pytest.approx(0.01, abs=0.005)


def test_the_held_out_likelihood_is_reported_on_the_unaimed_steps_apart():
    from sb3_demer.experiments.recommender import held_out_log_likelihood, unaimed_steps

    train, _ = aim_or_explore_logs(300, 10, 0.3, seed=0)
    test, truth = aim_or_explore_logs(100, 10, 0.3, seed=5)
    unaimed = unaimed_steps(train, test, seed=0)
    assert unaimed.shape == test.mask.shape and (unaimed & truth).mean() < 0.1 * truth.mean()
    assert (unaimed & ~truth).sum() > 0.8 * (~truth).sum()  # most of the explored steps are kept

    class Scores:  # a world whose log-likelihood of a step is its first score's size
        hidden_memory = False

        def log_prob_b(self, obs, act_a, act_b, n_samples, seed):
            return np.abs(act_a[:, 0])

    ll = held_out_log_likelihood({"w": Scores()}, test, 4, 0, {"all": test.mask, "unaimed": unaimed})
    first = np.abs(test.act_a[..., 0])
    assert ll["all"]["w"] == pytest.approx(first[test.mask].mean(), rel=1e-5)
    assert ll["unaimed"]["w"] == pytest.approx(first[unaimed].mean(), rel=1e-5)
    assert ll["all"]["w"] > ll["unaimed"]["w"] + 0.1  # the aimed steps sit at the corners of the score box


def _slope(model) -> float:
    """The world's mean response at the first type's corner less the second's: ``2 EFFECT`` in truth."""
    obs = np.zeros((2, 2), np.float32)
    mean = model.world.predict_action_b(obs, CORNERS, deterministic=True)[:, 0]
    return float(mean[0] - mean[1])


def test_the_response_fitted_on_the_unaimed_steps_and_linear_in_the_action_is_not_confounded():
    """Every aimed corner comes with its type, so a response fitted on all the steps credits the corner with the
    type's response (a difference near 2.6 where the truth is 0.6); fitted on the unaimed steps and linear in the
    action it is close to the truth."""
    data, _ = aim_or_explore_logs(400, 10, 0.3, seed=2)
    common = {"net_arch": [32, 32], "seed": 0, "patience": 5}
    confounded = SUP(data, transition, **common)
    confounded.learn(40 * data.n_steps)
    assert _slope(confounded) > 1.6
    model = SUP(data, transition, response_steps="unaimed", action_effect="linear", **common)
    model.learn(40 * data.n_steps)
    assert model.trainer.aimed is not None and 0.2 < model.trainer.aimed.share < 0.4
    assert abs(_slope(model) - 2 * EFFECT) < 0.35


def test_a_response_linear_in_the_action_is_affine_in_it_and_survives_save_and_load(tmp_path):
    data, _ = aim_or_explore_logs(20, 5, 0.3)
    world = ReconstructedWorld.build(data.spec(), WorldConfig(hidden_dim=2, action_effect="linear"), transition,
                                     seed=0)
    policy = world.joint_policy
    obs, eps = th.zeros(3, 2), th.randn(3, 2)
    a1, a2 = th.rand(3, 2), th.rand(3, 2)

    def mean(a):
        with th.no_grad():
            return policy.get_distribution(th.cat([obs, a, eps], 1)).distribution.mean

    th.testing.assert_close(mean(0.5 * (a1 + a2)), 0.5 * (mean(a1) + mean(a2)), rtol=1e-4, atol=1e-4)
    world.save(tmp_path / "w.zip")
    loaded = ReconstructedWorld.load(tmp_path / "w.zip", transition=transition)
    assert loaded.joint_policy.linear_act_dim == 2
    x = th.cat([obs, a1, eps], 1)
    with th.no_grad():
        th.testing.assert_close(loaded.joint_policy.get_distribution(x).distribution.mean,
                                policy.get_distribution(x).distribution.mean)


def test_an_additive_response_bends_at_its_knots_only_and_survives_save_and_load(tmp_path):
    data, _ = aim_or_explore_logs(20, 5, 0.3)
    world = ReconstructedWorld.build(data.spec(), WorldConfig(hidden_dim=0, action_effect="additive"), transition,
                                     seed=0)  # no pi_h, which reads a_A here: pi_b's effect of it alone
    policy, net = world.joint_policy, world.joint_policy.mlp_extractor.policy_net
    x = th.tensor([[-2.0, 0.5], [0.5, 2.0]])
    th.testing.assert_close(net.basis(x), th.tensor([[-2.0, 0.5, 0.0, 1.5, 0.0, 0.5, 0.0, 0.0],
                                                     [0.5, 2.0, 1.5, 3.0, 0.5, 2.0, 0.0, 1.0]]))
    obs = th.full((3, 2), 0.5)  # a state where the body is not zero

    def mean(first):  # along the first score, the second fixed: the rows are normalised as the world reads them
        with th.no_grad():
            return policy.get_distribution(th.cat([obs, th.as_tensor(np.stack([first, np.full(3, 0.3)], 1),
                                                                      dtype=th.float32)], 1)).distribution.mean

    with th.no_grad():  # make the first score's hinges matter
        policy.action_net.weight.normal_(0.0, 1.0)
    between = mean(np.array([0.1, 0.5, 0.9]))  # inside (0, 1): affine
    th.testing.assert_close(between[1], 0.5 * (between[0] + between[2]), rtol=1e-4, atol=1e-4)
    across = mean(np.array([0.5, 1.0, 1.5]))  # across the knot at 1: bent
    assert not th.allclose(across[1], 0.5 * (across[0] + across[2]), rtol=1e-3, atol=1e-3)
    world.save(tmp_path / "w.zip")
    loaded = ReconstructedWorld.load(tmp_path / "w.zip", transition=transition)
    assert loaded.joint_policy.action_knots == [-1.0, 0.0, 1.0]
    x = th.cat([obs, th.rand(3, 2)], 1)
    with th.no_grad():
        th.testing.assert_close(loaded.joint_policy.get_distribution(x).distribution.mean,
                                policy.get_distribution(x).distribution.mean)


def test_an_additive_response_is_right_at_the_corner_where_a_linear_one_misses_a_curved_effect():
    """Scores explored uniformly, a response convex in the first (``exp(1.5 a_1)``): a slope fitted over the box
    says 3.1 at its corner ``a_1 = 1`` where the truth is 4.5; one piecewise-linear function per score is fitted
    over the whole range the logs explored."""
    rng = np.random.default_rng(0)
    n, horizon = 300, 10
    act_a = rng.uniform(-1, 1, (n, horizon, 2)).astype(np.float32)
    act_b = (np.exp(1.5 * act_a[..., :1]) + rng.normal(0, 0.1, (n, horizon, 1))).astype(np.float32)
    obs = np.stack([np.broadcast_to(np.arange(horizon, dtype=np.float32), (n, horizon)), np.zeros((n, horizon))], -1)
    data = TrajectoryDataset.from_arrays(obs.astype(np.float32), act_a, act_b)
    corner = {}
    for effect in ("linear", "additive"):
        model = SUP(data, transition, action_effect=effect, net_arch=[32, 32], seed=0, patience=5)
        model.learn(40 * data.n_steps)
        corner[effect] = float(model.world.predict_action_b(np.zeros((1, 2), np.float32),
                                                            np.array([[1.0, 0.0]], np.float32),
                                                            deterministic=True)[0, 0])
    truth = float(np.exp(1.5))
    assert abs(corner["additive"] - truth) < 0.4, corner
    assert truth - corner["linear"] > 0.8, corner


def test_a_factored_response_reads_the_action_alone_through_features_every_state_shares(tmp_path):
    """``action_effect="factored"`` with a trace column read linearly: the learned features read the scores and not
    the trace, they are actor parameters (sb3-contrib's TRPO takes every parameter named without "value"), and the
    world survives save and load."""
    data, _ = aim_or_explore_logs(20, 5, 0.3)
    world = ReconstructedWorld.build(data.spec(), WorldConfig(hidden_dim=2, action_effect="factored", linear_obs=1),
                                     transition, seed=0)
    policy, net = world.joint_policy, world.joint_policy.mlp_extractor.policy_net
    assert (net.basis_dim, net.features_in) == (3 + 2, 2)
    z, a = th.rand(4, 1), th.rand(4, 2)
    learned = net.basis(th.cat([z, a], 1))[:, 3:]
    th.testing.assert_close(net.basis(th.cat([z + 1.0, a], 1))[:, 3:], learned)  # not the trace
    assert not th.allclose(net.basis(th.cat([z, a + 0.5], 1))[:, 3:], learned)  # the scores
    names = [name for name, _ in policy.named_parameters() if "action_net" in name]
    assert names and not any("value" in name for name in names), names
    x = th.cat([th.rand(4, 1), z, a, th.randn(4, 2)], 1)
    world.save(tmp_path / "w.zip")
    loaded = ReconstructedWorld.load(tmp_path / "w.zip", transition=transition)
    assert loaded.joint_policy.action_features == 2
    with th.no_grad():
        th.testing.assert_close(loaded.joint_policy.get_distribution(x).distribution.mean,
                                policy.get_distribution(x).distribution.mean)


def test_a_mapped_response_reads_the_known_map_of_the_raw_action_and_imports_it_again_on_load(tmp_path):
    """``action_effect="mapped"``: ``pi_b`` is linear in ``map(a_A)`` of the raw scores (the recommender's slate
    shares), whatever the logs' normalisation, with the trace column still read as it is; a saved world stores the
    map's name and imports it again."""
    from sb3_demer.worlds.recommender import shares

    data, _ = aim_or_explore_logs(20, 5, 0.3)
    spec = data.spec()
    cfg = WorldConfig(hidden_dim=2, action_effect="mapped", linear_obs=1,
                      action_map="sb3_demer.worlds.recommender:slate_shares")
    world = ReconstructedWorld.build(spec, cfg, transition, seed=0)
    policy, net = world.joint_policy, world.joint_policy.mlp_extractor.policy_net
    raw = np.array([[0.9, -0.8], [-0.2, 0.4], [0.0, 0.0]], np.float32)
    z = th.rand(3, 1)
    basis = net.basis(th.cat([z, th.as_tensor(spec.act_a_norm.normalize(raw))], 1))
    th.testing.assert_close(basis, th.cat([z, th.as_tensor(shares(raw), dtype=th.float32)], 1))
    x = th.cat([th.rand(3, 1), z, th.as_tensor(spec.act_a_norm.normalize(raw)), th.randn(3, 2)], 1)
    world.save(tmp_path / "w.zip")
    loaded = ReconstructedWorld.load(tmp_path / "w.zip", transition=transition)
    assert loaded.joint_policy.action_map == cfg.action_map
    with th.no_grad():
        th.testing.assert_close(loaded.joint_policy.get_distribution(x).distribution.mean,
                                policy.get_distribution(x).distribution.mean)


def test_a_factored_response_learns_an_interaction_of_the_scores_that_an_additive_one_cannot():
    """Scores explored uniformly, a response ``a_1 a_2``: every sum of one function per score fits it by zero (each
    score alone tells nothing of it), so the additive world says about 0 at the corners where the truth is +-1;
    features of the action learned as a network of it are fitted to the interaction itself."""
    rng = np.random.default_rng(0)
    n, horizon = 300, 10
    act_a = rng.uniform(-1, 1, (n, horizon, 2)).astype(np.float32)
    act_b = (act_a[..., :1] * act_a[..., 1:] + rng.normal(0, 0.1, (n, horizon, 1))).astype(np.float32)
    obs = np.stack([np.broadcast_to(np.arange(horizon, dtype=np.float32), (n, horizon)), np.zeros((n, horizon))], -1)
    data = TrajectoryDataset.from_arrays(obs.astype(np.float32), act_a, act_b)
    corners = np.array([[0.9, 0.9], [0.9, -0.9], [-0.9, -0.9]], np.float32)
    truth = corners[:, 0] * corners[:, 1]
    said = {}
    for effect in ("additive", "factored"):
        model = SUP(data, transition, action_effect=effect, net_arch=[32, 32], seed=0, patience=5)
        model.learn(40 * data.n_steps)
        said[effect] = model.world.predict_action_b(np.zeros((3, 2), np.float32), corners, deterministic=True)[:, 0]
    assert np.abs(said["additive"]).max() < 0.3, said
    assert np.abs(said["factored"] - truth).max() < 0.3, said


def test_observation_columns_read_linearly_enter_the_response_as_the_action_does(tmp_path):
    data, _ = aim_or_explore_logs(20, 5, 0.3)
    world = ReconstructedWorld.build(data.spec(), WorldConfig(hidden_dim=2, action_effect="linear", linear_obs=1),
                                     transition, seed=0)
    policy, a, eps = world.joint_policy, th.rand(3, 2), th.randn(3, 2)
    assert policy.linear_act_dim == 3

    def mean(first, last):
        with th.no_grad():
            return policy.get_distribution(th.cat([first, last, a, eps], 1)).distribution.mean

    first = th.rand(3, 1)
    z1, z2 = th.rand(3, 1), th.rand(3, 1)
    th.testing.assert_close(mean(first, 0.5 * (z1 + z2)), 0.5 * (mean(first, z1) + mean(first, z2)), rtol=1e-4,
                            atol=1e-4)  # affine in the last column
    assert not th.allclose(mean(first, z1), mean(first, z2))  # which it does read
    f1, f2 = th.zeros(3, 1), th.full((3, 1), 3.0)
    assert not th.allclose(mean(0.5 * (f1 + f2), z1), 0.5 * (mean(f1, z1) + mean(f2, z1)), atol=1e-4)  # the rest: not
    world.save(tmp_path / "w.zip")
    loaded = ReconstructedWorld.load(tmp_path / "w.zip", transition=transition)
    x = th.cat([first, z1, a, eps], 1)
    with th.no_grad():
        th.testing.assert_close(loaded.joint_policy.get_distribution(x).distribution.mean,
                                policy.get_distribution(x).distribution.mean)


def test_the_columns_a_network_reads_are_all_but_the_linear_ones_unless_pi_h_reads_them():
    from sb3_demer.world import network_columns

    data, _ = aim_or_explore_logs(20, 5, 0.3)

    def world(**kwargs):
        return ReconstructedWorld.build(data.spec(), WorldConfig(**kwargs), transition, seed=0)

    linear = {"action_effect": "linear", "linear_obs": 1}
    assert network_columns(world()).tolist() == [True, True]
    assert network_columns(world(hidden_dim=2, action_effect="linear")).tolist() == [True, True]
    assert network_columns(world(**linear)).tolist() == [True, False]
    assert network_columns(world(hidden_dim=2, **linear)).tolist() == [True, True]  # pi_h's network reads it
    own = world(hidden_dim=2, hidden_memory=True, hidden_transition="exogenous", **linear)
    assert network_columns(own).tolist() == [True, False]
    extractor, rest = own.joint_policy.mlp_extractor, th.randn(4, 2 + 3 + 2)  # <a_A, m, eps>
    first, z1, z2 = th.randn(4, 1), th.randn(4, 1), th.randn(4, 1)
    with th.no_grad():  # what pi_h draws does not move with the column pi_b reads linearly
        th.testing.assert_close(extractor.hidden_action(th.cat([first, z1, rest], 1)),
                                extractor.hidden_action(th.cat([first, z2, rest], 1)))
    with pytest.raises(ValueError, match="world: expected a rebuilt world"):
        network_columns(object())


def test_a_world_with_a_hidden_memory_treats_the_aimed_responses_as_unobserved():
    data, truth = aim_or_explore_logs(60, 8, 0.3, seed=3)
    model = DEMER(data, transition, trainer="likelihood", hidden_dim=2, hidden_memory=True, deconfound=True,
                  episode_latent=True, net_arch=[16, 16], seed=0, likelihood_kwargs={"response_steps": "unaimed"})
    episodes = model.trainer._fit_episodes
    assert 0 < float(episodes.response.sum()) < float(episodes.mask.sum())
    assert th.all(episodes.response <= episodes.mask)
    model.learn(2 * data.n_steps)
    assert np.isfinite(model.trainer.best_val_nll)


def test_pinned_steps_are_the_detectors_aimed_steps_and_every_response_stays_evidence():
    data, _ = aim_or_explore_logs(60, 8, 0.3, seed=3)
    model = DEMER(data, transition, trainer="likelihood", hidden_dim=2, hidden_memory=True, deconfound=True,
                  episode_latent=True, net_arch=[16, 16], seed=0, likelihood_kwargs={"response_steps": "pinned"})
    trainer = model.trainer
    fit_idx, _ = data.split_index(trainer.config.val_fraction, seed=0)
    episodes = trainer._fit_episodes
    assert th.equal(episodes.response, episodes.mask)  # no response is dropped
    assert th.equal(episodes.pinned, th.as_tensor(trainer.aimed.logged[fit_idx] & data.mask[fit_idx]))
    assert 0 < int(episodes.pinned.sum()) < int(episodes.mask.sum())
    model.learn(2 * data.n_steps)
    assert np.isfinite(model.trainer.best_val_nll)


PINNED = th.tensor([True, False, True, False, False])  # of 5 episodes


def pinned_gradients(policy, which: th.Tensor) -> tuple[dict[str, float], th.Tensor]:
    """The largest gradient of each of ``policy``'s parameters, and the hidden states', of a pinned response summed
    over the episodes ``which`` (3 particles of 5 episodes, :data:`PINNED` pinned); it checks the value is kept."""
    s, n = 3, PINNED.numel()
    gen = th.Generator().manual_seed(0)
    x = th.randn(s * n, 4, generator=gen)  # <o_A, a_A>
    act_b = th.randn(s * n, 1, generator=gen)
    policy.zero_grad()
    hidden = th.randn(s * n, 2, generator=th.Generator().manual_seed(1)).requires_grad_()
    dist = policy._get_action_dist_from_latent(policy.mlp_extractor.actor_given_hidden(x, hidden))
    log_prob = dist.log_prob(act_b).reshape(s, n)
    out = pinned_response(policy, x, hidden, act_b, log_prob, PINNED)
    th.testing.assert_close(out, log_prob)
    out[:, which].sum().backward()
    sizes = {name: float(p.grad.abs().max()) for name, p in policy.named_parameters() if p.grad is not None}
    return sizes, hidden.grad.reshape(s, n, 2)


def test_a_pinned_response_keeps_its_value_and_sends_its_gradient_to_the_hidden_state_alone():
    data, _ = aim_or_explore_logs(20, 4, 0.3)
    model = DEMER(data, transition, trainer="likelihood", hidden_dim=2, hidden_memory=True, deconfound=True,
                  episode_latent=True, net_arch=[16, 16], seed=0, likelihood_kwargs={"response_steps": "pinned"})
    policy = model.world.joint_policy
    actor = {name for name, p in policy.named_parameters() if any(p is q for q in actor_parameters(policy))}

    def grads(which):
        sizes, hidden = pinned_gradients(policy, which)
        return max((v for k, v in sizes.items() if k in actor), default=0.0), hidden

    pinned = PINNED
    theta, hidden = grads(pinned)
    assert theta == 0.0  # the pinned steps move no parameter of the response
    assert float(hidden[:, pinned].abs().sum()) > 0  # ... but do move the hidden state
    theta, _ = grads(~pinned)
    assert theta > 0  # the others fit the response as always


def test_a_deviation_step_teaches_how_users_differ_but_not_what_moves_every_user_alike():
    """``response_steps="deviation"``: the correction is zero in value; in the head's bias, which moves every
    user's response alike, the pinned steps' gradient cancels, while the rest of the response and the hidden state
    still learn from them."""
    data, _ = aim_or_explore_logs(20, 4, 0.3)
    model = DEMER(data, transition, trainer="likelihood", hidden_dim=2, hidden_memory=True, deconfound=True,
                  episode_latent=True, net_arch=[16, 16], seed=0, likelihood_kwargs={"response_steps": "deviation",
                                                                                     "centre_draws": 4})
    policy = model.world.joint_policy
    episodes = model.trainer._fit_episodes
    assert episodes.centre_draws == 4 and bool(episodes.pinned.any())
    n = episodes.obs.shape[0]
    s, t = 3, 1
    rows = th.cat([episodes.obs[:, t], episodes.act_a[:, t]], dim=1).repeat(s, 1)
    hidden = th.randn(s * n, 2, generator=th.Generator().manual_seed(1)).requires_grad_()
    act_b = episodes.act_b[:, t].repeat(s, 1)

    def grads(correct: bool):
        policy.zero_grad()
        hidden.grad = None
        dist = policy._get_action_dist_from_latent(policy.mlp_extractor.actor_given_hidden(rows, hidden))
        log_prob = dist.log_prob(act_b).reshape(s, n)
        out = log_prob
        if correct:
            shift = deviation_correction(policy, episodes, rows, dist, act_b, th.Generator().manual_seed(2))
            th.testing.assert_close(shift, th.zeros_like(shift))  # zero in value
            out = log_prob + shift
        out.sum().backward()
        return {name: p.grad.clone() for name, p in policy.named_parameters() if p.grad is not None}, hidden.grad

    plain, hidden_plain = grads(False)
    dev, hidden_dev = grads(True)
    assert float(plain["action_net.bias"].abs().max()) > 1e-3  # the logged responses do ask for a shift...
    assert float(dev["action_net.bias"].abs().max()) < 1e-5  # ... which a deviation step does not teach
    assert float(dev["action_net.weight"].abs().max()) > 1e-3  # how users differ it does
    th.testing.assert_close(hidden_dev, hidden_plain)  # who the user is, as the log-density says


def test_deviation_needs_a_kept_hidden_state_and_a_bernoulli_or_gaussian_response():
    with pytest.raises(ValueError, match="response_steps: 'deviation' .* expected a world with episode_latent > 0"):
        DEMER(aim_or_explore_logs(20, 4, 0.3)[0], transition, trainer="likelihood", hidden_dim=2, hidden_memory=True,
              deconfound=True, likelihood_kwargs={"response_steps": "deviation"})
    data, _ = aim_or_explore_logs(20, 4, 0.3)
    choices = (data.act_b[..., :1] > 0).astype(np.int64)  # a Discrete(2) response
    logs = TrajectoryDataset.from_arrays(data.obs, data.act_a, choices, act_b_space=spaces.Discrete(2))
    with pytest.raises(ValueError, match="response_steps: 'deviation' needs a Bernoulli .* found act_b_space="
                                         "Discrete"):
        DEMER(logs, transition, trainer="likelihood", hidden_dim=2, hidden_memory=True, deconfound=True,
              episode_latent=True, likelihood_kwargs={"response_steps": "deviation"})


def test_a_deviation_fit_of_clicks_trains_and_scores_held_out_episodes():
    """A MultiBinary response fitted with ``response_steps="deviation"`` for a few epochs: a finite held-out
    likelihood, and the world simulates."""
    from sb3_demer.worlds import recommender as R

    world = R.RecommenderWorld(n_users=40, horizon=10, confounding=0.5)
    run = world.rollout()
    logs = TrajectoryDataset.from_arrays(run["obs"], run["act_a"], run["act_b"] > 0.5)
    assert logs.spec().act_b_space is not None
    model = DEMER(logs, world.transition, trainer="likelihood", hidden_dim=2, hidden_memory=True, deconfound=True,
                  episode_latent=True, net_arch=[16], seed=0, action_effect="linear",
                  likelihood_kwargs={"response_steps": "deviation", "centre_draws": 2, "patience": 1})
    model.learn(3 * logs.n_steps)
    assert np.isfinite(model.trainer.best_val_nll)


def centred_world(**kwargs) -> ReconstructedWorld:
    data, _ = aim_or_explore_logs(20, 4, 0.3)
    return ReconstructedWorld.build(data.spec(), WorldConfig(hidden_dim=2, action_effect="linear",
                                                             hidden_effect="centred", **kwargs), transition, seed=0)


def test_a_centred_hidden_part_averages_to_nothing_over_the_batch_and_its_running_mean_is_saved(tmp_path):
    policy = centred_world().joint_policy
    net = policy.mlp_extractor.policy_net
    gen = th.Generator().manual_seed(0)
    obs, act_a, hidden = th.randn(64, 2, generator=gen), th.rand(64, 2, generator=gen), th.randn(64, 2, generator=gen)

    def latent(h, o=obs):
        return policy.mlp_extractor.actor_given_hidden(th.cat([o, act_a], 1), h)

    policy.set_training_mode(True)
    with th.no_grad():
        part = net.hidden_part(obs, hidden)  # outside a gradient: centred on the running mean, still zero
    th.testing.assert_close(part, (1.0 + net.hidden_scale(obs)) * net.hidden_net(hidden))
    trained = net.hidden_part(th.zeros(64, 2), hidden)  # a gradient in training mode: centred on the batch ...
    th.testing.assert_close(net.hidden_centre, 0.01 * net.hidden_net(hidden).mean(0).detach())  # ... and remembered
    th.testing.assert_close(trained.sum(0), th.zeros(trained.shape[1]), atol=1e-4, rtol=0)  # one state: sums to 0
    same = th.zeros(64, 2)
    assert float((latent(hidden, same) - latent(hidden[:1].expand(64, -1), same)).detach().abs().max()) > 1e-3
    th.testing.assert_close(latent(hidden[:1].expand(64, -1), same), latent(hidden[1:2].expand(64, -1), same))
    net.hidden_centre.copy_(th.linspace(-0.5, 0.5, net.hidden_centre.numel()))
    world = centred_world()
    world.joint_policy.load_state_dict(policy.state_dict())
    world.save(tmp_path / "w.zip")
    loaded = ReconstructedWorld.load(tmp_path / "w.zip", transition=transition).joint_policy
    th.testing.assert_close(loaded.mlp_extractor.policy_net.hidden_centre, net.hidden_centre)
    loaded.set_training_mode(False)
    policy.set_training_mode(False)
    with th.no_grad():
        th.testing.assert_close(loaded.mlp_extractor.actor_given_hidden(th.cat([obs, act_a], 1), hidden),
                                latent(hidden))


def test_a_pinned_step_teaches_a_centred_hidden_part_but_not_the_action_part_or_the_head():
    data, _ = aim_or_explore_logs(20, 4, 0.3)
    model = DEMER(data, transition, trainer="likelihood", hidden_dim=2, hidden_memory=True, deconfound=True,
                  episode_latent=True, net_arch=[16, 16], seed=0, action_effect="linear", hidden_effect="centred",
                  likelihood_kwargs={"response_steps": "pinned"})
    policy = model.world.joint_policy
    policy.set_training_mode(True)
    pinned = PINNED

    def grads(which):
        sizes, hidden = pinned_gradients(policy, which)
        size = {}
        for name, value in sizes.items():
            part = "hidden" if ".hidden_net." in name or ".hidden_scale." in name else "body" if ".body." in name else \
                "head" if name.startswith(("action_net", "log_std")) else None
            if part:
                size[part] = max(size.get(part, 0.0), value)
        return size, hidden

    size, hidden = grads(pinned)
    assert size.get("body", 0.0) == 0.0 and size.get("head", 0.0) == 0.0  # the average effect stays the unaimed's
    assert size["hidden"] > 0 and float(hidden[:, pinned].abs().sum()) > 0  # how users differ, and who they are
    size, _ = grads(~pinned)
    assert size["body"] > 0 and size["head"] > 0 and size["hidden"] > 0


def test_named_components_make_the_aiming_one_point_where_the_kept_hidden_state_says():
    """With the detector's flags naming the components, the second component of the world's model of the logged
    policy is the aim: its weight is the share of the steps found aimed, its mean lies at a corner of the score box
    for most draws of the hidden state,
    and which corner depends on the draw of the kept hidden state: both types' corners are aimed at."""
    data, _ = aim_or_explore_logs(300, 10, 0.3, seed=2)
    model = DEMER(data, transition, trainer="likelihood", hidden_dim=2, hidden_memory=True, deconfound=True,
                  episode_latent=True, platform_components=2, action_effect="linear", net_arch=[32, 32], seed=0,
                  likelihood_kwargs={"response_steps": "unaimed", "aimed_component": True, "patience": 5})
    assert th.equal(model.trainer._fit_episodes.component.bool(),
                    (model.trainer._fit_episodes.mask - model.trainer._fit_episodes.response).bool())
    model.learn(60 * data.n_steps)
    world, spec = model.world, model.spec
    first = spec.obs_norm.normalize(np.zeros((400, 2), np.float32)).astype(np.float32)  # users at their first step
    x = platform_input(world, first, deterministic=False, generator=th.Generator().manual_seed(0))
    with th.no_grad():
        dist = world.platform_policy.get_distribution(th.as_tensor(x))
    aim = spec.act_a_norm.denormalize(dist.means[:, 1].numpy())
    weight = float(dist.probs[:, 1].mean())
    assert abs(weight - model.trainer.aimed.share) < 0.1, (weight, model.trainer.aimed.share)
    corner = np.abs(aim[:, None, :] - CORNERS[None]).max(axis=2)
    assert (corner.min(axis=1) < 0.3).mean() > 0.6  # a continuous hidden state: some draws lie between the types
    assert 0.2 < (corner[:, 0] < corner[:, 1]).mean() < 0.8  # both corners, as both types


@pytest.mark.parametrize("make, field", [
    (lambda: WorldConfig(action_effect="quadratic"), "action_effect"),
    (lambda: WorldConfig(linear_obs=2),
     "linear_obs: .* expected action_effect in \\('linear', 'additive', 'factored', 'mapped'\\), found 'mlp'"),
    (lambda: WorldConfig(action_effect="mapped"), "action_map: .* expected action_effect='mapped' with action_map="),
    (lambda: WorldConfig(action_effect="mapped", action_map="no_such_module:f"),
     "action_map: cannot import module 'no_such_module'"),
    (lambda: WorldConfig(action_map="sb3_demer.worlds.recommender:slate_shares"),
     "action_map: .* found action_effect='mlp'"),
    (lambda: ReconstructedWorld.build(click_logs(10, 3).spec(), WorldConfig(
        hidden_dim=2, action_effect="mapped", action_map="sb3_demer.worlds.recommender:slate_shares"),
        ClickTransition()), "action_map: a known map of the raw action needs a continuous a_A, found Discrete\\(3\\)"),
    (lambda: ReconstructedWorld.build(aim_or_explore_logs(20, 4, 0.3)[0].spec(), WorldConfig(
        hidden_dim=2, action_effect="mapped", action_map="builtins:len"), transition),
     "action_map: expected a function of a torch tensor \\(n, 2\\) returning a tensor \\(n, m\\), found int"),
    (lambda: ReconstructedWorld.build(aim_or_explore_logs(20, 4, 0.3)[0].spec(),
                                      WorldConfig(hidden_dim=2, action_effect="linear", linear_obs=2), transition),
     "linear_obs: expected fewer columns than o_A's 2"),
    (lambda: WorldConfig(hidden_dim=2, hidden_effect="centred"), "hidden_effect: .* found action_effect='mlp', "
                                                                  "hidden_dim=2"),
    (lambda: WorldConfig(action_effect="linear", hidden_effect="centred"), "hidden_effect: .* hidden_dim=0"),
    (lambda: WorldConfig(hidden_dim=2, action_effect="linear", hidden_effect="middle"), "hidden_effect: expected one "
                                                                                       "of"),
    (lambda: LikelihoodConfig(response_steps="some"), "response_steps"),
    (lambda: BCConfig(response_steps="aimed"), "response_steps"),
    (lambda: LikelihoodConfig(aimed_component=True), "aimed_component: .* found response_steps='all'"),
    (lambda: LikelihoodConfig(response_steps="unaimed", aimed_component=1), "aimed_component: expected True or "
                                                                             "False, found 1"),
    (lambda: BCConfig(response_steps="pinned"), "response_steps: 'pinned' .* SUP .* found response_steps='pinned'"),
    (lambda: BCConfig(response_steps="deviation"), "response_steps: 'deviation' .* SUP"),
    (lambda: LikelihoodConfig(response_steps="deviation", centre_draws=0), "centre_draws"),
    (lambda: DEMER(*aim_or_explore_logs(20, 4, 0.3)[:1], transition, trainer="likelihood", hidden_dim=2,
                   likelihood_kwargs={"response_steps": "pinned"}),
     "response_steps: 'pinned' .* expected a world with hidden_memory=True and hidden_dim > 0, found "
     "hidden_memory=False, hidden_dim=2"),
    (lambda: DEMER(*aim_or_explore_logs(20, 4, 0.3)[:1], transition, trainer="likelihood", hidden_memory=True,
                   deconfound=True, likelihood_kwargs={"response_steps": "unaimed", "aimed_component": True}),
     "aimed_component: .* found deconfound=True, hidden_memory=True, platform_components=1"),
])
def test_bad_settings_are_refused_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()
