"""Ensembles, uncertainty scores, penalised worlds (MOPO's penalty, MOReL's halt) and the penalty-weight choice."""

import os

import numpy as np
import pytest
import torch as th
from conftest import small_model_kwargs
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_demer import DEMER, GAIL, SUP, TrajectoryDataset
from sb3_demer.ensemble import Ensemble, bootstrap_episodes
from sb3_demer.platform import train_platform_policy
from sb3_demer.reconstructed_env import ReconstructedVecEnv
from sb3_demer.uncertainty import EnsembleDisagreement, select_penalty_coef
from sb3_demer.worlds import driver as W


@pytest.fixture(scope="module")
def logs():
    world = W.DriverWorld(scale=0.02, horizon=5, seed=0)
    return TrajectoryDataset.from_dataframe(world.generate_logs("train"), episode="driver_id", step="day",
                                            obs=list(W.OBS_NAMES), act_a=list(W.ACT_A_NAMES), act_b=list(W.ACT_B_NAMES))


@pytest.fixture(scope="module")
def sup_ensemble(logs):
    th.set_num_threads(1)
    ens = Ensemble("SUP", logs, W.driver_transition, n_members=3, seed=0, net_arch=[16, 16])
    return ens.learn(5 * logs.n_steps)


@pytest.fixture(scope="module")
def tiny_demer(logs):
    th.set_num_threads(1)
    model = DEMER(logs, W.driver_transition, **small_model_kwargs())
    return model.learn(model.steps_per_iteration)


def test_bootstrap_resamples_episodes_with_replacement(logs):
    a, b = bootstrap_episodes(logs, 1), bootstrap_episodes(logs, 1)
    assert a.n_episodes == logs.n_episodes and np.array_equal(a.obs, b.obs)
    ids = a.episode_ids.tolist()
    assert len(set(ids)) < len(ids)  # some drivers drawn twice, some not at all
    assert not np.array_equal(bootstrap_episodes(logs, 2).obs, a.obs)


def test_ensemble_members_differ_and_its_response_is_their_mean_or_one_of_them(sup_ensemble, logs):
    obs, act_a, act_b = (x[:50] for x in logs.flat())
    per_member = sup_ensemble.member_action_b(obs, act_a)
    assert per_member.shape == (3, 50, 2) and not np.allclose(per_member[0], per_member[1])
    np.testing.assert_allclose(sup_ensemble.predict_action_b(obs, act_a), per_member.mean(axis=0), rtol=1e-6)
    assert sup_ensemble.predict_action_b(obs[0], act_a[0]).shape == (2,)
    sampled = sup_ensemble.predict_action_b(obs, act_a, deterministic=False, generator=th.Generator().manual_seed(0))
    members = sup_ensemble.member_action_b(obs, act_a, deterministic=False, generator=th.Generator().manual_seed(0))
    assert sampled.shape == (50, 2)
    assert all(any(np.allclose(sampled[i], members[e, i]) for e in range(3)) for i in range(50))
    lp = np.stack([m.log_prob_b(obs, act_a, act_b) for m in sup_ensemble.members])
    np.testing.assert_allclose(sup_ensemble.log_prob_b(obs, act_a, act_b),
                               np.log(np.exp(lp).mean(axis=0)), rtol=1e-5)


def test_ensemble_saves_and_loads_as_one_file(sup_ensemble, logs, tmp_path):
    path = tmp_path / "ens.zip"
    sup_ensemble.save(path)
    loaded = Ensemble.load(path, transition=W.driver_transition)
    obs, act_a, _ = (x[:20] for x in logs.flat())
    assert len(loaded) == 3 and loaded.method == "SUP"
    np.testing.assert_array_equal(loaded.member_action_b(obs, act_a), sup_ensemble.member_action_b(obs, act_a))
    np.testing.assert_array_equal(loaded.spec.init_obs, sup_ensemble.spec.init_obs)
    sup_ensemble.members[0].save(tmp_path / "one.zip")
    with pytest.raises(ValueError, match="not an ensemble"):
        Ensemble.load(tmp_path / "one.zip")


def test_ensemble_refuses_bad_settings(logs):
    with pytest.raises(ValueError, match="n_members: expected an integer >= 2, found 1"):
        Ensemble("SUP", logs, W.driver_transition, n_members=1)
    with pytest.raises(ValueError, match="method: expected one of"):
        Ensemble("BC", logs, W.driver_transition)
    with pytest.raises(ValueError, match="workers: expected an integer >= 1, found 0"):
        Ensemble("SUP", logs, W.driver_transition, n_members=2).learn(logs.n_steps, workers=0)
    with pytest.raises(TypeError, match="picklable transition"):
        Ensemble("SUP", logs, lambda o, a, b: o, n_members=2).learn(logs.n_steps, workers=2)
    with pytest.raises(RuntimeError, match="not trained yet"):
        Ensemble("SUP", logs, W.driver_transition, n_members=2).predict_action_b(logs.flat()[0], logs.flat()[1])


def test_disagreement_is_the_standardised_spread_of_the_members(sup_ensemble, logs):
    obs, act_a, _ = (x[:30] for x in logs.flat())
    spec = sup_ensemble.spec
    means = sup_ensemble.member_action_b(obs, act_a)
    nxt = np.stack([W.driver_transition(obs, act_a, m) for m in means])
    expected = np.sqrt((means.var(axis=0) / spec.act_b_norm.std**2).sum(1) + (nxt.var(axis=0) / spec.obs_norm.std**2).sum(1))
    np.testing.assert_allclose(EnsembleDisagreement(sup_ensemble, W.driver_transition)(obs, act_a), expected, rtol=1e-5)
    same = Ensemble.from_members([sup_ensemble.members[0]] * 2)
    np.testing.assert_allclose(EnsembleDisagreement(same, W.driver_transition)(obs, act_a), 0.0, atol=1e-6)
    assert EnsembleDisagreement(sup_ensemble)(obs, act_a).shape == (30,)  # the response alone, without transition


def _const_u(value):
    return lambda obs, act_a: np.full(len(obs), value)


def test_penalty_is_subtracted_and_reported_per_step(sup_ensemble):
    model = sup_ensemble.members[0]
    plain = model.make_vec_env(6, W.platform_reward, seed=3)
    pen = ReconstructedVecEnv(model, W.driver_transition, W.platform_reward, 6, seed=3, uncertainty=_const_u(2.0),
                              penalty_coef=0.5)
    plain.reset(), pen.reset()
    action = np.tile(plain.action_space.sample(), (6, 1))
    _, r0, _, _ = plain.step(action)
    _, r1, _, infos = pen.step(action)
    np.testing.assert_allclose(r1, r0 - 1.0, rtol=1e-5)
    assert infos[0]["uncertainty"] == 2.0 and infos[0]["penalty"] == 1.0


def test_halt_ends_only_the_uncertain_trajectories_as_terminated(sup_ensemble):
    model = sup_ensemble.members[0]
    u = lambda obs, act_a: np.where(np.arange(len(obs)) == 1, 5.0, 0.1)  # noqa: E731
    venv = ReconstructedVecEnv(model, W.driver_transition, W.platform_reward, 4, seed=0, uncertainty=u,
                               penalty_coef=0.0, halt_threshold=1.0, halt_penalty=10.0)
    plain = model.make_vec_env(4, W.platform_reward, seed=0)
    venv.reset(), plain.reset()
    action = np.tile(venv.action_space.sample(), (4, 1))
    _, r, dones, infos = venv.step(action)
    _, r0, _, _ = plain.step(action)
    assert dones.tolist() == [False, True, False, False]
    assert infos[1]["halted"] and "TimeLimit.truncated" not in infos[1] and "terminal_observation" in infos[1]
    np.testing.assert_allclose(r, r0 - 10.0 * np.array([0, 1, 0, 0]), rtol=1e-5)


def test_penalised_world_refuses_bad_settings(sup_ensemble):
    model = sup_ensemble.members[0]
    with pytest.raises(ValueError, match="needs an uncertainty score"):
        ReconstructedVecEnv(model, W.driver_transition, W.platform_reward, 2, penalty_coef=1.0)
    with pytest.raises(ValueError, match="penalty_coef: expected a finite value >= 0, found -1"):
        ReconstructedVecEnv(model, W.driver_transition, W.platform_reward, 2, uncertainty=_const_u(1), penalty_coef=-1)
    with pytest.raises(ValueError, match="'ensemble' needs an Ensemble"):
        model.make_vec_env(2, W.platform_reward, penalty="ensemble")
    with pytest.raises(ValueError, match="needs an adversarial world"):
        model.make_vec_env(2, W.platform_reward, penalty="discriminator")
    with pytest.raises(ValueError, match="penalty: expected None, a callable"):
        sup_ensemble.make_vec_env(2, W.platform_reward, penalty="variance")
    bad = ReconstructedVecEnv(model, W.driver_transition, W.platform_reward, 2, uncertainty=_const_u(np.nan),
                              penalty_coef=1.0)
    bad.reset()
    with pytest.raises(ValueError, match="uncertainty: expected 2 finite values"):
        bad.step(np.tile(bad.action_space.sample(), (2, 1)))


def test_discriminator_score_is_minus_log_d_of_the_platform_task(tiny_demer, logs, tmp_path):
    obs, act_a, _ = (x[:40] for x in logs.flat())
    score = tiny_demer.discriminator_score()
    disc = tiny_demer.trainer.discriminator.discriminator
    s = tiny_demer.spec
    with th.no_grad():
        logits = disc(th.as_tensor(s.obs_norm.normalize(obs)), th.as_tensor(s.act_a_norm.normalize(act_a)), None)
    np.testing.assert_allclose(score(obs, act_a), -np.log(th.sigmoid(logits).numpy()), rtol=1e-4)
    tiny_demer.save(tmp_path / "d.zip")
    loaded = DEMER.load(tmp_path / "d.zip", transition=W.driver_transition)
    np.testing.assert_allclose(loaded.discriminator_score()(obs, act_a), score(obs, act_a), rtol=1e-6)
    venv = loaded.make_vec_env(3, W.platform_reward, penalty="discriminator", penalty_coef=1.0, seed=0)
    venv.reset()
    _, _, _, infos = venv.step(np.tile(venv.action_space.sample(), (3, 1)))
    assert infos[0]["uncertainty"] > 0


def test_gail_has_no_platform_task_to_score(logs):
    model = GAIL(logs, W.driver_transition, **small_model_kwargs())
    with pytest.raises(ValueError, match="platform task"):
        model.discriminator_score()


def test_penalty_weight_chosen_by_the_lower_bound_over_worlds():
    # two worlds: in one, a high a_A pays; in the other it costs. A cautious policy is best in the worst case.
    worlds = [lambda o, a: a * 2.0, lambda o, a: -a * 2.0 + 0.5]
    reward = lambda o, a, b: b[:, 0]  # noqa: E731
    greedy = lambda o: np.full((len(o), 1), 1.0)  # noqa: E731
    cautious = lambda o: np.full((len(o), 1), 0.1)  # noqa: E731
    obs, lengths = np.zeros((10, 1), np.float32), np.full(10, 3)
    best, scores = select_penalty_coef({0.0: greedy, 2.0: cautious}, worlds, reward, obs, lengths,
                                       lambda o, a, b: o)
    assert best == 2.0
    assert scores[0.0]["returns"] == pytest.approx([6.0, -4.5]) and scores[0.0]["lower_bound"] == pytest.approx(-4.5)
    assert scores[2.0]["returns"] == pytest.approx([0.6, 0.9]) and scores[2.0]["lower_bound"] == pytest.approx(0.6)


def test_training_in_a_penalised_world_logs_the_uncertainty(sup_ensemble, tmp_path):
    venv = sup_ensemble.make_vec_env(8, W.platform_reward, seed=0, penalty_coef=1.0)
    train_platform_policy(venv, total_timesteps=512, seed=0, tensorboard_log=str(tmp_path),
                          algo_kwargs={"n_steps": 32, "batch_size": 64, "n_epochs": 1})
    ea = EventAccumulator(str(tmp_path / "platform_1"))
    ea.Reload()
    tags = ea.Tags()["scalars"]
    for key in ("penalty/uncertainty_mean", "penalty/uncertainty_max", "penalty/penalty_mean", "penalty/halt_rate"):
        assert key in tags
    assert ea.Scalars("penalty/uncertainty_mean")[0].value > 0


def test_sup_trains_members_in_worker_processes(logs):
    ens = Ensemble(SUP, logs, W.driver_transition, n_members=2, seed=5, net_arch=[8]).learn(2 * logs.n_steps,
                                                                                            workers=2)
    assert len(ens) == 2 and ens.members[0].num_timesteps > 0


def test_programs_outside_the_logged_range_are_counted_warned_once_or_refused(sup_ensemble, logs):
    import warnings

    from sb3_demer.world import ExtrapolationWarning

    world = SUP.load(_saved(sup_ensemble.members[1]), transition=W.driver_transition).world
    obs = logs.flat()[0][:4]
    far = np.tile(world.spec.act_a_high * 2, (4, 1))
    far[0] = world.spec.act_a_low  # one row inside
    with pytest.warns(ExtrapolationWarning, match="act_a: 3 of 4 rows outside the logged range"):
        world.predict_action_b(obs, far)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        world.predict_action_b(obs, far)  # counted again, not warned again
    assert (world.act_a_range.rows, world.act_a_range.outside) == (8, 6)
    world.act_a_range.strict = True
    with pytest.raises(ValueError, match="strict = True refuses"):
        world.log_prob_b(obs, far, logs.flat()[2][:4])
    # an ensemble checks against the full logs' range; its bootstrap members stay quiet
    ens = Ensemble.load(_saved(sup_ensemble), transition=W.driver_transition)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ens.member_action_b(*(x for x in logs.flat()[:2]))
    assert ens.act_a_range.outside == 0 and ens.act_a_range.rows == logs.n_steps
    with pytest.warns(ExtrapolationWarning):
        ens.predict_action_b(obs, far)


def _saved(model):
    import tempfile

    path = os.path.join(tempfile.mkdtemp(), "m.zip")
    model.save(path)
    return path


def test_clipped_env_actions_are_reported_in_info_warning_and_tensorboard(sup_ensemble, tmp_path):
    from sb3_demer.world import ExtrapolationWarning

    model = sup_ensemble.members[2]
    env = model.make_env(W.platform_reward)
    env.reset(seed=0)
    with pytest.warns(ExtrapolationWarning, match="outside the logged action box .* clipped"):
        _, _, _, _, info = env.step(env.action_space.high * 3)
    assert info["action_clipped"] is True
    assert env.step(env.action_space.low)[4]["action_clipped"] is False
    venv = model.make_vec_env(3, W.platform_reward, seed=0)
    venv.reset()
    actions = np.tile(venv.action_space.low, (3, 1))
    actions[1] -= 1.0
    with pytest.warns(ExtrapolationWarning):
        _, _, _, infos = venv.step(actions)
    assert [i["action_clipped"] for i in infos] == [False, True, False]
    train_platform_policy(model.make_vec_env(8, W.platform_reward, seed=0), total_timesteps=256, seed=0,
                          tensorboard_log=str(tmp_path), algo_kwargs={"n_steps": 32, "batch_size": 64, "n_epochs": 1})
    ea = EventAccumulator(str(tmp_path / "platform_1"))
    ea.Reload()
    assert "world/action_clipped_rate" in ea.Tags()["scalars"]  # the agent acts in [-1, 1]: nothing clipped
    assert ea.Scalars("world/action_clipped_rate")[0].value == 0.0


def test_support_is_zero_at_the_logged_policy_mean_and_grows_quadratically(tiny_demer, logs):
    from sb3_demer.uncertainty import PlatformSupport

    obs = logs.flat()[0][:20]
    support = PlatformSupport(tiny_demer.world)
    mode = tiny_demer.predict_action_a(obs)
    np.testing.assert_allclose(support(obs, mode), 0.0, atol=1e-4)
    std = tiny_demer.spec.act_a_norm.std
    sigma = th.exp(tiny_demer.world.platform_policy.log_std).detach().numpy()
    one, two = mode + sigma * std * np.array([1.0, 0.0]), mode + 2 * sigma * std * np.array([1.0, 0.0])
    np.testing.assert_allclose(support(obs, one), 0.5, rtol=1e-3)  # 0.5 x (1 sigma)^2
    np.testing.assert_allclose(support(obs, two), 2.0, rtol=1e-3)
    with pytest.raises(ValueError, match="'support' needs a learned platform policy"):
        PlatformSupport(SUP(logs, W.driver_transition, net_arch=[8]).world)
    venv = tiny_demer.make_vec_env(2, W.platform_reward, penalty="support", penalty_coef=1.0, seed=0)
    venv.reset()
    assert np.isfinite(venv.step(np.tile(venv.action_space.low, (2, 1)))[1]).all()


def test_toy_ranking_credits_a_score_that_follows_the_world_error():
    from sb3_demer.experiments.toy_uncertainty import rank_scores
    from sb3_demer.worlds import toy

    class Biased:  # the true response, wrong by an amount that grows with the program
        def predict_action_b(self, obs, act_a, deterministic=True, generator=None):
            return toy.true_response(obs, act_a)[1] + 0.5 * act_a

    init = toy.generate_toy_data(50, seed=3)[0].obs[:, 0]
    out = rank_scores({"follows": (Biased(), lambda o, a: a[:, 0]), "blind": (Biased(), lambda o, a: -a[:, 0])},
                      init)
    assert len(out["follows"]["programs"]) == 12
    assert out["follows"]["spearman"] > 0.9 and out["blind"]["spearman"] < -0.9


def test_behaviour_support_is_calibrated_on_the_logged_programs():
    from sb3_demer.uncertainty import BehaviourSupport

    world = W.DriverWorld(scale=0.1, horizon=14, seed=0)
    logs = TrajectoryDataset.from_dataframe(world.generate_logs("train"), episode="driver_id", step="day",
                                            obs=list(W.OBS_NAMES), act_a=list(W.ACT_A_NAMES), act_b=list(W.ACT_B_NAMES))
    support = BehaviourSupport.fit(logs, n_epochs=30, seed=0)
    obs, act_a, _ = logs.flat()
    logged = support(obs, act_a).mean()
    assert 0.7 < logged < 1.3  # 0.5 x E[z^2] per dimension, two dimensions: 1 for a calibrated Gaussian
    heuristic = W.logged_program(obs)
    assert support(obs, heuristic).mean() < 0.3 * logged
    assert support(obs, W.clip_program(heuristic + 3 * np.array(W.LOGGED_NOISE))).mean() > 4 * logged


def test_a_behaviour_support_saves_and_loads_and_is_not_read_as_a_world(tmp_path, logs, tiny_demer):
    from sb3_demer import DEMER
    from sb3_demer.uncertainty import BehaviourSupport

    support = BehaviourSupport.fit(logs, net_arch=(8,), n_epochs=2, seed=0)
    support.save(tmp_path / "support.zip")
    loaded = BehaviourSupport.load(tmp_path / "support.zip")
    obs, act_a, _ = (x[:50] for x in logs.flat())
    np.testing.assert_array_equal(loaded(obs, act_a), support(obs, act_a))
    with pytest.raises(ValueError, match="holds a BehaviourSupport model, not DEMER"):
        DEMER.load(tmp_path / "support.zip")
    tiny_demer.save(tmp_path / "world.zip")
    with pytest.raises(ValueError, match="holds a DEMER model, not BehaviourSupport"):
        BehaviourSupport.load(tmp_path / "world.zip")


def test_an_ensembles_discriminator_and_support_scores_are_its_members_means(tiny_demer, logs):
    from sb3_demer.uncertainty import PlatformSupport, resolve_uncertainty

    ens = Ensemble.from_members([tiny_demer, tiny_demer])
    obs, act_a, _ = (x[:10] for x in logs.flat())
    np.testing.assert_allclose(ens.discriminator_score()(obs, act_a), tiny_demer.discriminator_score()(obs, act_a))
    np.testing.assert_allclose(resolve_uncertainty(ens, "support", None)(obs, act_a),
                               PlatformSupport(tiny_demer.world)(obs, act_a))


def test_state_support_measures_the_distance_to_other_logged_episodes_not_each_columns_range():
    from sb3_demer.uncertainty import StateSupport

    rng = np.random.default_rng(0)
    n, horizon = 60, 10
    # each episode drifts slowly near its own point of a circle: consecutive steps are close, episodes apart
    angle = rng.uniform(0, 2 * np.pi, n)[:, None] + 0.002 * np.arange(horizon)
    obs = np.stack([np.cos(angle), np.sin(angle)], axis=2).astype(np.float32)
    data = TrajectoryDataset.from_arrays(obs, np.zeros((n, horizon, 1), np.float32), np.zeros((n, horizon, 1),
                                                                                                np.float32))
    support = StateSupport(data)
    own = support.logged_distances()
    flat = obs.reshape(-1, 2).astype(np.float64) / support.scale
    within = np.sort(np.linalg.norm(flat[:, None] - flat[None], axis=2), axis=1)[:, 1]  # any step, own episode too
    assert own.shape == (n * horizon,) and np.all(own >= within - 1e-9) and own.mean() > 3 * within.mean()
    radius = support.threshold(0.01)
    assert np.mean(own > radius) == pytest.approx(0.01, abs=0.005)
    # just past the logged range of x (a hair beyond the circle) is near the logs; the centre, where every column is
    # within its logged range, is not
    edge, centre = np.array([[1.0 + 0.02, 0.0]]), np.array([[0.0, 0.0]])
    assert support(edge)[0] < radius and support(centre)[0] > radius
    assert support(centre, np.zeros((1, 1)))[0] == pytest.approx(1.0 / support.scale.mean(), rel=0.1)
    with pytest.raises(ValueError, match=r"quantile: expected a share in \(0, 1\), found 1.5"):
        support.threshold(1.5)


def test_log_support_is_above_one_where_the_certificate_would_floor_a_step():
    from sb3_demer.uncertainty import LogSupport

    rng = np.random.default_rng(1)
    n, horizon = 60, 10
    angle = rng.uniform(0, 2 * np.pi, n)[:, None] + 0.002 * np.arange(horizon)
    obs = np.stack([np.cos(angle), np.sin(angle)], axis=2).astype(np.float32)
    act = rng.normal(0.0, 1.0, (n, horizon, 1)).astype(np.float32)
    data = TrajectoryDataset.from_arrays(obs, act, np.zeros((n, horizon, 1), np.float32))
    score = lambda o, a: np.abs(np.asarray(a, np.float64)[:, 0])  # noqa: E731  a stand-in model of the logged policy
    support = LogSupport(data, 0.01, behaviour=score)
    flat_obs, flat_act, _ = data.flat()
    assert support.action_threshold == pytest.approx(np.quantile(np.abs(flat_act[:, 0]), 0.99))
    assert 0.005 <= np.mean(support(flat_obs, flat_act) > 1.0) <= 0.025  # 1% by each test, few by both
    centre, usual, rare = np.zeros((1, 2)), np.zeros((1, 1)), np.full((1, 1), 10.0)
    assert support(centre, usual)[0] > 1.0 and support.state_outside(centre)[0]
    assert not support.action_outside(centre, usual)[0]
    edge = np.array([[1.02, 0.0]])  # a hair past the logged range of x
    assert support(edge, usual)[0] <= 1.0 and support(edge, rare)[0] > 1.0 and support.action_outside(edge, rare)[0]
    steps = np.concatenate([centre, edge, edge]), np.concatenate([usual, usual, rare])
    assert support.outside(*steps).tolist() == [True, False, True]  # its observation, neither, its action
    box = LogSupport(data, 0.01, behaviour=score, states="box")
    assert box.state_outside(edge)[0] and not box.state_outside(centre)[0]  # the range sees the edge, not the hole
    assert not LogSupport(data, 0.01, behaviour=score, states=None).state_outside(centre).any()
    with pytest.raises(ValueError, match="states: expected one of"):
        LogSupport(data, 0.01, behaviour=score, states="hull")
    with pytest.raises(ValueError, match=r"quantile: expected a share in \(0, 1\)"):
        LogSupport(data, 0.0, behaviour=score)
