"""Traces of the platform's past actions as observation columns (``sb3_demer.action_trace``)."""

import numpy as np
import pytest

from sb3_demer.action_trace import ActionTrace
from sb3_demer.data import TrajectoryDataset
from sb3_demer.exogenous import endogenous_columns
from sb3_demer.worlds import recommender as R


def base(obs, act_a, act_b):
    """Column 0 the decayed responses, column 1 a clock."""
    return np.stack([0.7 * obs[:, 0] + act_b[:, 0], obs[:, 1] + 1.0], axis=1).astype(np.float32)


base.terminal = lambda obs, act_a, act_b: obs[:, 1] >= 3.0


def logs(n=5, horizon=6, seed=0):
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, horizon, 2), np.float32)
    act_a = rng.uniform(-1, 1, (n, horizon, 2)).astype(np.float32)
    act_b = (rng.random((n, horizon, 1)) < 0.3).astype(np.float32)
    for t in range(horizon - 1):
        obs[:, t + 1] = base(obs[:, t], act_a[:, t], act_b[:, t])
    lengths = np.resize([6, 4, 6, 2, 6], n)
    return TrajectoryDataset.from_arrays(obs, act_a, act_b, lengths=lengths,
                                         obs_names=["recent", "clock"], act_a_names=["x", "y"], act_b_names=["b"])


def test_the_logs_gain_each_episodes_traces_of_its_own_actions_and_keep_the_rest():
    data, trace = logs(), ActionTrace((0.0, 0.5))
    obs_before = data.obs.copy()
    wide = trace.dataset(data)
    np.testing.assert_array_equal(data.obs, obs_before)  # the user's logs are not modified
    assert list(wide.feature_names["obs"]) == ["recent", "clock", "trace0_x", "trace0_y", "trace0.5_x", "trace0.5_y"]
    np.testing.assert_array_equal(wide.obs[..., :2], data.obs)
    np.testing.assert_array_equal(wide.obs[:, 0, 2:], 0.0)
    # decay 0: the previous action itself; decay 0.5: the recurrence by hand
    np.testing.assert_allclose(wide.obs[:, 1:, 2:4], data.act_a[:, :-1], atol=1e-6)
    z = np.zeros((5, 2))
    for t in range(1, 6):
        z = 0.5 * z + 0.5 * data.act_a[:, t - 1]
        np.testing.assert_allclose(wide.obs[:, t, 4:], z, atol=1e-6)
    np.testing.assert_array_equal(wide.lengths, data.lengths)
    assert wide.act_b_space == data.act_b_space


def test_the_traced_transition_moves_the_original_columns_by_the_base_and_the_traces_by_the_actions():
    data, trace = logs(), ActionTrace((0.5, 0.9))
    wide, step = trace.dataset(data), trace.transition(base)
    for t in range(5):
        np.testing.assert_allclose(step(wide.obs[:, t], data.act_a[:, t], data.act_b[:, t]), wide.obs[:, t + 1],
                                   atol=1e-6)
    assert step.terminal(wide.obs[:, 3], data.act_a[:, 3], data.act_b[:, 3]).all()
    assert not step.terminal(wide.obs[:, 1], data.act_a[:, 1], data.act_b[:, 1]).any()
    with pytest.raises(ValueError, match="already moves action traces"):
        trace.transition(step)
    with pytest.raises(ValueError, match="trace columns"):
        step(data.obs[:, 0], data.act_a[:, 0], data.act_b[:, 0])


def test_the_traces_do_not_move_with_the_responses():
    data, trace = logs(40), ActionTrace((0.5, 0.9))
    assert endogenous_columns(trace.transition(base), trace.dataset(data)).tolist() == [True, False] + [False] * 4


def test_a_policy_of_the_traces_acts_on_the_true_world_as_it_would_on_the_widened_logs():
    trace = ActionTrace((0.5, 0.9))
    k = R.N_TOPICS

    def reads_traces(wide):  # focus on the topic the slow trace holds least of, unless the fast one says otherwise
        slow, fast = wide[:, -k:], wide[:, -2 * k:-k]
        return R.focused(np.argmin(slow + 0.3 * fast, axis=1))

    world = R.RecommenderWorld(50, 8, 0.2, seed=0)
    run = world.rollout(trace.policy(reads_traces, k), "test", 0)
    assert len({tuple(a) for a in run["act_a"][:, 1:].reshape(-1, k)}) > 1  # the traces do change the actions
    data = TrajectoryDataset.from_arrays(run["obs"], run["act_a"], run["act_b"])
    wide = trace.dataset(data)
    for t in range(8):
        np.testing.assert_array_equal(reads_traces(wide.obs[:, t]), run["act_a"][:, t])


@pytest.mark.parametrize("decays, match", [((), "at least one"), ((1.0,), r"\[0, 1\)"), ((0.5, 0.5), "distinct")])
def test_bad_decays_are_refused(decays, match):
    with pytest.raises(ValueError, match=match):
        ActionTrace(decays)


def test_the_recommender_experiment_refuses_bad_decays_before_training():
    from sb3_demer.experiments.recommender import make_config

    with pytest.raises(ValueError, match=r"action_trace: decays: expected values in \[0, 1\)"):
        make_config("tiny", action_trace=(0.5, 1.5))
    assert make_config("tiny", action_trace=(0.5, 0.9)).action_trace == (0.5, 0.9)


def test_sorted_traces_follow_the_actions_shape_and_not_which_coordinate_was_which():
    data, trace = logs(), ActionTrace((0.5,), features="sorted")
    wide = trace.dataset(data)
    assert list(wide.feature_names["obs"])[2:] == ["trace0.5_rank1", "trace0.5_rank2"]
    z = np.zeros((5, 2))
    for t in range(1, 6):
        z = 0.5 * z + 0.5 * np.sort(data.act_a[:, t - 1], axis=1)[:, ::-1]
        np.testing.assert_allclose(wide.obs[:, t, 2:], z, atol=1e-6)
    # logs whose actions swap their coordinates have the same traces: the aim at one item or another is not kept
    swapped = TrajectoryDataset.from_arrays(data.obs, data.act_a[..., ::-1].copy(), data.act_b, lengths=data.lengths)
    np.testing.assert_allclose(trace.dataset(swapped).obs[..., 2:], wide.obs[..., 2:], atol=1e-6)
    # the transition and a policy on the true world keep the same sorted traces
    step = trace.transition(base)
    np.testing.assert_allclose(step(wide.obs[:, 2], data.act_a[:, 2], data.act_b[:, 2]), wide.obs[:, 3], atol=1e-6)


def test_every_focused_slate_has_the_same_sorted_trace_whatever_its_topic():
    trace, k = ActionTrace((0.9,), features="sorted"), R.N_TOPICS
    slates = R.focused(np.arange(k))
    traces = trace.step(np.zeros((k, k)), slates)
    np.testing.assert_allclose(traces, traces[:1].repeat(k, axis=0))
    assert not np.allclose(ActionTrace((0.9,)).step(np.zeros((k, k)), slates), traces[:1])


def test_bad_trace_features_are_refused_with_the_field_named():
    from sb3_demer.experiments.recommender import make_config

    with pytest.raises(ValueError, match=r"features: expected one of \['actions', 'sorted'\], found 'topics'"):
        ActionTrace((0.5,), features="topics")
    with pytest.raises(ValueError, match=r"trace_features: expected one of"):
        make_config("tiny", action_trace=(0.5,), trace_features="topics")
    assert make_config("tiny", action_trace=(0.5,), trace_features="sorted").trace_features == "sorted"


def test_the_followed_logs_hold_the_sorted_actions_and_nothing_else_changes():
    data = logs()
    before = data.act_a.copy()
    followed = ActionTrace((0.5,), features="sorted").followed(data)
    np.testing.assert_array_equal(data.act_a, before)
    np.testing.assert_allclose(followed.act_a, np.sort(data.act_a, axis=2)[..., ::-1], atol=1e-7)
    np.testing.assert_array_equal(followed.obs, data.obs)
    np.testing.assert_array_equal(followed.act_b, data.act_b)
    assert list(followed.feature_names["act_a"]) == ["rank1", "rank2"]
    np.testing.assert_array_equal(ActionTrace((0.5,)).followed(data).act_a, data.act_a)
