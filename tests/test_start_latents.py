"""Simulated users drawn where the logs put them (``WorldConfig.start_latents="posterior"``).

The smallest confounded world (:mod:`sb3_demer.worlds.typed`): each logged episode has a hidden type ``h`` that the
logged policy aims at and the response follows.  A deconfounding world with an episode latent is fitted to it; each
logged episode's posterior draw must then carry that episode's type, and the world must start simulated episodes
from those draws (and only the first step's noise).  Where the type switches within an episode
(:func:`~sb3_demer.worlds.typed.switching_typed_logs`), a world whose kept state may switch
(``WorldConfig.latent_switch``) must explain the logs better than one that keeps it, find the switches, and its
pinned users must follow their types after them.
"""

import dataclasses
from contextlib import contextmanager

import numpy as np
import pytest
import torch as th

from sb3_demer import DEMER
from sb3_demer.episodes import sequence_log_prob_b
from sb3_demer.evaluation.metrics import simulate_open_loop
from sb3_demer.start_latents import (estimate_switch_rate, hidden_noise, logged_users, posterior_paths,
                                     posterior_start_noise, step_noise)
from sb3_demer.world import ReconstructedWorld
from sb3_demer.worlds.typed import switching_typed_logs, transition, typed_logs

N, T = 300, 6
SETTINGS = {"deconfound": True, "hidden_memory": True, "episode_latent": True, "hidden_dim": 1, "net_arch": [32, 32],
            "trainer": "likelihood", "seed": 0}


@pytest.fixture(scope="module")
def fitted():
    """Confounded typed logs, their types, and a world fitted with ``start_latents="posterior"`` (seconds)."""
    data, types = typed_logs(N, T, confounded=True, effect=0.5, seed=0)
    model = DEMER(data, transition, start_latents="posterior", **SETTINGS).learn(400 * data.n_steps)
    return data, types, model


def _first_hidden(world, noise):
    """``a_H`` at an episode's first step (zero observation, zero memory) for each row of ``noise``."""
    n = noise.shape[0]
    feats = np.concatenate([np.zeros((n, world.spec.obs_dim + world.spec.act_a_width + world.config.memory_dim)),
                            noise], 1).astype(np.float32)
    with th.no_grad():
        return world.joint_policy.mlp_extractor.hidden_action(th.as_tensor(feats)).numpy()


def test_each_logged_episodes_draw_carries_its_own_hidden_type(fitted):
    data, types, model = fitted
    world = model.world
    assert world.start_noise is not None and world.start_noise.shape == (N, 1)
    hidden = _first_hidden(world, world.start_noise)[:, 0]
    # identified up to an invertible map: the draws rank the episodes as their true types do
    assert abs(np.corrcoef(hidden, types)[0, 1]) > 0.8
    prior = _first_hidden(world, np.random.default_rng(99).normal(size=(N, 1)).astype(np.float32))[:, 0]
    assert abs(np.corrcoef(prior, types)[0, 1]) < 0.2  # a prior draw knows nothing of the episode
    # the same logs and seed give the same draws
    again = posterior_start_noise(world, data, seed=0)
    np.testing.assert_array_equal(again, posterior_start_noise(world, data, seed=0))


def test_simulated_episodes_start_from_the_draws_and_only_their_first_step(fitted):
    world = fitted[2].world
    memory = np.zeros((6, world.config.memory_dim), np.float32)
    memory[3:, -1] = 1.0  # rows 3-5 are past their first step
    eps = hidden_noise(world, 6, memory, generator=th.Generator().manual_seed(0))
    bank = {tuple(row) for row in world.start_noise}
    assert all(tuple(row) in bank for row in eps[:3]) and not any(tuple(row) in bank for row in eps[3:])
    assert np.all(hidden_noise(world, 6, memory, deterministic=True) == 0.0)
    # without draws kept the noise is exactly the N(0, I) it was
    prior = ReconstructedWorld.build(world.spec, dataclasses.replace(world.config, start_latents="prior"), transition)
    np.testing.assert_array_equal(hidden_noise(prior, 6, memory, generator=th.Generator().manual_seed(0)),
                                  th.randn((6, 1), generator=th.Generator().manual_seed(0)).numpy())


def test_pinned_logged_users_start_their_own_rows_and_are_released_after(fitted):
    world = fitted[2].world
    users = np.arange(6, dtype=np.float32)[:, None] / 10.0
    memory = np.zeros((6, world.config.memory_dim), np.float32)
    memory[4:, -1] = 1.0  # rows 4 and 5 are past their first step
    with logged_users(fitted[2], users):
        eps = hidden_noise(world, 6, memory, generator=th.Generator().manual_seed(0))
        with pytest.raises(ValueError, match="one row per pinned user"):
            hidden_noise(world, 5, memory[:5])
    np.testing.assert_array_equal(eps[:4], users[:4])  # each first step starts from its own user
    assert not np.isin(eps[4:], users).any()
    assert not hasattr(world, "pinned_users")  # the world's own draws again, chosen at random
    bank = {tuple(row) for row in world.start_noise}
    assert all(tuple(row) in bank for row in hidden_noise(world, 6, memory)[:4])
    with pytest.raises(ValueError, match="noise of shape"):
        with logged_users(world, np.zeros((6, 3))):
            pass


def test_the_draws_are_saved_with_the_world(fitted, tmp_path):
    model = fitted[2]
    model.save(tmp_path / "world.zip")
    loaded = DEMER.load(tmp_path / "world.zip", transition=transition)
    np.testing.assert_array_equal(loaded.world.start_noise, model.world.start_noise)
    assert loaded.world.config.start_latents == "posterior"


def test_bad_settings_are_named():
    data, _ = typed_logs(40, 3, confounded=True, seed=1)
    with pytest.raises(ValueError, match="start_latents: expected one of"):
        DEMER(data, transition, start_latents="bank", **SETTINGS)
    with pytest.raises(ValueError, match="start_latents: .* expected episode_latent > 0"):
        DEMER(data, transition, start_latents="posterior", **{**SETTINGS, "episode_latent": 0})
    with pytest.raises(ValueError, match="start_latents: the posterior draws use the likelihood trainer"):
        DEMER(data, transition, start_latents="posterior",
              **{**SETTINGS, "deconfound": False, "trainer": "adversarial"})
    plain = DEMER(data, transition, **{**SETTINGS, "episode_latent": 0})
    with pytest.raises(ValueError, match="world: a posterior draw .* needs a Gaussian hidden state kept"):
        posterior_start_noise(plain.world, data)
    with pytest.raises(ValueError, match="n_particles: expected an integer >= 1"):
        posterior_start_noise(DEMER(data, transition, **SETTINGS).world, data, n_particles=0)


SWITCH, N_SW, T_SW = 0.1, 400, 8


@pytest.fixture(scope="module")
def switching():
    """Logs whose users' type (-1 or 1) is drawn anew with probability 0.1 per step, held-out logs of the same, and a
    world fitted to them with ``latent_switch="auto"`` (seconds)."""
    data, _ = switching_typed_logs(N_SW, T_SW, SWITCH, effect=0.5, seed=3, binary=True)
    test, types = switching_typed_logs(N_SW, T_SW, SWITCH, effect=0.5, seed=4, binary=True)
    model = DEMER(data, transition, start_latents="posterior", latent_switch="auto", **SETTINGS)
    return test, types, model.learn(400 * data.n_steps)


@contextmanager
def _at_rate(model, rate):
    """The same fitted networks with another switch rate within the block (the rate changes inference and
    simulation only), the chosen one again after it."""
    world = model.world
    chosen = world.config
    world.config = dataclasses.replace(chosen, latent_switch=rate)
    try:
        yield world
    finally:
        world.config = chosen


def test_the_switch_rate_is_estimated_and_explains_switching_logs_better(switching):
    test, _, model = switching
    chosen = model.world.config.latent_switch
    # "auto" resolved by EM: the logs' redraws are 0.1 per step, half of them to the same type (invisible)
    assert 0.03 < chosen < 0.2, chosen
    ll = {}
    for rate in (0.0, chosen):
        with _at_rate(model, rate) as world:
            ll[rate] = float(np.nanmean(sequence_log_prob_b(world, test, seed=0)))
    assert ll[chosen] > ll[0.0] + 0.01, ll


def test_the_posterior_paths_find_the_switches_and_the_pinned_users_follow_them(switching):
    test, types, model = switching
    chosen = model.world.config.latent_switch
    flips = np.concatenate([np.zeros((N_SW, 1), bool), np.diff(types, axis=1) != 0], axis=1)  # a redraw may not flip
    users = posterior_paths(model.world, test, seed=0)
    assert users.noise.shape == (N_SW, 1) and users.switches.shape == (N_SW, T_SW) and not users.switches[:, 0].any()
    assert users.states.shape == (N_SW, T_SW, 1) and np.all(users.states[~users.switches] == 0.0)
    assert users.switches[flips].mean() > 3 * users.switches[~flips].mean()
    late, flipped = slice(T_SW // 2, T_SW), flips.any(axis=1)
    error = {}
    for rate in (0.0, chosen):
        with _at_rate(model, rate) as world:
            users = posterior_paths(world, test, seed=0)
            if rate == 0.0:
                assert not users.switches.any()
                np.testing.assert_array_equal(users.noise, posterior_start_noise(world, test, seed=0))
            with logged_users(world, users.noise, users.switches, users.states):
                replay = simulate_open_loop(model, test, transition, seed=0)
        error[rate] = float(np.mean((replay.act_b - test.act_b)[flipped][:, late] ** 2))
    # the users whose type flipped, replayed after it from paths that switch, respond nearer to what they did
    assert error[chosen] < 0.98 * error[0.0], error


def test_a_simulated_switch_takes_a_logged_users_first_state_and_leaves_the_memory_given(switching):
    world = switching[2].world
    rate = world.config.latent_switch
    assert world.start_hidden.shape == (N_SW, 1)
    memory = np.ones((4000, world.config.memory_dim), np.float32)
    memory[:, 0] = 7.0  # every row past its first step, in a kept state no logged user has
    before = memory.copy()
    _, read = step_noise(world, 4000, memory, generator=th.Generator().manual_seed(0))
    np.testing.assert_array_equal(memory, before)  # the caller's memory is not modified
    switched = read[:, 0] != 7.0
    assert abs(switched.mean() - rate) < 0.03 and np.all(read[:, -1] == 1.0)
    assert np.isin(read[switched, 0], world.start_hidden[:, 0]).all()  # a logged user's first state, kept
    with logged_users(world, world.start_noise[:3], np.zeros((3, 2), bool), np.zeros((3, 2, 1))):
        with pytest.raises(ValueError, match="one row per pinned user"):
            step_noise(world, 4000, memory)
    eps, read = step_noise(world, 4000, memory, deterministic=True)
    assert np.all(eps == 0.0) and read is memory  # the mean simulation keeps every state
    kept = ReconstructedWorld.build(world.spec, dataclasses.replace(world.config, latent_switch=0.0), transition)
    assert step_noise(kept, 4000, memory, generator=th.Generator().manual_seed(0))[1] is memory


def test_bad_switch_settings_are_named():
    data, _ = typed_logs(40, 3, confounded=True, seed=1)
    post = {**SETTINGS, "start_latents": "posterior"}
    with pytest.raises(ValueError, match=r"latent_switch: expected a probability per step in \[0, 1\) or 'auto'"):
        DEMER(data, transition, latent_switch=1.0, **post)
    with pytest.raises(ValueError, match="latent_switch: expected a finite value >= 0"):
        DEMER(data, transition, latent_switch=-0.1, **post)
    with pytest.raises(ValueError, match="latent_switch: expected a probability .* or 'auto', found 'often'"):
        DEMER(data, transition, latent_switch="often", **post)
    with pytest.raises(ValueError, match="latent_switch: .* expected episode_latent > 0"):
        DEMER(data, transition, latent_switch=0.1, **{**SETTINGS, "episode_latent": 0})
    with pytest.raises(ValueError, match="latent_switch: .* expected start_latents='posterior'"):
        DEMER(data, transition, latent_switch=0.1, **SETTINGS)
    world = DEMER(data, transition, **SETTINGS).world
    with pytest.raises(ValueError, match=r"start: expected a probability per step in \(0, 1\), found 0.0"):
        estimate_switch_rate(world, data, start=0.0)
    single, _ = typed_logs(40, 1, confounded=True, seed=1)
    with pytest.raises(ValueError, match="a switch rate needs episodes of two steps or more"):
        estimate_switch_rate(DEMER(single, transition, **SETTINGS).world, single)
    with pytest.raises(ValueError, match="both switches and states, or neither"):
        with logged_users(world, np.zeros((40, 1)), np.zeros((40, 3))):
            pass
    with pytest.raises(ValueError, match="switches of shape"):
        with logged_users(world, np.zeros((40, 1)), np.zeros((40, 2)), np.zeros((40, 3, 1))):
            pass
