"""The confounder embedded policy: its log-probabilities, entropy and KL are those of the Gaussian it claims."""

import copy
import math

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import kl_divergence

from sb3_demer.policies import ConfounderPolicy, HiddenConfounder

OBS, ACT_A, HID, ACT_B = 3, 2, 2, 2


def make_policy(hidden_dim=HID, seed=0):
    th.manual_seed(seed)
    obs_space = spaces.Box(-np.inf, np.inf, (OBS + ACT_A + hidden_dim,), np.float32)
    act_space = spaces.Box(-5, 5, (ACT_B,), np.float32)
    policy = ConfounderPolicy(obs_space, act_space, lambda _: 1e-3, obs_act_dim=OBS + ACT_A, hidden_dim=hidden_dim,
                              hidden_net_arch=[8, 8], net_arch={"pi": [8, 8], "vf": [8, 8]}, log_std_init=-0.5,
                              hidden_log_std_init=-0.3)
    return policy


def hand_mean(policy, obs):
    """mu_b(x, mu_h(x) + sigma_h * eps) written out module by module."""
    ex = policy.mlp_extractor
    x, eps = obs[:, : OBS + ACT_A], obs[:, OBS + ACT_A :]
    a_h = ex.confounder.mean_net(x) + ex.confounder.log_std.exp() * eps
    return policy.action_net(ex.policy_net(th.cat([x, a_h], dim=1)))


def test_log_prob_and_entropy_match_hand_computation():
    policy = make_policy()
    obs = th.randn(64, OBS + ACT_A + HID)
    actions = th.randn(64, ACT_B)
    _, log_prob, entropy = policy.evaluate_actions(obs, actions)
    mu = hand_mean(policy, obs)
    sigma = policy.log_std.exp()
    expected = (-0.5 * ((actions - mu) / sigma) ** 2 - th.log(sigma) - 0.5 * math.log(2 * math.pi)).sum(dim=1)
    th.testing.assert_close(log_prob, expected, rtol=1e-5, atol=1e-5)
    expected_entropy = (0.5 * math.log(2 * math.pi * math.e) + th.log(sigma)).sum().expand(64)
    th.testing.assert_close(entropy, expected_entropy, rtol=1e-5, atol=1e-5)


def test_kl_is_the_closed_form_and_matches_monte_carlo():
    old = make_policy(seed=0)
    new = copy.deepcopy(old)
    with th.no_grad():
        for p in new.mlp_extractor.confounder.parameters():
            p.add_(0.2 * th.randn_like(p))
        new.log_std.add_(0.1)
    obs = th.randn(5, OBS + ACT_A + HID)
    d_old, d_new = old.get_distribution(obs), new.get_distribution(obs)
    # SB3 returns the KL per action dimension (TRPO averages it); summed it is the KL of the diagonal Gaussian.
    kl = kl_divergence(d_old, d_new).sum(dim=1)
    mu0, s0 = hand_mean(old, obs), old.log_std.exp()
    mu1, s1 = hand_mean(new, obs), new.log_std.exp()
    closed = (th.log(s1 / s0) + (s0**2 + (mu0 - mu1) ** 2) / (2 * s1**2) - 0.5).sum(dim=1)
    th.testing.assert_close(kl, closed, rtol=1e-5, atol=1e-6)
    assert (kl > 1e-4).all()  # the perturbation of pi_h moved the policy

    # Monte Carlo: KL = E_{a ~ old}[log old(a) - log new(a)], evaluated through the policies' own log-probs.
    gen = th.Generator().manual_seed(0)
    n = 40_000
    with th.no_grad():
        a = (mu0[None] + s0 * th.randn(n, *mu0.shape, generator=gen)).reshape(-1, ACT_B)
        rep = obs.repeat(n, 1)
        _, lp0, _ = old.evaluate_actions(rep, a)
        _, lp1, _ = new.evaluate_actions(rep, a)
    mc = (lp0 - lp1).reshape(n, 5).mean(dim=0)
    th.testing.assert_close(mc, kl.detach(), rtol=0.1, atol=3e-3)


def test_samples_follow_the_conditional_gaussian():
    policy = make_policy()
    obs = th.randn(1, OBS + ACT_A + HID).repeat(50_000, 1)
    th.manual_seed(1)
    with th.no_grad():
        samples = policy.get_distribution(obs).sample()
        mu = hand_mean(policy, obs[:1])[0]
    sigma = policy.log_std.exp().detach()
    th.testing.assert_close(samples.mean(0), mu, atol=4 * sigma.max().item() / math.sqrt(50_000) * 3, rtol=0)
    th.testing.assert_close(samples.std(0), sigma, rtol=0.02, atol=0)


def test_gradient_reaches_the_hidden_confounder():
    policy = make_policy()
    obs = th.randn(32, OBS + ACT_A + HID)
    _, log_prob, _ = policy.evaluate_actions(obs, th.randn(32, ACT_B))
    log_prob.mean().backward()
    grads = [p.grad for p in policy.pi_h.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)


def test_trpo_actor_critic_split_by_name():
    """sb3-contrib TRPO takes every parameter without "value" in its name as an actor parameter."""
    policy = make_policy()
    names = [n for n, _ in policy.named_parameters()]
    confounder = [n for n in names if ".confounder." in n]
    assert confounder and not any("value" in n for n in confounder)
    critic = [n for n in names if n.startswith("mlp_extractor.value_net") or n.startswith("value_net")]
    assert critic and all("value" in n for n in critic)


def test_hidden_action_query_and_mail_variant():
    policy = make_policy()
    assert isinstance(policy.pi_h, HiddenConfounder)
    x = th.randn(7, OBS + ACT_A)
    det = policy.hidden_action(x.numpy(), deterministic=True)
    np.testing.assert_allclose(det, policy.pi_h.mean_net(x).detach().numpy(), rtol=1e-6, atol=1e-6)
    sampled = policy.hidden_action(x.numpy(), deterministic=False, generator=th.Generator().manual_seed(0))
    assert not np.allclose(sampled, det)
    with pytest.raises(ValueError, match=r"obs_act: expected shape \(n, 5\)"):
        policy.hidden_action(np.zeros((2, 4)))
    mail = make_policy(hidden_dim=0)
    assert mail.pi_h is None
    with pytest.raises(ValueError, match="no hidden confounder"):
        mail.hidden_action(x.numpy())
