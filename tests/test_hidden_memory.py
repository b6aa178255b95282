"""DEMER with a hidden memory: pi_h observes its previous hidden action; the simulators, the likelihood (a particle
filter), predictions and save/load carry it (its bit-identical resume: tests/test_likelihood.py)."""

import math
import warnings

import numpy as np
import pytest
import torch as th
from conftest import small_model_kwargs
from gymnasium import spaces

from sb3_demer import DEMER, GAIL, MAIL, TrajectoryDataset, WorldConfig
from sb3_demer.ensemble import Ensemble
from sb3_demer.policies import LOG_STD_RANGE, ConfounderPolicy
from sb3_demer.training.likelihood import LoggedEpisodes, filtered_log_likelihood
from sb3_demer.worlds import toy

MEMORY = {"hidden_memory": True}


def memory_policy(arch=(8, 8), obs_act=3, hid=2, act_b=2, seed=0):
    th.manual_seed(seed)
    mem = hid + 1
    return ConfounderPolicy(spaces.Box(-np.inf, np.inf, (obs_act + mem + hid,)), spaces.Box(-9, 9, (act_b,)),
                            lambda _: 1e-3, obs_act_dim=obs_act, hidden_dim=hid, memory_dim=mem,
                            hidden_net_arch=list(arch), net_arch={"pi": list(arch), "vf": [8]})


def test_the_memory_policy_is_the_gaussian_it_claims_given_its_observation():
    policy = memory_policy()
    ex = policy.mlp_extractor
    obs = th.randn(32, 3 + 3 + 2)
    x, m, eps = obs[:, :3], obs[:, 3:6], obs[:, 6:]
    out = ex.confounder.mean_net(th.cat([x, m], 1))
    log_std = (ex.confounder.log_std + out[:, 2:]).clamp(*LOG_STD_RANGE)
    a_h = out[:, :2] + log_std.exp() * eps
    mu = policy.action_net(ex.policy_net(th.cat([x, a_h], 1)))
    actions = th.randn(32, 2)
    _, log_prob, _ = policy.evaluate_actions(obs, actions)
    hand = th.distributions.Normal(mu, policy.log_std.exp()).log_prob(actions).sum(1)
    th.testing.assert_close(log_prob, hand)
    other = obs.clone()
    other[:, 3:6] += 1.0  # another memory: another hidden action, another response
    assert not th.allclose(policy.get_distribution(other).distribution.mean, mu)
    np.testing.assert_allclose(policy.next_memory(obs.numpy()), np.c_[a_h.detach().numpy(), np.ones(32)], rtol=1e-5)


def test_the_particle_filter_matches_the_kalman_filter_of_a_linear_gaussian_world():
    # a_H_t = rho a_H_{t-1} + sigma_t eps (sigma_1 = 1, then q), a_B_t = a_H_t + r noise: exactly a linear-Gaussian
    # state-space model when pi_h and pi_b are linear (no hidden layers), whose likelihood the Kalman filter gives
    rho, r, n, horizon = 0.9, 0.5, 40, 6
    q = math.sqrt(1 - rho**2)
    policy = memory_policy(arch=(), obs_act=2, hid=1, act_b=1)
    with th.no_grad():
        lin = policy.mlp_extractor.confounder.mean_net[0]  # input <o, a, m_h, started> -> <mean, log_std head>
        lin.weight.zero_(), lin.bias.zero_()
        lin.weight[0, 2] = rho
        lin.weight[1, 3] = math.log(q)
        policy.mlp_extractor.confounder.log_std.zero_()
        policy.action_net.weight.zero_(), policy.action_net.bias.zero_()
        policy.action_net.weight[0, 2] = 1.0  # latent = <o, a, a_H>
        policy.log_std.fill_(math.log(r))
    rng = np.random.default_rng(0)
    h, b = rng.normal(size=n), np.zeros((n, horizon))
    for t in range(horizon):
        h = h if t == 0 else rho * h + q * rng.normal(size=n)
        b[:, t] = h + r * rng.normal(size=n)
    m, p, kalman = np.zeros(n), np.ones(n), np.zeros((n, horizon))
    for t in range(horizon):
        mp, pp = (m, p) if t == 0 else (rho * m, rho**2 * p + q**2)
        s = pp + r**2
        kalman[:, t] = -0.5 * (np.log(2 * np.pi * s) + (b[:, t] - mp) ** 2 / s)
        gain = pp / s
        m, p = mp + gain * (b[:, t] - mp), (1 - gain) * pp
    zeros = th.zeros(n, horizon, 1)
    episodes = LoggedEpisodes(zeros, zeros, th.as_tensor(b[..., None], dtype=th.float32), th.ones(n, horizon),
                              th.ones(n, horizon))
    with th.no_grad():
        ours = filtered_log_likelihood(policy, episodes, 4000, th.Generator().manual_seed(0)).numpy()
    np.testing.assert_allclose(ours.mean(axis=0), kalman.mean(axis=0), atol=0.03)
    assert abs(ours.sum(1) - kalman.sum(1)).max() < 0.2  # every episode's log-likelihood


def _ar_episodes(n, seed, horizon=6, rho=0.95, r=0.5):
    """A hidden AR(1) state seen through noise; the observation (the day) says nothing about it."""
    rng = np.random.default_rng(seed)
    obs = np.broadcast_to(np.arange(horizon, dtype=np.float32)[None, :, None], (n, horizon, 1)).copy()
    act_b = np.zeros((n, horizon, 1), np.float32)
    h = rng.normal(size=n)
    for t in range(horizon):
        h = h if t == 0 else rho * h + math.sqrt(1 - rho**2) * rng.normal(size=n)
        act_b[:, t, 0] = h + r * rng.normal(size=n)
    return TrajectoryDataset.from_arrays(obs, rng.uniform(0, 1, (n, horizon, 1)).astype(np.float32), act_b)


def test_the_likelihood_warm_start_learns_a_persistent_hidden_state_a_memoryless_world_cannot():
    train, test = _ar_episodes(400, 0), _ar_episodes(200, 1)
    scores = {}
    for memory in (False, True):
        model = DEMER(train, lambda o, a, b: o + 1, hidden_dim=1, hidden_memory=memory, n_envs=8, net_arch=[16, 16],
                      seed=0)
        model.pretrain_bc(40, batch_size=384, learning_rate=1e-2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scores[memory] = float(np.nanmean(model.sequence_log_prob_b(test)))
    # without memory the best is the marginal N(0, 1 + r^2) per day (-1.53); the Kalman filter reaches -1.09
    assert scores[False] < -1.5 and scores[True] > scores[False] + 0.15


def test_the_simulators_carry_each_trajectorys_memory_and_restart_it(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(**MEMORY))
    policy = model.world.joint_policy
    joint_env, policy_env = (a.env for a in model.trainer.agents)
    width = policy.memory_dim
    assert joint_env.observation_space.shape == (3 + 1 + width + 1,) and width == 2  # <o, a_A, m, eps>
    obs = joint_env.reset()
    assert np.all(obs[:, 4:6] == 0)  # every trajectory starts with an empty memory
    restarts = 0
    for _ in range(3 * joint_env.data_spec.horizon):
        expected = policy.next_memory(obs)
        obs, _, dones, infos = joint_env.step(np.zeros((joint_env.num_envs, 1), np.float32))
        for i in range(joint_env.num_envs):
            if dones[i]:
                restarts += 1
                np.testing.assert_allclose(infos[i]["terminal_observation"][4:6], expected[i], rtol=1e-5)
                assert np.all(obs[i, 4:6] == 0)
            else:
                np.testing.assert_allclose(obs[i, 4:6], expected[i], rtol=1e-5)
    assert restarts > 0
    state = joint_env.get_state()
    after = [joint_env.step(np.zeros((joint_env.num_envs, 1), np.float32))[0] for _ in range(3)]
    joint_env.set_state(state)
    again = [joint_env.step(np.zeros((joint_env.num_envs, 1), np.float32))[0] for _ in range(3)]
    np.testing.assert_array_equal(np.stack(after), np.stack(again))
    policy_env.reset()
    policy_env.step(np.zeros((policy_env.num_envs, 1), np.float32))
    assert np.all(policy_env._memory[:, 1] == 1) and np.any(policy_env._memory[:, 0] != 0)


def test_a_memory_world_predicts_statefully_saves_loads_and_refuses_row_likelihoods(toy_data, tmp_path):
    train, test, _ = toy_data
    model = DEMER(train, toy.toy_transition, **small_model_kwargs(**MEMORY, likelihood_lr=1e-3, val_fraction=0.2,
                                                                  select_every=1))
    model.learn(2 * model.steps_per_iteration)
    obs, act_a, act_b = test.flat()
    o, a = obs[:6], act_a[:6]
    first, second = model.predict_action_b(o, a), model.predict_action_b(o, a)
    assert not np.allclose(first, second)  # the second call is each row's next step: its memory is not empty
    model.start_episodes([0, 1])
    third = model.predict_action_b(o, a)
    np.testing.assert_allclose(third[:2], first[:2], rtol=1e-6)  # rows 0 and 1 started again
    assert not np.allclose(third[2:], first[2:])
    model.start_episodes()
    np.testing.assert_allclose(model.predict_action_b(o, a), first, rtol=1e-6)
    h1 = model.predict_hidden(o, a)  # at an episode's first step; the memory it leaves is <h1, 1>
    np.testing.assert_allclose(model.world._memory, np.c_[h1, np.ones(6)], rtol=1e-5)
    assert not np.allclose(model.predict_hidden(o, a, memory=h1), h1)
    with pytest.raises(ValueError, match=r"memory: expected the previous hidden actions, shape \(6, 1\), found \(6, 2\)"):
        model.predict_hidden(o, a, memory=np.zeros((6, 2)))
    with pytest.raises(ValueError, match="hidden_memory: this world's response depends on each episode's past"):
        model.log_prob_b(obs, act_a, act_b)
    per_step = model.sequence_log_prob_b(test, seed=3)
    assert per_step.shape == test.mask.shape and np.isfinite(per_step[test.mask]).all()
    assert np.isnan(per_step[~test.mask]).all()
    model.save(tmp_path / "mem.zip")
    loaded = DEMER.load(tmp_path / "mem.zip", transition=toy.toy_transition)
    assert loaded.hidden_memory and loaded.world.config.memory_dim == 2
    np.testing.assert_allclose(loaded.sequence_log_prob_b(test, seed=3), per_step, rtol=1e-6)
    np.testing.assert_allclose(loaded.predict_action_b(o, a), first, rtol=1e-6)
    responses, hidden = loaded.predict_episodes(test)
    assert responses.shape == test.act_b.shape and hidden.shape == test.mask.shape + (1,)
    np.testing.assert_allclose(responses[:6], loaded.world.predict_episodes(test.subset(np.arange(6)))[0], rtol=1e-5)
    with pytest.raises(ValueError, match="an ensemble scores its members' disagreement row by row"):
        Ensemble.from_members([model, loaded])


def test_memory_needs_demer_and_a_hidden_confounder(toy_data):
    with pytest.raises(ValueError, match="hidden_memory: a hidden memory needs a hidden confounder, found hidden_dim = 0"):
        WorldConfig(hidden_dim=0, hidden_memory=True)
    for cls in (MAIL, GAIL):
        with pytest.raises(ValueError, match=f"hidden_memory: {cls.__name__} has no hidden confounder"):
            cls(toy_data[0], toy.toy_transition, hidden_memory=True)
    with pytest.raises(ValueError, match="hidden_memory: expected True or False, found 'yes'"):
        DEMER(toy_data[0], toy.toy_transition, hidden_memory="yes")
    with pytest.raises(ValueError, match="ensembles of such worlds are not supported"):
        Ensemble("DEMER", toy_data[0], toy.toy_transition, n_members=2, hidden_memory=True)


def test_a_platform_policy_trains_in_a_memory_world_whose_rows_restart_with_their_trajectories(toy_data):
    from stable_baselines3 import PPO

    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(**MEMORY))
    reward = lambda o, a, b: -np.abs(b[:, 0])  # noqa: E731
    venv, env = model.make_vec_env(4, reward_fn=reward, seed=0), model.make_env(reward_fn=reward)
    own = venv.model  # each env predicts with a memory of its own
    assert own is not model.world and own.joint_policy is model.world.joint_policy
    venv.reset()
    horizon = int(model.spec.lengths.max())
    for _ in range(horizon - 1):
        _, _, dones, _ = venv.step(np.full((4, 1), 0.5, np.float32))
        env.reset(seed=0)  # another env of the same world, one row, restarting at every step
        env.step(np.array([0.5], np.float32))
        assert not dones.any() and own._memory.shape == (4, 2) and np.all(own._memory[:, 1] == 1)
    # every toy episode has the same length: all four end at once and their memories restart
    _, _, dones, _ = venv.step(np.full((4, 1), 0.5, np.float32))
    assert dones.all() and np.all(own._memory == 0)
    venv.step(np.full((4, 1), 0.5, np.float32))
    assert np.all(own._memory[:, 1] == 1) and model.world._memory is None
    PPO("MlpPolicy", venv, n_steps=16, batch_size=32, seed=0).learn(64)
