"""A response that does not read the responses' history (``WorldConfig.response_obs``, ``sb3_demer.exogenous``)."""

import numpy as np
import pytest

from sb3_demer import DEMER
from sb3_demer.config import WorldConfig
from sb3_demer.data import TrajectoryDataset
from sb3_demer.exogenous import endogenous_columns


def transition(obs, act_a, act_b):
    """Column 0 is the decayed responses, column 1 a clock, column 2 column 0 a step late (built from the responses
    through column 0), column 3 the last platform action."""
    return np.stack([0.7 * obs[:, 0] + act_b[:, 0], obs[:, 1] + 1.0, obs[:, 0], act_a[:, 0]], axis=1).astype(np.float32)


def logs(n=40, horizon=6, seed=0):
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, horizon, 4), np.float32)
    act_a = rng.uniform(-1, 1, (n, horizon, 1)).astype(np.float32)
    act_b = (rng.random((n, horizon, 1)) < 0.3).astype(np.float32)
    for t in range(horizon - 1):
        obs[:, t + 1] = transition(obs[:, t], act_a[:, t], act_b[:, t])
    return TrajectoryDataset.from_arrays(obs, act_a, act_b)


def test_the_columns_the_responses_build_are_found_directly_and_through_other_columns():
    assert endogenous_columns(transition, logs()).tolist() == [True, False, True, False]


def test_the_hidden_agent_and_the_response_ignore_those_columns_and_keep_ignoring_them_after_loading(tmp_path):
    data = logs()
    kw = {"trainer": "likelihood", "hidden_dim": 2, "hidden_memory": True, "net_arch": [16, 16], "seed": 0}
    model = DEMER(data, transition, response_obs="exogenous", **kw)
    model.learn(2 * data.n_steps)
    obs = np.tile(np.array([[0.5, 2.0, 0.5, 0.3]], np.float32), (3, 1))
    moved = obs.copy()
    moved[:, [0, 2]] = [[2.0, 1.0], [0.0, 3.0], [1.5, 0.0]]  # only the columns the responses build
    act = np.full((3, 1), 0.2, np.float32)

    def mean_response(world, x):
        world.start_episodes()
        return world.predict_action_b(x, act, deterministic=True)

    np.testing.assert_allclose(mean_response(model.world, moved), mean_response(model.world, obs), rtol=1e-6)
    clock = obs.copy()
    clock[:, 1] = 5.0
    assert not np.allclose(mean_response(model.world, clock), mean_response(model.world, obs))
    model.save(tmp_path / "world.zip")
    loaded = DEMER.load(tmp_path / "world.zip", transition=transition)
    np.testing.assert_allclose(mean_response(loaded.world, moved), mean_response(model.world, obs), rtol=1e-6)
    plain = DEMER(data, transition, **kw)  # the default reads every column
    assert not np.allclose(mean_response(plain.world, moved), mean_response(plain.world, obs))


def test_bad_settings_are_refused_naming_the_field():
    with pytest.raises(ValueError, match="response_obs: expected one of"):
        WorldConfig(response_obs="some")
    with pytest.raises(ValueError, match="response_obs: .* hidden_memory=True"):
        WorldConfig(hidden_dim=2, response_obs="exogenous")
    every = lambda obs, act_a, act_b: obs + act_b[:, :1]  # noqa: E731 (every column built from the response)
    with pytest.raises(ValueError, match="response_obs: the transition builds every observation column"):
        DEMER(logs(), every, trainer="likelihood", hidden_dim=2, hidden_memory=True, response_obs="exogenous")
