"""The benchmark implementations run and do the same work as the trainer (their timings live in benchmarks/)."""

import numpy as np
import pytest
import torch as th

from benchmarks.floor import FloorDEMER
from benchmarks.naive import NaiveDEMER
from sb3_demer import DEMER
from sb3_demer.worlds import toy
from tests.conftest import small_model_kwargs


def test_naive_and_floor_iterations_update_every_part(toy_data):
    world = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(net_arch=[64, 64]))
    naive = NaiveDEMER(world)
    before = [p.detach().clone() for p in naive.joint.policy.parameters()]
    naive.iteration()
    assert world.trainer.discriminator.n_disc_updates == 1
    # K = 2 generator steps of N = 16 trajectories x 8 steps per agent
    assert naive.joint.num_timesteps == naive.policy_a.num_timesteps == 2 * 16 * 8
    assert any(not th.equal(a, b) for a, b in zip(before, naive.joint.policy.parameters(), strict=True))
    assert len(naive.samples["a"]) == 16 * 8

    floor = FloorDEMER(world)
    before = [p.detach().clone() for p in floor.pb.parameters()]
    floor.iteration()
    assert world.trainer.discriminator.n_disc_updates == 2
    assert floor.samples["hb"][0].shape == (16 * 8, 3)
    assert any(not th.equal(a, b) for a, b in zip(before, floor.pb.parameters(), strict=True))
    assert all(np.isfinite(p.detach().numpy()).all() for p in floor.pa.parameters())


def test_discrete_twin_of_the_toy_world_quantises_both_actions_and_trains():
    from gymnasium import spaces

    from benchmarks.run import discrete_toy

    data, transition = discrete_toy(n_episodes=60)
    assert data.act_a_space == data.act_b_space == spaces.Discrete(5)
    shares = np.bincount(data.act_b[data.mask][:, 0].astype(int), minlength=5) / data.n_steps
    assert np.allclose(shares, 0.2, atol=0.06)  # quantile bins
    obs = data.obs[:4, 0]
    nxt = transition(obs, data.act_a[:4, 0], np.full((4, 1), 4.0))
    assert np.allclose(nxt[:, 2] - obs[:, 2], transition.centres_b[4])  # v += the top bin's centre
    model = DEMER(data, transition, **small_model_kwargs())
    model.learn(model.steps_per_iteration)
    assert model.world.joint_policy.action_space == spaces.Discrete(5)


def test_the_click_following_family_scores_the_clicked_topic_and_explores_before_any_click():
    from benchmarks.support_frontier import ClickFollowing

    obs = np.zeros((4000, 6), np.float32)
    obs[:2000, 2] = 1.3  # half the users clicked topic 2 recently, half nothing yet
    tilt = ClickFollowing(1.0, -1.0, 0.0, seed=0)(obs)
    assert (tilt[:2000, 2] == 1.0).all() and (tilt[:2000, [0, 1, 3, 4]] <= 0.0).all()
    assert tilt[:2000, [0, 1, 3, 4]].min() < -0.9 and tilt[:2000, [0, 1, 3, 4]].max() > -0.1
    assert (tilt[2000:] > 0.0).mean() > 0.4  # no click yet: uniform scores
    half = ClickFollowing(0.5, -1.0, -1.0, seed=0)(obs[:2000])
    focused = (half[:, 2] == 1.0) & (half[:, [0, 1, 3, 4]] == -1.0).all(axis=1)
    assert 0.45 < focused.mean() < 0.55
    with pytest.raises(ValueError, match="share, low, high"):
        ClickFollowing(1.0, 0.5, 0.0)


def test_the_precision_benchmark_recovers_the_true_boredom_and_values_the_true_response_exactly():
    """``benchmarks.response_precision``: the boredom it recovers from the slates is the world's own, its share of
    unaimed steps is the logged policy's exploring share, and its users, with the true response, earn what the
    true world's do."""
    from benchmarks import response_precision as P
    from sb3_demer.worlds import recommender as R

    world, rng = R.RecommenderWorld(50, 12, 0.2, seed=3), np.random.default_rng(0)
    state, acts, bored = world.initial_state(50, rng), [], []
    for _ in range(12):
        a = rng.uniform(-1, 1, (50, R.N_TOPICS)).astype(np.float32)
        bored.append(state["boredom"].copy())
        acts.append(a)
        world.step(a, state, rng)
    np.testing.assert_allclose(P.boredom_path(np.stack(acts, 1)), np.stack(bored, 1), atol=1e-6)
    interest, boredom, act_a, act_b = P.unaimed_rows(400, seed=1)
    assert abs(len(interest) / (400 * P.HORIZON) - 0.8) < 0.02
    assert act_a.shape == act_b.shape == (len(interest), R.N_TOPICS) and boredom.min() >= 0.0
    for make in (P.POLICIES["logged"], P.POLICIES["tilt [-1, 0]"]):  # its users are the true world's
        truth = R.RecommenderWorld(2000, P.HORIZON, P.CONFOUNDING, seed=4).rollout(make(0), seed=4)["returns"].mean()
        assert abs(P.value(R.click_probabilities, make(0), 2000, 4) - truth) < 0.2


def test_the_frontier_lets_a_saved_kept_state_switch_and_names_a_world_that_cannot(toy_data):
    from benchmarks.support_frontier import with_switch

    train = toy_data[0]
    kept = DEMER(train, toy.toy_transition, deconfound=True, hidden_memory=True, episode_latent=True,
                 start_latents="posterior", trainer="likelihood", **small_model_kwargs())
    assert with_switch(kept, train, 0.03, seed=0) == 0.03 and kept.world.config.latent_switch == 0.03
    rate = with_switch(kept, train, "auto", seed=0)  # estimated from the logs
    assert 0.0 <= rate < 1.0 and kept.world.config.latent_switch == rate
    plain = DEMER(train, toy.toy_transition, **small_model_kwargs())
    with pytest.raises(ValueError, match="latent_switch"):
        with_switch(plain, train, 0.03, seed=0)


def test_the_restarts_benchmark_refuses_fits_of_different_logs_naming_the_run():
    from benchmarks.restarts import main, same_logs
    from sb3_demer.worlds.typed import typed_logs

    a, b = typed_logs(20, 4, True, seed=0)[0], typed_logs(20, 4, True, seed=1)[0]
    same_logs({"run_a": {"train": a, "test": b}, "run_b": {"train": a, "test": b}})  # the same logs: accepted
    with pytest.raises(ValueError, match="'run_c''s test logs differ from 'run_a''s"):
        same_logs({"run_a": {"train": a, "test": b}, "run_c": {"train": a, "test": a}})
    with pytest.raises(SystemExit, match="--group-size: expected a size >= 1 that divides the 2 runs"):
        main(["run_a", "run_b", "--group-size", "3"])
