"""The ground-truth driver world: its documented rules on known drivers, its logs and its env."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_demer import TrajectoryDataset
from sb3_demer.worlds import driver as W


def _one_driver(activity=0.5, sens=0.5, premium=0.0, home=1.0, city=1, dow=2, last_fos=10.0):
    obs = np.zeros((1, 11), np.float32)
    obs[0, :5] = [2.0, premium, home, activity, sens]
    obs[0, 5 + city] = 1.0
    obs[0, W.I_DOW], obs[0, W.I_LAST_FOS], obs[0, W.I_LAST_HOURS] = dow, last_fos, 5.0
    return obs


def test_known_driver_on_known_program_gives_the_documented_response():
    obs = _one_driver()
    demand = np.array([1.0])
    # target 5 is below the usual level (0.6 * 10 + 0.4 * 10 * 0.5 * 1 * 1 = 8): feasible = 1, appeal = 0.5*20/40
    act = np.array([[5.0, 20.0]])
    assert W.appeal(obs, act, demand)[0] == pytest.approx(0.25)
    h = np.array([0.5])
    fos, hours = W.response(obs, act, h, None, demand)[0]
    expected_hours = 10 * 0.5 * (1 + 0.5 * 0.25) * (1 - 0.6 * 0.5)
    expected_fos = expected_hours * 1.0 * (1 + 0.2 * 0.25)  # 4.13: within 20% of the target 5, appeal > 0.2
    assert hours == pytest.approx(expected_hours)
    assert fos == pytest.approx(5.0)  # so the driver pushes to the target
    higher = W.response(obs, np.array([[8.0, 20.0]]), h, None, demand)[0]  # same appeal, target out of reach
    assert higher[0] == pytest.approx(expected_fos)
    assert W.income(obs, act, np.array([[fos, hours]]))[0] == pytest.approx(W.FARE * fos + 20.0)  # target met
    assert W.platform_reward(obs, act, np.array([[fos, hours]]))[0] == pytest.approx(fos - 0.1 * 20.0)
    # an unreachable target earns no bonus and has little appeal
    far = np.array([[40.0, 20.0]])
    assert W.appeal(obs, far, demand)[0] < 0.01
    assert W.income(obs, far, np.array([[fos, hours]]))[0] == pytest.approx(W.FARE * fos)


def test_hidden_confounder_reacts_to_driver_and_program_and_biases_the_response():
    rng = np.random.default_rng(0)
    obs = np.repeat(_one_driver(activity=0.8, sens=0.9), 20000, axis=0)
    demand, events = np.ones(20000), np.full(20000, 0.2)
    low = W.hidden_confounder(obs, np.tile([[8.0, 0.0]], (20000, 1)), rng, events, demand)
    high = W.hidden_confounder(obs, np.tile([[8.0, 40.0]], (20000, 1)), rng, events, demand)
    assert high.mean() < low.mean() - 0.3  # an attractive bonus lowers competitor pressure
    assert low.std() > 0.05  # stochastic
    calm = np.repeat(_one_driver(activity=0.1, sens=0.9), 20000, axis=0)
    assert W.hidden_confounder(calm, np.tile([[8.0, 0.0]], (20000, 1)), rng, events, demand).mean() < low.mean()
    # h moves hours strongly: from h = 0 to h = 1 the hours drop by 60%
    r0 = W.response(obs[:1], np.array([[8.0, 0.0]]), np.array([0.0]), None, demand[:1])
    r1 = W.response(obs[:1], np.array([[8.0, 0.0]]), np.array([1.0]), None, demand[:1])
    assert r1[0, 1] == pytest.approx(0.4 * r0[0, 1])


def test_transition_is_the_known_rule():
    obs = _one_driver(dow=6)
    nxt = W.driver_transition(obs, np.array([[10.0, 5.0]]), np.array([[12.0, 7.5]]))
    np.testing.assert_allclose(nxt[0, :8], obs[0, :8])
    assert nxt[0, W.I_DOW] == 0 and nxt[0, W.I_LAST_FOS] == 12.0 and nxt[0, W.I_LAST_HOURS] == 7.5


def test_logs_round_trip_through_parquet(tmp_path):
    world = W.DriverWorld(scale=0.01, horizon=5, seed=0)
    assert world.n_drivers == 30 + 20 + 10
    df = world.generate_logs("train")
    assert "h" not in df.columns and set(df["city"]) == {"A", "B", "C"}
    path = tmp_path / "logs.parquet"
    df.to_parquet(path)
    data = TrajectoryDataset.from_parquet(path, episode="driver_id", step="day", obs=list(W.OBS_NAMES),
                                          act_a=list(W.ACT_A_NAMES), act_b=list(W.ACT_B_NAMES))
    assert data.n_episodes == 60 and data.horizon == 5 and data.dims == (11, 2, 2)
    # the logged next observation is the known transition of the logged step
    nxt = W.driver_transition(data.obs[:, 0], data.act_a[:, 0], data.act_b[:, 0])
    np.testing.assert_allclose(nxt, data.obs[:, 1], rtol=1e-5, atol=1e-5)
    test = world.generate_logs("test")
    assert test["day"].min() == 5
    assert test["fos"].mean() != pytest.approx(df["fos"].mean())  # the test period drifts


def test_bonus_for_everyone_is_not_optimal():
    world = W.DriverWorld(scale=0.05, horizon=7, seed=1)
    ret, fos = {}, {}
    for name, policy in {"logged": None,
                         "max_bonus": lambda o: np.tile([[5.0, 40.0]], (o.shape[0], 1)),
                         "no_bonus": lambda o: np.tile([[5.0, 0.0]], (o.shape[0], 1))}.items():
        run = world.rollout(policy, seed=3)
        n, T = run["obs"].shape[:2]
        flat = [run[k].reshape(n * T, -1) for k in ("obs", "act_a", "act_b")]
        ret[name] = W.platform_reward(*flat).mean()
        fos[name] = flat[2][:, 0].mean()
    # the maximal bonus buys the most orders but pays more than they are worth under the objective
    assert fos["max_bonus"] > fos["logged"] > fos["no_bonus"]
    assert ret["max_bonus"] < ret["logged"]


@pytest.mark.parametrize("hidden", W.HIDDEN_PROCESSES)
def test_true_world_env_passes_checkers(hidden):
    env = W.DriverWorldEnv(W.DriverWorld(scale=0.01, horizon=4, hidden=hidden))
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)
    env.reset(seed=0)
    hs = [env.step(np.array([10.0, 20.0], np.float32))[4]["h"] for _ in range(4)]
    assert all(0.0 <= h <= 1.0 for h in hs)
    assert (env._state is None) == (hidden == "daily")  # the persistent env carries its driver's state
    with pytest.raises(ValueError, match="period: expected 'train' or 'test'"):
        W.DriverWorldEnv(W.DriverWorld(scale=0.01), period="later")


def _within_autocorr(x):
    x = x - x.mean(axis=1, keepdims=True)
    return np.corrcoef(x[:, :-1].ravel(), x[:, 1:].ravel())[0, 1]


def test_persistent_variant_carries_the_hidden_state_and_keeps_the_daily_world_unchanged():
    daily = W.DriverWorld(scale=0.05, seed=1)
    same = W.DriverWorld(scale=0.05, seed=1, hidden="daily")
    np.testing.assert_array_equal(daily.rollout(None, "train", 0)["act_b"], same.rollout(None, "train", 0)["act_b"])
    persistent = W.DriverWorld(scale=0.05, seed=1, hidden="persistent")
    runs = {w.hidden: w.rollout(None, "train", 0) for w in (daily, persistent)}
    h = {k: r["h"][..., 0] for k, r in runs.items()}
    # a driver's pressure carries over from day to day only in the persistent world; so do their hours
    assert _within_autocorr(h["persistent"]) > 0.4 > 0.0 > _within_autocorr(h["daily"])
    hours = {k: r["act_b"][..., 1] for k, r in runs.items()}
    assert _within_autocorr(hours["persistent"]) > _within_autocorr(hours["daily"]) + 0.2
    assert abs(h["persistent"].mean() - h["daily"].mean()) < 0.1  # the same level of pressure
    with pytest.raises(ValueError, match=r"hidden: expected one of \('daily', 'persistent'\), found 'weekly'"):
        W.DriverWorld(hidden="weekly")
    with pytest.raises(ValueError, match="state: the persistent world needs each row's hidden state"):
        persistent.step(persistent.initial_obs()[:3], np.full((3, 2), 10.0), np.random.default_rng(0))


def test_promotions_last_days_and_cover_the_event_rate_of_days():
    rng = np.random.default_rng(0)
    n, days = 20000, 60
    obs = W.DriverWorld(scale=4.0, seed=0).initial_obs()[:n]
    _, events = W.DriverWorld().city_params(np.argmax(obs[:, 5:8], axis=1), "train")
    state = W.initial_hidden_state(obs, rng, events)
    on = np.zeros((n, days), bool)
    for t in range(days):
        W.persistent_confounder(obs, np.full((n, 2), 10.0), rng, events, np.ones(n), state)
        on[:, t] = state["promo"]
    assert on.mean() == pytest.approx(events.mean(), abs=0.01)  # stationary share = the event rate
    stays = (on[:, 1:] & on[:, :-1]).sum() / on[:, :-1].sum()
    assert stays == pytest.approx(W.PROMO_STAY, abs=0.01)  # 5 days on average


def test_true_response_keeps_one_state_per_row_until_its_episode_restarts():
    world = W.DriverWorld(scale=0.02, seed=0, hidden="persistent")
    logs = TrajectoryDataset.from_dataframe(world.generate_logs(), episode="driver_id", step="day",
                                            obs=list(W.OBS_NAMES), act_a=list(W.ACT_A_NAMES),
                                            act_b=list(W.ACT_B_NAMES))
    truth = W.TrueResponse(world, logs.spec(), "train", seed=0)
    obs = world.initial_obs()
    act = np.full((obs.shape[0], 2), 10.0)
    truth.predict_action_b(obs, act)
    before = {k: v.copy() for k, v in truth.state.items()}
    truth.start_episodes(np.array([0, 2]))
    truth.predict_action_b(obs, act)
    moved = truth.state["pressure"] != before["pressure"]
    assert moved.all()  # every row's state went on one day...
    fresh = world.initial_state(obs[[0, 2]], np.random.default_rng(5))["pressure"]
    np.testing.assert_allclose(truth.state["pressure"][[0, 2]], fresh, atol=0.2)  # ...rows 0, 2 from the start
    truth.reset(0)
    assert truth.state is None
