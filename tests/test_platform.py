"""Training and deploying a platform policy in a rebuilt world."""

import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_demer import TrajectoryDataset
from sb3_demer.evaluation.metrics import policy_return
from sb3_demer.platform import PlatformPolicy, train_platform_policy
from sb3_demer.reconstructed_env import ReconstructedVecEnv
from sb3_demer.worlds import driver as W
from wrappers import VecRescaleAction


@pytest.fixture(scope="module")
def small_logs():
    world = W.DriverWorld(scale=0.02, horizon=5, seed=0)
    df = world.generate_logs("train")
    data = TrajectoryDataset.from_dataframe(df, episode="driver_id", step="day", obs=list(W.OBS_NAMES),
                                            act_a=list(W.ACT_A_NAMES), act_b=list(W.ACT_B_NAMES))
    return world, data


def test_rescale_maps_the_unit_box_onto_the_action_box(small_logs):
    world, data = small_logs
    venv = ReconstructedVecEnv(W.TrueResponse(world, data.spec()), W.driver_transition, W.platform_reward, 3, seed=0)
    wrapped = VecRescaleAction(venv)
    low, high = venv.action_space.low, venv.action_space.high
    out = wrapped.to_env(np.array([[-1.0, -1.0], [1.0, 1.0], [0.0, 5.0]]))
    np.testing.assert_allclose(out[0], low, rtol=1e-6)
    np.testing.assert_allclose(out[1], high, rtol=1e-6)
    np.testing.assert_allclose(out[2], [(low[0] + high[0]) / 2, high[1]], rtol=1e-6)  # clipped to 1
    assert wrapped.action_space.low.tolist() == [-1.0, -1.0]


def test_rescale_refuses_an_unbounded_action_space():
    import gymnasium as gym

    env = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    env.action_space = gym.spaces.Box(-np.inf, np.inf, (1,))
    with pytest.raises(ValueError, match="venv: expected a bounded Box"):
        VecRescaleAction(env)


def test_true_response_replays_the_world_exactly(small_logs):
    world, data = small_logs
    # in-range programs: the rollout clips programs to the action box, policy_return scores what the policy says
    policy = lambda obs: np.stack([np.clip(obs[:, W.I_LAST_FOS], 5, 40), np.full(len(obs), 20.0)], axis=1)  # noqa: E731
    run = world.rollout(policy, "train", seed=4)
    from sb3_demer.evaluation.ab_test import driver_totals

    truth = driver_totals(run)["reward"].mean()
    response = W.TrueResponse(world, data.spec(), "train")
    response.rng = np.random.default_rng((world.seed, 4, 0))  # the rollout's own generator
    ret = policy_return(response, policy, W.platform_reward, world.initial_obs("train"),
                        np.full(world.n_drivers, world.horizon), W.driver_transition)
    assert ret == pytest.approx(truth, rel=1e-5)


def test_platform_policy_learns_to_pay_a_bonus_that_pays_off(small_logs, tmp_path):
    world, data = small_logs
    # a world where only the bonus matters: reward = bonus / 10 - (bonus / 10 - 3)^2, best at bonus 35
    reward = lambda obs, a, b: a[:, 1] / 10 - (a[:, 1] / 10 - 3.0) ** 2  # noqa: E731
    venv = ReconstructedVecEnv(W.TrueResponse(world, data.spec()), W.driver_transition, reward, 32, seed=0)
    policy = train_platform_policy(venv, "PPO", 6000, seed=0, algo_kwargs={"n_steps": 10, "batch_size": 160})
    obs = world.initial_obs("train")
    bonus = policy(obs)[:, 1]
    assert abs(bonus.mean() - 35.0) < abs(20.0 - 35.0)  # moved from the box middle towards the optimum
    path = tmp_path / "p.zip"
    policy.save(path)
    again = PlatformPolicy.load(path)
    np.testing.assert_allclose(again(obs), policy(obs))
    with pytest.raises(ValueError, match="obs: expected shape"):
        policy(obs[:, :3])
    with pytest.raises(ValueError, match="not a platform policy"):
        import zipfile

        with zipfile.ZipFile(tmp_path / "other.zip", "w") as zf:
            zf.writestr("x", "y")
        PlatformPolicy.load(tmp_path / "other.zip")


def test_residual_actions_stay_within_the_bound_around_the_base(small_logs):
    from wrappers import VecResidualAction

    world, data = small_logs
    venv = ReconstructedVecEnv(W.TrueResponse(world, data.spec()), W.driver_transition, W.platform_reward, 4, seed=0)
    wrapped = VecResidualAction(venv, W.logged_program, (4.0, 8.0))
    obs = wrapped.reset()
    base = W.logged_program(obs)
    for a, sign in ((np.zeros((4, 2)), 0.0), (np.ones((4, 2)), 1.0), (-3 * np.ones((4, 2)), -1.0)):
        expected = np.clip(base + sign * np.array([4.0, 8.0]), venv.action_space.low, venv.action_space.high)
        np.testing.assert_allclose(wrapped.to_env(a, obs), expected, rtol=1e-6)
    wrapped.step(np.zeros((4, 2), np.float32))  # the base follows the new observations
    with pytest.raises(ValueError, match="scale: expected positive"):
        VecResidualAction(venv, W.logged_program, (0.0, 8.0))
    with pytest.raises(TypeError, match="base: expected a callable"):
        VecResidualAction(venv, "logged", (1.0, 1.0))


def test_residual_policy_round_trip_needs_its_base(small_logs, tmp_path):
    world, data = small_logs
    venv = ReconstructedVecEnv(W.TrueResponse(world, data.spec()), W.driver_transition, W.platform_reward, 8, seed=0)
    policy = train_platform_policy(venv, "PPO", 160, seed=0, base_policy=W.logged_program, residual_scale=(4.0, 8.0),
                                   algo_kwargs={"n_steps": 10, "batch_size": 40, "n_epochs": 1})
    obs = world.initial_obs("train")
    acts = policy(obs)
    assert np.all(np.abs(acts - np.clip(W.logged_program(obs), venv.action_space.low, venv.action_space.high))
                  <= np.array([4.0, 8.0]) + 1e-4)
    policy.save(tmp_path / "r.zip")
    np.testing.assert_allclose(PlatformPolicy.load(tmp_path / "r.zip", base_policy=W.logged_program)(obs), acts)
    with pytest.raises(ValueError, match="base_policy: expected sb3_demer.worlds.driver:logged_program"):
        PlatformPolicy.load(tmp_path / "r.zip")
    with pytest.raises(ValueError, match="residual_scale"):
        train_platform_policy(venv, "PPO", 10, base_policy=W.logged_program)


def test_a_warm_started_free_policy_starts_as_the_logged_one():
    world = W.DriverWorld(scale=0.1, horizon=7, seed=0)
    data = TrajectoryDataset.from_dataframe(world.generate_logs("train"), episode="driver_id", step="day",
                                            obs=list(W.OBS_NAMES), act_a=list(W.ACT_A_NAMES), act_b=list(W.ACT_B_NAMES))
    obs, act_a, _ = data.flat()
    venv = ReconstructedVecEnv(W.TrueResponse(world, data.spec()), W.driver_transition, W.platform_reward, 8, seed=0)
    tiny = {"n_steps": 4, "batch_size": 32, "n_epochs": 1, "learning_rate": 1e-6}  # PPO barely moves it
    cold = train_platform_policy(venv, "PPO", 32, seed=0, algo_kwargs=tiny)
    warm = train_platform_policy(venv, "PPO", 32, seed=0, algo_kwargs=tiny, warm_start=(obs, act_a),
                                 warm_start_epochs=30)
    heuristic = W.logged_program(obs)
    err = lambda pol: np.abs(pol(obs) - heuristic).mean(axis=0) / np.array(W.LOGGED_NOISE)  # noqa: E731
    assert np.all(err(warm) < 0.5), err(warm)  # within half the logged exploration noise of the logged mean
    assert np.all(err(cold) > 2 * err(warm)), (err(cold), err(warm))
    with pytest.raises(ValueError, match="warm_start: expected"):
        train_platform_policy(venv, "PPO", 32, warm_start=(obs, act_a[:, :1]))


def test_behaviour_regularised_search_stays_near_the_logged_programs(small_logs, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    world, data = small_logs
    obs, act_a, _ = data.flat()
    # a reward that pays for the largest bonus: a free policy runs to the edge of the box, away from the logs
    greedy = lambda o, a, b: a[:, 1].astype(np.float64)  # noqa: E731
    make = lambda: ReconstructedVecEnv(W.TrueResponse(world, data.spec()), W.driver_transition, greedy, 16,  # noqa: E731
                                       seed=0)
    kw = {"algo_kwargs": {"n_steps": 16, "batch_size": 256, "learning_rate": 3e-3}, "seed": 0}
    free = train_platform_policy(make(), "PPO", 4096, **kw)
    held = train_platform_policy(make(), "PPO", 4096, behaviour=(obs, act_a), behaviour_steps=30, behaviour_lr=1e-2,
                                 tensorboard_log=str(tmp_path), **kw)
    gap = lambda p: float(np.mean(np.abs(p(obs)[:, 1] - act_a[:, 1])))  # noqa: E731
    assert gap(held) < 0.5 * gap(free), (gap(held), gap(free))
    assert free(obs)[:, 1].mean() > held(obs)[:, 1].mean()  # the free one took the larger bonus
    ea = EventAccumulator(str(tmp_path / "platform_1"))
    ea.Reload()
    assert "behaviour/nll" in ea.Tags()["scalars"]
    with pytest.raises(ValueError, match=r"behaviour: expected \(obs \(n, obs_dim\), act_a \(n, 2\)\)"):
        train_platform_policy(make(), "PPO", 64, behaviour=(obs, act_a[:, :1]))
