import glob
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_demer import DEMER, MAIL, TrajectoryDataset, load_any
from sb3_demer.worlds import toy
from tests.conftest import all_params, small_model_kwargs


@pytest.mark.parametrize("algo", ["TRPO", "PPO"])
def test_both_algorithms_train_with_continuous_counters(toy_data, algo):
    model = DEMER(toy_data[0], toy.toy_transition, algo=algo, **small_model_kwargs())
    before = all_params(model).clone()
    per_iter = model.steps_per_iteration
    assert per_iter == 2 * 2 * 16 * 8
    model.learn(2 * per_iter)
    assert model.num_timesteps == 2 * per_iter
    for agent in model.trainer.agents:
        assert agent.algo.num_timesteps == per_iter  # each agent: half of the total
        assert agent.iteration == 4  # K = 2 rollouts per iteration, never restarted
        assert agent.algo._current_progress_remaining == pytest.approx(0.0)
        assert agent.algo.policy is (model.world.joint_policy if agent.name == "pi_hb" else model.world.platform_policy)
    assert model.trainer.discriminator.n_disc_updates == 2
    assert not th.allclose(before, all_params(model))


def test_schedules_run_once_over_the_whole_training(toy_data, tmp_path):
    model = DEMER(toy_data[0], toy.toy_transition, tensorboard_log=str(tmp_path),
                  **small_model_kwargs(agent_kwargs={"learning_rate": lambda p: 1e-3 * p}))
    model.learn(3 * model.steps_per_iteration)
    ea = EventAccumulator(glob.glob(str(tmp_path / "DEMER_1"))[0])
    ea.Reload()
    lrs = [e.value for e in ea.Scalars("pi_a/train/learning_rate")]
    assert len(lrs) >= 4
    assert all(a > b for a, b in zip(lrs, lrs[1:], strict=False))  # one decreasing schedule, never restarted


def test_tensorboard_has_both_agents_disc_and_hparams(toy_data, tmp_path):
    model = MAIL(toy_data[0], toy.toy_transition, tensorboard_log=str(tmp_path), **small_model_kwargs())
    model.learn(2 * model.steps_per_iteration, tb_log_name="run")
    ea = EventAccumulator(str(tmp_path / "run_1"))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    for tag in ("disc/loss_hb", "disc/loss_a", "disc/acc_real_hb", "disc/acc_gen_a", "pi_a/train/value_loss",
                "pi_hb/train/value_loss", "pi_a/rollout/ep_rew_mean", "pi_hb/time/fps"):
        assert tag in tags, tag
    assert len(ea.Scalars("disc/loss_hb")) == 2
    # one x-axis, the steps of both agents together: every group ends in the last iteration (an agent's own
    # step count would end at half the total)
    last = {tag: ea.Scalars(tag)[-1].step for tag in ("disc/loss_hb", "pi_a/train/value_loss",
                                                      "pi_hb/train/value_loss")}
    assert last["disc/loss_hb"] == model.num_timesteps, last
    assert all(model.num_timesteps - model.steps_per_iteration < s <= model.num_timesteps for s in last.values()), last
    plugins = ea.PluginTagToContent("hparams") if hasattr(ea, "PluginTagToContent") else {}
    assert plugins, "hyper-parameters are logged"


def test_same_seed_same_result(toy_data):
    runs = []
    for _ in range(2):
        model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
        model.learn(model.steps_per_iteration)
        runs.append(all_params(model))
    th.testing.assert_close(runs[0], runs[1], rtol=0, atol=0)


def test_save_load_round_trip_is_exact(toy_data, tmp_path):
    train, test, _ = toy_data
    model = DEMER(train, toy.toy_transition, **small_model_kwargs())
    model.learn(model.steps_per_iteration)
    path = tmp_path / "world.zip"
    model.save(path)
    loaded = DEMER.load(path, transition=toy.toy_transition)
    obs, act_a, _ = test.flat()
    np.testing.assert_array_equal(model.predict_action_a(obs), loaded.predict_action_a(obs))
    np.testing.assert_array_equal(model.predict_action_b(obs, act_a), loaded.predict_action_b(obs, act_a))
    np.testing.assert_array_equal(model.predict_hidden(obs, act_a), loaded.predict_hidden(obs, act_a))
    assert loaded.num_timesteps == model.num_timesteps
    assert isinstance(load_any(path), DEMER)
    with pytest.raises(ValueError, match="pass data= to load"):
        loaded.learn(10)
    again = DEMER.load(path, data=train, transition=toy.toy_transition)
    again.learn(again.steps_per_iteration, reset_num_timesteps=False)
    assert again.num_timesteps == 2 * model.steps_per_iteration
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        assert {"meta.json", "spec.npz", "policy_a.pt", "joint.pt", "disc_discriminator.pt"} <= names


def test_load_refuses_bad_files(toy_data, tmp_path):
    model = MAIL(toy_data[0], toy.toy_transition, **small_model_kwargs())
    path = tmp_path / "mail.zip"
    model.save(path)
    with pytest.raises(ValueError, match="holds a MAIL model, not DEMER"):
        DEMER.load(path)
    truncated = tmp_path / "cut.zip"
    truncated.write_bytes(path.read_bytes()[: 2000])
    with pytest.raises(ValueError, match="not a complete, safe sb3_demer file"):
        MAIL.load(truncated)
    with pytest.raises(FileNotFoundError):
        MAIL.load(tmp_path / "nothing.zip")


def test_predictions_check_their_input(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    assert model.predict_action_a(np.array([1.0, 1.0, 9.0])).shape == (1,)  # one observation in, one action out
    with pytest.raises(ValueError, match=r"obs: expected shape \(3,\) or \(n, 3\), found \(2, 2\)"):
        model.predict_action_a(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="act_a: expected 2 rows as obs, found 3"):
        model.predict_action_b(np.zeros((2, 3)), np.zeros((3, 1)))


def test_reconstructed_env_hosts_an_sb3_policy(toy_data, tmp_path):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    reward = lambda o, a, b: b[:, 0] - 0.5 * a[:, 0]  # noqa: E731
    env = model.make_env(reward_fn=reward)
    sb3_check_env(env, warn=False)
    obs, _ = env.reset(seed=0)
    total, steps, truncated = 0.0, 0, False
    while not truncated:
        obs, r, terminated, truncated, info = env.step(env.action_space.sample())
        total, steps = total + r, steps + 1
        assert not terminated and "act_b" in info
    assert steps == toy.HORIZON
    path = tmp_path / "w.zip"
    model.save(path)
    env2 = gym.make("sb3_demer/Reconstructed-v0", path=str(path), transition=toy.toy_transition, reward_fn=reward)
    agent = PPO("MlpPolicy", env2, n_steps=64, batch_size=32, n_epochs=1, seed=0)
    agent.learn(128)
    assert agent.num_timesteps >= 128


def test_user_callback_sees_the_reconstruction(toy_data):
    class Counter(BaseCallback):
        def __init__(self):
            super().__init__()
            self.steps, self.rollouts, self.started = 0, 0, 0

        def _on_training_start(self):
            self.started += 1

        def _on_step(self):
            self.steps += 1
            return True

        def _on_rollout_end(self):
            self.rollouts += 1

    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    cb = Counter()
    model.learn(model.steps_per_iteration, callback=cb)
    assert cb.model is model and cb.started == 1
    assert cb.rollouts == 4 and cb.steps == 4 * toy.HORIZON


def test_callback_can_stop_training(toy_data):
    class Stop(BaseCallback):
        def _on_step(self):
            return False

    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    model.learn(10 * model.steps_per_iteration, callback=Stop())
    assert model.num_timesteps == 16  # one step of the first agent


def test_behaviour_cloning_warm_start_fits_the_logs(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    first = model.pretrain_bc(1)
    later = model.pretrain_bc(10)
    assert later["pi_a"] < first["pi_a"] and later["pi_hb"] < first["pi_hb"]


def _bad_transition_shape(o, a, b):
    return o[:, :2]


@pytest.mark.parametrize("kwargs,error,message", [
    ({"transition": _bad_transition_shape}, ValueError, r"transition: expected next_obs of shape \(8, 3\)"),
    ({"transition": lambda o, a, b: 1 / 0}, ValueError, "transition: calling it on 8 logged steps raised"),
    ({"transition": "not callable"}, TypeError, "transition: expected a callable"),
    ({"n_envs": 0}, ValueError, "n_envs: expected an integer >= 1, found 0"),
    ({"n_generator_steps": 0}, ValueError, "n_generator_steps: expected an integer >= 1"),
    ({"algo": "SAC"}, ValueError, "algo: expected 'TRPO', 'PPO'"),
    ({"hidden_dim": -1}, ValueError, "hidden_dim: expected an integer >= 0"),
    ({"activation_fn": "sigmoid"}, ValueError, "activation_fn: expected one of"),
    ({"net_arch": []}, ValueError, "net_arch: expected a non-empty list"),
    ({"act_b_margin": -0.5}, ValueError, "act_b_margin: expected a finite value >= 0, found -0.5"),
    ({"act_b_margin": float("nan")}, ValueError, "act_b_margin: expected a finite value >= 0, found nan"),
])
def test_bad_constructor_input(toy_data, kwargs, error, message):
    transition = kwargs.pop("transition", toy.toy_transition)
    with pytest.raises(error, match=message):
        DEMER(toy_data[0], transition, **small_model_kwargs(**kwargs))


def test_bad_data_argument_and_mail_hidden_dim(toy_data):
    with pytest.raises(TypeError, match="data: expected a TrajectoryDataset, found dict"):
        DEMER({"obs": 1}, toy.toy_transition)
    with pytest.raises(ValueError, match="MAIL has no hidden confounder"):
        MAIL(toy_data[0], toy.toy_transition, hidden_dim=2)
    with pytest.raises(ValueError, match="total_timesteps: expected >= 1"):
        DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs()).learn(0)


def test_transition_never_modifies_logged_data(toy_data):
    train = toy_data[0]
    before = train.obs.copy()

    def mutating(o, a, b):
        o += 1.0
        return o

    model = DEMER(train, mutating, **small_model_kwargs())
    model.learn(model.steps_per_iteration)
    np.testing.assert_array_equal(train.obs, before)
    assert isinstance(train, TrajectoryDataset)


def test_batched_rebuilt_world_matches_its_single_env_semantics(toy_data):
    from stable_baselines3.common.vec_env import VecMonitor

    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    reward = lambda o, a, b: b[:, 0] - 0.5 * a[:, 0]  # noqa: E731
    venv = model.make_vec_env(32, reward_fn=reward, deterministic_response=True, seed=0)
    obs = venv.reset()
    assert obs.shape == (32, 3) and np.allclose(obs[:, 0], 1.0)  # raw (tw, r, v) start states
    actions = np.full((32, 1), 0.3, np.float32)
    for _ in range(toy.HORIZON):
        expected_b = model.predict_action_b(venv._obs_raw, actions, deterministic=True)
        expected_r = reward(venv._obs_raw, actions, expected_b)
        obs, rewards, dones, infos = venv.step(actions)
        np.testing.assert_allclose(rewards, expected_r, rtol=1e-5, atol=1e-6)
    assert dones.all() and all(i["TimeLimit.truncated"] for i in infos)
    agent = PPO("MlpPolicy", VecMonitor(venv), n_steps=8, batch_size=64, n_epochs=1, seed=0)
    agent.learn(512)
    assert agent.num_timesteps >= 512
    bad = model.make_vec_env(4, reward_fn=lambda o, a, b: np.full(3, 1.0))
    bad.reset()
    with pytest.raises(ValueError, match="reward_fn: expected 4 finite rewards \\(one per row\\), found shape \\(3,\\)"):
        bad.step(np.zeros((4, 1), np.float32))


def test_act_b_margin_widens_the_response_box_only_and_survives_save_load(toy_data, tmp_path):
    train = toy_data[0]
    plain = DEMER(train, toy.toy_transition, **small_model_kwargs())
    wide = DEMER(train, toy.toy_transition, **small_model_kwargs(act_b_margin=0.25))
    lo, hi = train.spec().act_b_low, train.spec().act_b_high
    np.testing.assert_allclose(plain.spec.act_b_low, lo)
    np.testing.assert_allclose(wide.spec.act_b_low, lo - 0.25 * (hi - lo), rtol=1e-6)
    np.testing.assert_allclose(wide.spec.act_b_high, hi + 0.25 * (hi - lo), rtol=1e-6)
    np.testing.assert_allclose(wide.spec.act_a_high, plain.spec.act_a_high)  # the platform's box is untouched
    norm = wide.spec.act_b_norm
    np.testing.assert_allclose(wide.trainer.agents[0].algo.action_space.high, norm.normalize(wide.spec.act_b_high),
                               rtol=1e-6)
    # the joint policy's mean pushed far above the logged maximum: predictions stop at the widened edge
    with th.no_grad():
        wide.world.joint_policy.action_net.bias.fill_(100.0)
        plain.world.joint_policy.action_net.bias.fill_(100.0)
    obs, act_a, _ = train.flat()
    assert np.allclose(wide.predict_action_b(obs[:5], act_a[:5]), wide.spec.act_b_high, rtol=1e-5)
    assert np.allclose(plain.predict_action_b(obs[:5], act_a[:5]), hi, rtol=1e-5)
    wide.save(str(tmp_path / "wide.zip"))
    back = DEMER.load(str(tmp_path / "wide.zip"), transition=toy.toy_transition)
    np.testing.assert_allclose(back.spec.act_b_high, wide.spec.act_b_high)  # not widened a second time
    assert back.world.config.act_b_margin == 0.25


def test_progress_bar_counts_the_steps_that_run(toy_data, monkeypatch):
    import io

    from tqdm import tqdm

    from sb3_demer.training import adversarial

    bars = []

    def recording(total, enabled, unit, desc):
        bars.append(tqdm(total=total, disable=not enabled, unit=unit, desc=desc, file=io.StringIO()))
        return bars[-1]

    monkeypatch.setattr(adversarial, "progress_bar_for", recording)
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    model.learn(model.steps_per_iteration + 1, progress_bar=True)  # two whole iterations run
    assert bars[0].total == bars[0].n == 2 * model.steps_per_iteration == model.num_timesteps


def test_sb3_progress_bar_works_in_a_rebuilt_world(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    agent = PPO("MlpPolicy", model.make_vec_env(4, reward_fn=lambda o, a, b: b[:, 0]), n_steps=8, batch_size=32)
    agent.learn(32, progress_bar=True)  # SB3's own bar needs tqdm and rich, both dependencies
    assert agent.num_timesteps >= 32


def test_messages_a_new_user_meets(toy_data, tmp_path, capsys):
    import warnings

    import pandas as pd

    df = pd.DataFrame({"ep": [0, 0, 1, 1], "t": [0, 1, 0, 1], "x": [1.0, 2.0, 3.0, 4.0], "a": [0.1, 0.2, 0.3, 0.4]})
    with pytest.raises(ValueError, match="act_b: column 'x' is already used as obs; expected every column in one role"):
        TrajectoryDataset.from_dataframe(df, episode="ep", step="t", obs=["x"], act_a=["a"], act_b=["x"])
    with pytest.raises(ValueError, match="obs: column 't' is already used as step"):
        TrajectoryDataset.from_dataframe(df, episode="ep", step="t", obs=["t"], act_a=["a"], act_b=["x"])

    def per_row(o, a, b):  # written for one state at a time
        tw, r, v = o
        return o

    with pytest.raises(ValueError, match=r"it must be batched: \(n, 3\), \(n, 1\), \(n, 1\) arrays -> \(n, 3\)"):
        DEMER(toy_data[0], per_row, **small_model_kwargs())
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(verbose=1))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(model.steps_per_iteration)
    assert not [w for w in caught if "empty key-value dict" in str(w.message)]
    model.save(tmp_path / "w.zip")
    with pytest.raises(ValueError, match=r"data, transition: this world was loaded without its training data and "
                                         r"transition; pass data=, transition= to load\(\) to train it"):
        DEMER.load(tmp_path / "w.zip").learn(10)


def test_one_shape_rule_for_every_prediction(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    one, four = np.array([1.0, 1.0, 9.0]), np.tile([1.0, 1.0, 9.0], (4, 1))
    a_one, a_four = model.predict_action_a(one), model.predict_action_a(four)
    assert a_one.shape == (1,) and a_four.shape == (4, 1)
    for fn in (model.predict_action_b, model.predict_hidden):
        assert fn(one, a_one).shape == (1,) and fn(four, a_four).shape == (4, 1)
        np.testing.assert_array_equal(fn(four, 0.5), fn(four, np.full((4, 1), 0.5)))  # a scalar broadcasts
        np.testing.assert_array_equal(fn(four, np.full(4, 0.5)), fn(four, np.full((4, 1), 0.5)))  # one per row
        np.testing.assert_allclose(fn(one, 0.5), fn(four, 0.5)[0], rtol=1e-5, atol=1e-6)  # batch rounding
    assert np.shape(model.log_prob_b(one, 0.5, 0.2)) == () and model.log_prob_b(four, 0.5, 0.2).shape == (4,)
    assert np.shape(model.log_prob_a(one, 0.5)) == () and model.log_prob_a(four, a_four).shape == (4,)
    with pytest.raises(ValueError, match=r"act_a: expected shape \(4, 1\) for 4 observations \(or a scalar\), "
                                         r"found \(3,\)"):
        model.predict_action_b(four, np.full(3, 0.5))


def test_trpo_takes_its_actor_gradients_in_one_pass_with_sb3_contribs_results():
    import gymnasium as gym
    from sb3_contrib import TRPO as ContribTRPO
    from stable_baselines3.common.distributions import kl_divergence

    from sb3_demer.config import resolve_algo
    from sb3_demer.training.trpo import TRPO

    assert resolve_algo("trpo")[1] is TRPO and issubclass(TRPO, ContribTRPO)
    env = gym.make("Pendulum-v1")
    ours, theirs = (cls("MlpPolicy", env, n_steps=64, batch_size=32, seed=0) for cls in (TRPO, ContribTRPO))
    theirs.policy.load_state_dict(ours.policy.state_dict())
    gen = th.Generator().manual_seed(0)
    obs, act, adv = th.randn(64, 3, generator=gen), th.randn(64, 1, generator=gen), th.randn(64, generator=gen)
    vector = None
    results = []
    for model in (ours, theirs):
        with th.no_grad():
            old = model.policy.get_distribution(obs + 0.1)  # another policy's distribution: a non-zero KL gradient
        dist = model.policy.get_distribution(obs)
        objective = (adv * th.exp(dist.log_prob(act) - old.log_prob(act))).mean()
        kl = kl_divergence(dist, old).mean()
        params, grad_objective, grad_kl, shapes = model._compute_actor_grad(kl, objective)
        vector = th.randn(grad_kl.numel(), generator=gen) if vector is None else vector
        results.append(([id(p) for p in params], grad_objective, grad_kl,
                        model.hessian_vector_product(params, grad_kl, vector), shapes))
    (p1, g1, k1, h1, s1), (p2, g2, k2, h2, s2) = results
    theirs_ids = {id(p): n for n, p in theirs.policy.named_parameters()}
    ours_names = {id(p): n for n, p in ours.policy.named_parameters()}
    assert [ours_names[i] for i in p1] == [theirs_ids[i] for i in p2] and s1 == s2  # the same parameters
    for a, b in ((g1, g2), (k1, k2), (h1, h2)):
        th.testing.assert_close(a.detach(), b.detach(), rtol=1e-5, atol=1e-7)
    for model in (ours, theirs):  # a short training gives the same policy
        model.set_random_seed(1)
        model.learn(128)
    for a, b in zip(ours.policy.parameters(), theirs.policy.parameters(), strict=True):
        th.testing.assert_close(a.detach(), b.detach(), rtol=1e-4, atol=1e-5)
