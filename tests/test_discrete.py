"""Discrete platform actions and responses: spaces from the data, one-hot coding, exact categorical likelihoods,
the four methods end to end, envs for any SB3 algorithm, the metrics of discrete variables, clear errors."""

import copy

import numpy as np
import pandas as pd
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_demer import DEMER, GAIL, MAIL, SUP, TrajectoryDataset, load_any
from sb3_demer.data import CategoricalCoding
from sb3_demer.ensemble import Ensemble
from sb3_demer.evaluation.metrics import (
    fidelity_report,
    joint_distribution_error,
    rate_trend_correlation,
    simulate_open_loop,
)
from sb3_demer.platform import PlatformPolicy, train_platform_policy
from tests.conftest import small_model_kwargs
from wrappers.common import PolicySampler, to_actions, to_features


class ClickTransition:
    """A small world: o = (taste, last click); the platform shows one of 3 items, the user clicks (0/1) or leaves."""

    def __call__(self, obs, act_a, act_b):
        out = np.array(obs, np.float32, copy=True)
        out[:, 1] = act_b[:, 0]
        return out

    def terminal(self, obs, act_a, act_b):
        return np.asarray(act_b)[:, 1] > 0.5


def click_logs(n=50, horizon=6, seed=0):
    """Logs of ClickTransition's world: int items, bool (clicked, left), sessions ending when the user leaves."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, horizon, 2), np.float32)
    act_a = np.zeros((n, horizon, 1), np.int64)
    act_b = np.zeros((n, horizon, 2), bool)
    lengths = np.full(n, horizon)
    o = np.stack([rng.uniform(-1, 1, n), np.zeros(n)], axis=1).astype(np.float32)
    running = np.ones(n, bool)
    for t in range(horizon):
        a = rng.integers(0, 3, n)
        h = rng.normal(size=n)  # hidden: drives both decisions
        click = rng.random(n) < 1 / (1 + np.exp(-(o[:, 0] * (a - 1) + h)))
        leave = rng.random(n) < 1 / (1 + np.exp(2.0 + h))
        obs[:, t], act_a[:, t, 0], act_b[:, t, 0], act_b[:, t, 1] = o, a, click, leave
        ended = running & leave
        lengths[ended] = t + 1
        running &= ~leave
        o = ClickTransition()(o, a[:, None], act_b[:, t].astype(np.float32))
    return TrajectoryDataset.from_arrays(obs, act_a, act_b, lengths=lengths)


def clicks_reward(obs, act_a, act_b):
    return act_b[:, 0] * (1.0 + act_a[:, 0])


# ---------------------------------------------------------------------------------------------------- the data
def test_spaces_are_inferred_from_dtypes_or_declared_and_survive_every_round_trip(tmp_path):
    data = click_logs()
    assert data.act_a_space == spaces.Discrete(3) and data.act_b_space == spaces.MultiBinary(2)
    both_int = TrajectoryDataset.from_arrays(data.obs, np.concatenate([data.act_a, data.act_a * 2], 2).astype(int),
                                             data.act_b)
    assert both_int.act_a_space == spaces.MultiDiscrete([3, 5])
    assert TrajectoryDataset.from_arrays(data.obs, data.act_a.astype(int), data.act_b,
                                         act_a_space=spaces.Box(-1, 9, (1,))).act_a_space is None
    declared = TrajectoryDataset.from_arrays(data.obs, data.act_a.astype(np.float32), data.act_b.astype(bool),
                                             act_a_space=spaces.Discrete(4), lengths=data.lengths)
    assert declared.act_a_space == spaces.Discrete(4) and declared.spec().act_a_width == 4
    for part in data.split(0.3, seed=0):
        assert (part.act_a_space, part.act_b_space) == (data.act_a_space, data.act_b_space)
    df = declared.to_dataframe()
    before = df.copy()
    assert isinstance(df["act_a_0"].dtype, pd.CategoricalDtype) and df["act_b_0"].dtype == bool
    cols = ("episode", "step", ["obs_0", "obs_1"], ["act_a_0"], ["act_b_0", "act_b_1"])
    back = TrajectoryDataset.from_dataframe(df, *cols)
    assert back.act_a_space == spaces.Discrete(4)  # every category of the space, seen or not
    assert back.act_b_space == spaces.MultiBinary(2) and np.array_equal(back.lengths, data.lengths)
    df.to_parquet(tmp_path / "logs.parquet")  # parquet keeps integer categories as integers: the seen ones count
    assert TrajectoryDataset.from_parquet(tmp_path / "logs.parquet", *cols).act_a_space == spaces.Discrete(3)
    assert TrajectoryDataset.from_parquet(tmp_path / "logs.parquet", *cols,
                                          act_a_space=spaces.Discrete(4)).act_a_space == spaces.Discrete(4)
    pd.testing.assert_frame_equal(df, before)
    declared.to_npz(tmp_path / "logs.npz")
    npz = TrajectoryDataset.from_npz(tmp_path / "logs.npz")
    assert (npz.act_a_space, npz.act_b_space) == (spaces.Discrete(4), spaces.MultiBinary(2))
    labels = pd.DataFrame({"ep": [0, 0, 1], "t": [0, 1, 0], "o": [0.1, 0.2, 0.3], "units": [0, 2, 1],
                           "choice": pd.Categorical(["b", "a", "b"], categories=["a", "b", "c"])})
    mixed = TrajectoryDataset.from_dataframe(labels, "ep", "t", ["o"], ["choice"], ["units"])
    assert mixed.act_a_space == spaces.Discrete(3) and mixed.act_b_space == spaces.Discrete(3)
    assert mixed.act_a[0, :2, 0].tolist() == [1.0, 0.0]  # the categorical's codes


def _frame(**columns):
    base = {"ep": ["u1", "u1", "u2"], "t": [0, 1, 0], "o": [0.1, 0.2, 0.3], "item": [0, 1, 2], "click": [True, False, True]}
    return pd.DataFrame({**base, **columns})


BAD = [
    ("float in a declared column", _frame(item=[0.0, 1.5, 2.0]), {"act_a_space": spaces.Discrete(3)}, ValueError,
     "act_a: 'item' takes the categories 0 .. 2 (Discrete(3)), found a non-integer value, 1.5, at episode 'u1' "
     "(row 0), step 1"),
    ("category out of range", _frame(item=[0, 1, 7]), {"act_a_space": spaces.Discrete(3)}, ValueError,
     "act_a: 'item' takes the categories 0 .. 2 (Discrete(3)), found a category out of range, 7.0, at episode 'u2'"),
    ("negative count", _frame(item=[0, -1, 2]), {}, ValueError,
     "act_a: 'item' holds integer categories (counts), which start at 0; found the negative value -1.0 at episode "
     "'u1' (row 0), step 1"),
    ("mixed types", _frame(item=[0, "one", 2]), {}, TypeError,
     "act_a: column 'item' expected numeric, boolean or categorical values, found mixed types ['int', 'str']"),
    ("mixed field", _frame(item=[0, 1, 2], click=[0.5, 1.0, 0.0]), {"b2": True}, ValueError,
     "act_b: columns ['click'] are discrete (integer, boolean or categorical) and ['spend'] continuous"),
    ("start other than 0", _frame(), {"act_a_space": spaces.Discrete(3, start=1)}, ValueError,
     "act_a_space: expected categories starting at 0"),
    ("declared columns disagree", _frame(), {"act_a_space": spaces.MultiDiscrete([3, 3])}, ValueError,
     "act_a_space: MultiDiscrete([3 3]) has 2 column(s), found 1 act_a column(s)"),
]


@pytest.mark.parametrize("case,df,kwargs,error,message", BAD, ids=[c[0] for c in BAD])
def test_bad_discrete_input_is_refused_naming_the_column_episode_and_step(case, df, kwargs, error, message):
    act_b = ["click"]
    if kwargs.pop("b2", False):
        df = df.assign(click=[True, False, True], spend=[0.5, 1.0, 0.0])
        act_b = ["click", "spend"]
    before = df.copy()
    with pytest.raises(error) as info:
        TrajectoryDataset.from_dataframe(df, "ep", "t", ["o"], ["item"], act_b, **kwargs)
    assert message in str(info.value)
    pd.testing.assert_frame_equal(df, before)


# ---------------------------------------------------------------------------------------------------- coding
def test_one_hot_coding_round_trips_and_samplers_draw_the_policy_probabilities():
    space = spaces.MultiDiscrete([3, 2])
    codes = np.array([[0, 1], [2, 0], [1, 1]])
    coding = CategoricalCoding(space)
    feats = coding.normalize(codes)
    assert feats.tolist() == [[1, 0, 0, 0, 1], [0, 0, 1, 1, 0], [0, 1, 0, 0, 1]]
    assert np.array_equal(coding.denormalize(feats), codes) and np.array_equal(to_actions(space, feats), codes)
    assert to_actions(spaces.Discrete(3), th.tensor([[0.1, 0.7, 0.2]])).tolist() == [1]

    from stable_baselines3.common.policies import ActorCriticPolicy

    th.manual_seed(0)
    for space in (spaces.Discrete(3), spaces.MultiBinary(2)):
        policy = ActorCriticPolicy(spaces.Box(-np.inf, np.inf, (2,), np.float32), space, lambda _: 1e-3)
        obs = np.tile(np.array([[0.5, -1.0]], np.float32), (20_000, 1))
        sampler = PolicySampler(policy, space)
        draws = sampler(obs, th.Generator().manual_seed(1))
        again = sampler(obs, th.Generator().manual_seed(1))
        assert np.array_equal(draws, again)  # the caller's generator decides
        dist = policy.get_distribution(th.as_tensor(obs[:1])).distribution
        probs = dist.probs.detach().numpy()[0]
        if isinstance(space, spaces.Discrete):
            assert np.allclose(draws.mean(0), probs, atol=0.015)  # one-hot shares = probabilities
            assert sampler(obs[:1], None, deterministic=True)[0].argmax() == probs.argmax()
        else:
            assert np.allclose(draws[:, [1, 3]].mean(0), probs, atol=0.015)  # each column's share of 1
            assert to_actions(space, sampler(obs[:1], None, True))[0].tolist() == (probs > 0.5).astype(int).tolist()


def test_categorical_heads_give_exact_log_probabilities_and_entropy_given_the_noise():
    data = click_logs()
    model = DEMER(data, ClickTransition(), hidden_dim=2, **small_model_kwargs())
    world, policy = model.world, model.world.joint_policy
    obs, act_a, act_b = data.flat()
    x = th.as_tensor(np.concatenate([world.spec.obs_norm.normalize(obs[:7]), world.spec.act_a_norm.normalize(act_a[:7]),
                                     np.random.default_rng(0).normal(size=(7, 2)).astype(np.float32)], 1))
    latent = policy.mlp_extractor.forward_actor(x)
    p1 = th.sigmoid(policy.action_net(latent)).detach()  # Bernoulli heads of (clicked, left)
    y = th.as_tensor(act_b[:7])
    hand = (y * p1.log() + (1 - y) * (1 - p1).log()).sum(1)
    _, log_prob, entropy = policy.evaluate_actions(x, y)
    assert th.allclose(log_prob.detach(), hand, atol=1e-5)
    assert th.allclose(entropy.detach(), -(p1 * p1.log() + (1 - p1) * (1 - p1).log()).sum(1), atol=1e-5)
    # the marginal over the hidden noise: log mean_s p(a_B | o, a_A, eps_s), the same draws as log_prob_b's
    s = 32
    eps = th.randn(s, 7, 2, generator=th.Generator().manual_seed(5))
    xs = th.cat([x[:, :-2].expand(s, 7, -1), eps], 2).reshape(s * 7, -1)
    p = th.sigmoid(policy.action_net(policy.mlp_extractor.forward_actor(xs))).detach().reshape(s, 7, 2)
    lik = (y * p + (1 - y) * (1 - p)).prod(2)
    expected = th.log(lik.mean(0)).numpy()
    assert np.allclose(world.log_prob_b(obs[:7], act_a[:7], act_b[:7], n_samples=s, seed=5), expected, atol=1e-5)
    # TRPO's KL between the policy at two inputs (as TRPO takes it: the old distribution copied): per head Bernoulli
    x2 = x.clone()
    x2[:, 0] += 3.0
    with th.no_grad():
        policy.action_net.weight.mul_(100.0)  # SB3 starts the heads near uniform; make the two inputs differ
        old = copy.copy(policy.get_distribution(x))
        new = policy.get_distribution(x2)
        q1, q2 = old.distribution.probs, new.distribution.probs
        hand_kl = q2 * (q2 / q1).log() + (1 - q2) * ((1 - q2) / (1 - q1)).log()
        kl = kl_divergence(new, old)
    assert kl.shape == (7, 2) and th.allclose(kl, hand_kl, rtol=1e-4, atol=1e-7) and hand_kl.sum() > 1e-2


# ---------------------------------------------------------------------------------------------------- methods
@pytest.mark.parametrize("cls", [SUP, GAIL, MAIL, DEMER])
def test_every_method_trains_predicts_saves_and_hosts_a_discrete_platform(cls, tmp_path):
    data = click_logs()
    kwargs = {"seed": 0, "net_arch": [16, 16]} if cls is SUP else small_model_kwargs()
    if cls is DEMER:
        kwargs["hidden_dim"] = 2
    model = cls(data, ClickTransition(), **kwargs)
    model.learn(3 * data.n_steps if cls is SUP else 2 * cls.iteration_steps(2, 16, data.horizon))
    obs, act_a, act_b = data.flat()
    b = model.predict_action_b(obs[:40], act_a[:40], deterministic=False)
    assert b.shape == (40, 2) and set(np.unique(b)) <= {0.0, 1.0}
    lp = model.world.log_prob_b(obs, act_a, act_b)
    assert np.isfinite(lp).all() and (lp <= 0).all()
    if model.world.learns_platform:
        a = model.world.predict_action_a(obs[:40], deterministic=False)
        assert set(np.unique(a)) <= {0.0, 1.0, 2.0} and (model.world.log_prob_a(obs, act_a) <= 0).all()
    model.save(tmp_path / "m.zip")
    back = load_any(tmp_path / "m.zip", transition=ClickTransition())
    assert back.world.spec.act_a_space == spaces.Discrete(3) and back.world.spec.act_b_space == spaces.MultiBinary(2)
    assert np.allclose(back.world.log_prob_b(obs, act_a, act_b), lp, atol=1e-6)
    assert np.array_equal(back.predict_action_b(obs, act_a), model.predict_action_b(obs, act_a))

    env = model.make_env(reward_fn=clicks_reward)
    assert env.action_space == spaces.Discrete(3)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)
    for algo in (PPO, A2C, DQN):
        kw = {"n_steps": 8} if algo is not DQN else {"learning_starts": 8, "buffer_size": 200}
        algo("MlpPolicy", model.make_vec_env(4, clicks_reward, seed=0), seed=0, **kw).learn(64)


def test_the_terminal_rule_ends_simulated_sessions_and_the_time_limit_the_others():
    data = click_logs()
    model = SUP(data, ClickTransition(), seed=0, net_arch=[8])
    model.learn(30 * data.n_steps)
    venv = model.make_vec_env(64, clicks_reward, seed=0)
    venv.reset()
    ended = truncated = 0
    for _ in range(3 * data.horizon):
        _, _, dones, infos = venv.step(np.random.default_rng(0).integers(0, 3, 64))
        for done, info in zip(dones, infos, strict=True):
            if done:
                left = info["terminal_observation"] is not None and not info.get("TimeLimit.truncated", False)
                ended += left
                truncated += info.get("TimeLimit.truncated", False)
    assert ended > 0 and truncated > 0
    env = model.make_env(reward_fn=clicks_reward)
    env.reset(seed=0)
    outcomes = set()
    for _ in range(400):
        _, _, terminated, trunc, info = env.step(1)
        if terminated or trunc:
            assert terminated == bool(info["act_b"][1] > 0.5) and not (terminated and trunc)
            outcomes.add("terminated" if terminated else "truncated")
            env.reset()
    assert outcomes == {"terminated", "truncated"}
    with pytest.raises(ValueError, match=r"action: expected categories of Discrete\(3\)"):
        env.step(3)
    with pytest.raises(ValueError, match=r"act_a: expected categories of Discrete\(3\)"):
        model.predict_action_b(data.obs[0, :2], np.array([[0.0], [1.5]]))
    # random starts under a terminal rule: logged steps of the episodes, then up to the longest logged length
    from wrappers.simulated import JointAgentVecEnv

    spec = model.world.spec
    env = JointAgentVecEnv(spec, ClickTransition(), 256, lambda o, a, b: np.zeros(len(o)), replay_act_a=np.zeros(
        (data.n_episodes, data.horizon, 3), np.float32), start_obs=data.obs, seed=0)
    env.reset()
    state = env.get_state()
    assert (state["offset"] < data.lengths[state["episode"]]).all() and (state["offset"] > 0).any()
    assert np.array_equal(state["length"], data.horizon - state["offset"])
    assert np.allclose(state["obs_raw"], data.obs[state["episode"], state["offset"]])


def test_discrete_platform_policies_and_options_that_have_no_discrete_meaning(tmp_path):
    data = click_logs()
    model = SUP(data, ClickTransition(), seed=0, net_arch=[8])
    model.learn(data.n_steps)
    policy = train_platform_policy(model.make_vec_env(8, clicks_reward, seed=0), "PPO", 256, seed=0,
                                   algo_kwargs={"n_steps": 16, "batch_size": 64})
    obs = data.flat()[0][:30]
    acts = policy(obs)
    assert acts.shape == (30, 1) and set(np.unique(acts)) <= {0.0, 1.0, 2.0}
    policy.save(tmp_path / "p.zip")
    assert np.array_equal(PlatformPolicy.load(tmp_path / "p.zip")(obs), acts)
    warm = train_platform_policy(model.make_vec_env(8, clicks_reward, seed=0), "PPO", 16, seed=0,
                                 algo_kwargs={"n_steps": 2, "batch_size": 16}, warm_start=data.flat()[:2])
    assert set(np.unique(warm(obs))) <= {0.0, 1.0, 2.0}
    with pytest.raises(ValueError, match="base_policy: a residual policy adjusts continuous programs"):
        train_platform_policy(model.make_vec_env(8, clicks_reward), base_policy=lambda o: o[:, :1], residual_scale=1)
    with pytest.raises(ValueError, match="platform_min_std: a discrete a_A"):
        DEMER(data, ClickTransition(), platform_min_std=0.5, **small_model_kwargs())
    with pytest.raises(ValueError, match="act_a_margin: a discrete a_A"):
        DEMER(data, ClickTransition(), act_a_margin=0.1, **small_model_kwargs())


# ---------------------------------------------------------------------------------------------------- metrics
def test_fidelity_report_judges_discrete_columns_by_category(tmp_path):
    data = click_logs(n=80)
    train, test = data.split(0.5, seed=0)
    model = SUP(train, ClickTransition(), seed=0, net_arch=[8])
    model.learn(train.n_steps)
    res = fidelity_report({"SUP": model}, train, test, ClickTransition(), {"clicked": 0, "left": 1},
                          str(tmp_path), n_samples=2)["SUP"]
    sim = simulate_open_loop(model, test, ClickTransition())
    assert sim.act_b_space == spaces.MultiBinary(2)
    d = res["distribution"]["clicked"]
    assert d["bin_edges"] == [-0.5, 0.5, 1.5]  # one bin per category
    real_share = test.act_b[test.mask][:, 0].mean()
    assert np.isclose(d["real_share"][1], real_share)
    assert np.isclose(d["total_variation"], abs(d["sim_share"][1] - real_share), atol=1e-9)
    trend = rate_trend_correlation(sim, test, 0, 2)
    assert np.isclose(trend["pearson"], res["trend"]["clicked"]["pearson"])
    assert np.isclose(trend["per_category"][0], trend["per_category"][1])  # rates of 0 and 1 move together
    assert "TV clicked" in (tmp_path / "report.md").read_text()


def test_joint_outcomes_by_hand_and_an_ensemble_answers_the_most_frequent_category():
    data = click_logs(n=40)

    class Fixed:  # answers (clicked, not left) at every row
        def predict_action_b(self, obs, act_a, deterministic=False, generator=None):
            return np.tile([1.0, 0.0], (obs.shape[0], 1))

    joint = joint_distribution_error(Fixed(), data)
    real = data.act_b[data.mask]
    assert joint["outcomes"] == [[0, 0], [0, 1], [1, 0], [1, 1]] and joint["sim_share"] == [0.0, 0.0, 1.0, 0.0]
    assert np.isclose(joint["total_variation"], 1 - ((real[:, 0] == 1) & (real[:, 1] == 0)).mean())
    assert np.isclose(sum(joint["real_share"]), 1.0)

    members = []
    for seed in range(3):
        m = SUP(data, ClickTransition(), seed=seed, net_arch=[8])
        m.learn(2 * data.n_steps)
        members.append(m)
    ens = Ensemble.from_members(members)
    obs, act_a, _ = data.flat()
    votes = np.stack([m.predict_action_b(obs, act_a) for m in members])
    assert np.array_equal(ens.predict_action_b(obs, act_a), (votes.sum(0) >= 2).astype(np.float32))  # majority of 3
    assert set(np.unique(ens.predict_action_b(obs, act_a, deterministic=False))) <= {0.0, 1.0}


def test_to_features_is_one_hot_per_column():
    out = to_features(spaces.MultiBinary(3), np.array([[1, 0, 1]]))
    assert out.tolist() == [[0, 1, 1, 0, 0, 1]]


def test_absorbing_states_pad_ended_sessions_for_the_discriminator_and_pay_the_end(tmp_path):
    from sb3_demer.discriminator import CompatibleDiscriminator
    from sb3_demer.worlds import toy
    from wrappers.simulated import JointAgentVecEnv

    data = click_logs()
    kwargs = small_model_kwargs()
    kwargs["disc_kwargs"] = {**kwargs["disc_kwargs"], "absorbing": True}
    model = DEMER(data, ClickTransition(), **kwargs)
    real = model.trainer.discriminator.real
    left_at_end = data.act_b[np.arange(data.n_episodes), data.lengths - 1, 1] > 0.5
    expected = int(((data.horizon - data.lengths) * left_at_end).sum())  # padded to the longest session
    n_fit = model.trainer.discriminator.real[0].shape[0] - expected
    assert n_fit == data.n_steps and int(real[3].sum()) == expected > 0
    assert th.all(real[0][n_fit:] == 0) and th.all(real[3][:n_fit] == 0)
    model.learn(model.steps_per_iteration)
    model.save(tmp_path / "abs.zip")
    back = DEMER.load(tmp_path / "abs.zip", data=data, transition=ClickTransition())
    assert back.trainer.disc_config.absorbing and back.trainer.discriminator.discriminator.absorbing
    # the saved discriminator, rebuilt with its absorbing input, scores programs as the trained one does
    loaded = DEMER.load(tmp_path / "abs.zip", transition=ClickTransition())
    obs, act_a, _ = data.flat()
    assert np.allclose(loaded.discriminator_score()(obs, act_a), model.discriminator_score()(obs, act_a))
    venv = loaded.make_vec_env(4, lambda o, a, b: b[:, 0].astype(float), penalty="discriminator", seed=0)
    venv.reset()
    _, rewards, _, infos = venv.step(np.zeros(4, dtype=np.int64))
    assert np.all(np.isfinite(rewards)) and all(i["penalty"] >= 0 for i in infos)

    # every simulated session ends at its first step (the response says "left"): 5 absorbing steps each, paid
    # r_abs * gamma (1 - gamma^5) / (1 - gamma) at the end and recorded for the discriminator
    spec = model.world.spec
    env = JointAgentVecEnv(spec, ClickTransition(), 8, lambda o, a, b: np.zeros(len(o)), replay_act_a=spec.act_a_norm
                           .normalize(data.act_a), seed=0, absorbing=(lambda: 2.0, 0.5))
    env.reset()
    _, rewards, dones, infos = env.step(np.tile([0, 1], (8, 1)))
    assert dones.all() and not any(i.get("TimeLimit.truncated", False) for i in infos)
    assert np.allclose(rewards, 2.0 * 0.5 * (1 - 0.5**5) / 0.5)
    samples = env.generated_samples()
    assert samples[0].shape[0] == 8 + 8 * 5 and samples[3].sum() == 8 * 5 and not samples[3][:8].any()

    with pytest.raises(ValueError, match="absorbing: this discriminator has no absorbing input"):
        CompatibleDiscriminator(2, 3, 4)(th.zeros(1, 2), th.zeros(1, 3), None, th.ones(1))
    toy_data, _ = toy.generate_toy_data(10, seed=0)
    with pytest.raises(ValueError, match="absorbing: absorbing states pad the episodes a terminal rule ends"):
        DEMER(toy_data, toy.toy_transition, disc_kwargs={"absorbing": True}, n_envs=4)
