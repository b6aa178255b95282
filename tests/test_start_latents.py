"""Simulated users drawn where the logs put them (``WorldConfig.start_latents="posterior"``).

The smallest confounded world (:mod:`sb3_demer.worlds.typed`): each logged episode has a hidden type ``h`` that the
logged policy aims at and the response follows.  A deconfounding world with an episode latent is fitted to it; each
logged episode's posterior draw must then carry that episode's type, and the world must start simulated episodes
from those draws (and only the first step's noise).
"""

import dataclasses

import numpy as np
import pytest
import torch as th

from sb3_demer import DEMER
from sb3_demer.start_latents import hidden_noise, logged_users, posterior_start_noise
from sb3_demer.world import ReconstructedWorld
from sb3_demer.worlds.typed import transition, typed_logs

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
