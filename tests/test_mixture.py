"""The Gaussian-mixture model of a logged policy (``sb3_demer.mixture``, ``WorldConfig.platform_components``)."""

import math

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy

from sb3_demer import DEMER, MAIL
from sb3_demer.mixture import WEIGHT_FLOOR, GaussianMixtureDistribution, MixturePolicy
from sb3_demer.training.likelihood import fit_actors
from wrappers.common import PolicySampler

BOX = spaces.Box(-1.0, 1.0, (3,), np.float32)
OBS = spaces.Box(-np.inf, np.inf, (2,), np.float32)


def test_its_density_is_the_weighted_sum_of_its_components_by_hand():
    dist = GaussianMixtureDistribution(2, 3)
    gen = th.Generator().manual_seed(0)
    params = th.randn(4, dist.n_params, generator=gen)
    x = th.randn(4, 2, generator=gen)
    lp = dist.proba_distribution(params).log_prob(x)
    logits, means, log_std = params[:, :3], params[:, 3:9].reshape(4, 3, 2), params[:, 9:].reshape(4, 3, 2)
    comp = (-0.5 * ((x[:, None] - means) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    weights = WEIGHT_FLOOR + (1 - 3 * WEIGHT_FLOOR) * th.softmax(logits, 1)
    th.testing.assert_close(lp, th.logsumexp(comp + weights.log(), dim=1))
    best = logits.argmax(1)
    th.testing.assert_close(dist.mode(), means[th.arange(4), best])
    assert dist.entropy() is None


def test_the_density_of_an_action_and_its_known_component_by_hand():
    dist = GaussianMixtureDistribution(2, 2)
    gen = th.Generator().manual_seed(1)
    params = th.randn(5, dist.n_params, generator=gen)
    x = th.randn(5, 2, generator=gen)
    dist.proba_distribution(params)
    means, log_std = params[:, 2:6].reshape(5, 2, 2), params[:, 6:].reshape(5, 2, 2)
    weights = WEIGHT_FLOOR + (1 - 2 * WEIGHT_FLOOR) * th.softmax(params[:, :2], 1)
    comp = (-0.5 * ((x[:, None] - means) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    known = th.tensor([0, 1, 1, 0, -1])  # the last row's component unknown: the marginal density
    expected = (weights.log() + comp)[th.arange(5), known.clamp(min=0)]
    expected[4] = th.logsumexp(weights.log() + comp, dim=1)[4]
    th.testing.assert_close(dist.labelled_log_prob(x, known), expected)


def _aim_or_explore(n, seed):
    """A logged policy that aims at the corner its input names with probability 0.2, else explores uniformly."""
    rng = np.random.default_rng(seed)
    obs = rng.choice([-1.0, 1.0], size=(n, 2)).astype(np.float32)
    aim = np.concatenate([obs, -obs[:, :1]], axis=1) + rng.normal(0, 0.05, (n, 3))
    explore = rng.uniform(-1, 1, (n, 3))
    targeted = rng.random(n) < 0.2
    return obs, np.where(targeted[:, None], aim, explore).astype(np.float32)


def test_a_fitted_mixture_replays_an_aim_or_explore_policy_that_one_gaussian_cannot():
    obs, act = _aim_or_explore(4000, 0)
    lr = lambda _: 1e-3  # noqa: E731
    kw = {"net_arch": {"pi": [64, 64], "vf": [8]}}
    th.manual_seed(0)
    mix, gauss = MixturePolicy(OBS, BOX, lr, n_components=2, **kw), ActorCriticPolicy(OBS, BOX, lr, **kw)
    zeros = np.zeros((obs.shape[0], 1), np.float32)
    fit_actors({"mix": ("a", mix), "gauss": ("a", gauss)}, (obs, act, zeros), 0, 60, 256, 3e-3,
               th.Generator().manual_seed(0), th.device("cpu"))
    test_obs, test_act = _aim_or_explore(2000, 1)
    with th.no_grad():
        ll = {name: float(p.get_distribution(th.as_tensor(test_obs)).log_prob(th.as_tensor(test_act)).mean())
              for name, p in (("mix", mix), ("gauss", gauss))}
    assert ll["mix"] > ll["gauss"] + 0.3
    # replayed with a seeded generator: about a fifth of the draws land on the aim, as in the logs
    aim = np.concatenate([test_obs, -test_obs[:, :1]], axis=1)
    hits = {}
    for name, p in (("mix", mix), ("gauss", gauss)):
        draws = PolicySampler(p, BOX)(test_obs, th.Generator().manual_seed(2))
        hits[name] = float((np.abs(draws - aim).max(axis=1) < 0.2).mean())
    logged = float((np.abs(test_act - aim).max(axis=1) < 0.2).mean())
    assert abs(hits["mix"] - logged) < 0.05 and hits["gauss"] < logged / 2
    again = PolicySampler(mix, BOX)(test_obs, th.Generator().manual_seed(2))
    assert np.array_equal(again, PolicySampler(mix, BOX)(test_obs, th.Generator().manual_seed(2)))


def test_bad_settings_name_the_field():
    with pytest.raises(ValueError, match="n_components: expected an integer >= 2, found 1"):
        MixturePolicy(OBS, BOX, lambda _: 1e-3, n_components=1)


def test_a_deconfounding_world_with_a_mixture_saves_loads_and_is_refused_elsewhere(tmp_path):
    from sb3_demer.worlds.typed import transition, typed_logs

    data, _ = typed_logs(40, 4, True, 0.5, 0)
    kw = {"net_arch": [16, 16], "seed": 0, "trainer": "likelihood", "hidden_dim": 2}
    model = DEMER(data, transition, deconfound=True, hidden_memory=True, episode_latent=True, platform_components=3,
                  **kw).learn(2 * data.n_steps)
    assert isinstance(model.world.platform_policy, MixturePolicy) and model.world.platform_policy.n_components == 3
    model.save(tmp_path / "mix.zip")
    back = DEMER.load(tmp_path / "mix.zip", transition=transition)
    obs, act_a, _ = data.flat()
    assert isinstance(back.world.platform_policy, MixturePolicy)
    assert np.array_equal(back.log_prob_a(obs, act_a), model.log_prob_a(obs, act_a))
    for deterministic in (True, False):  # the logged policy's model acts within the logged range
        pred = back.predict_action_a(obs, deterministic=deterministic, generator=th.Generator().manual_seed(0))
        assert pred.shape == act_a.shape and act_a.min() - 1e-6 <= pred.min() <= pred.max() <= act_a.max() + 1e-6
    with pytest.raises(ValueError, match="platform_components: .* needs deconfound=True, found platform_components=2"):
        DEMER(data, transition, hidden_memory=True, platform_components=2, **kw)
    with pytest.raises(ValueError, match="platform_components: .* needs deconfound=True"):
        MAIL(data, transition, platform_components=2, net_arch=[16, 16])
