import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_demer import DEMER, TrajectoryDataset
from sb3_demer.worlds import toy
from tests.conftest import small_model_kwargs
from wrappers import JointAgentVecEnv, PolicyAgentVecEnv, PolicySampler, SingleEnvView
from wrappers.simulated import platform_action_space, response_action_space


def _single_envs(data):
    """Single-trajectory views of both agent envs, wired to a (tiny) model's policies and discriminator."""
    model = DEMER(data, toy.toy_transition, **small_model_kwargs())
    spec, hid, w = model.spec, model.hidden_dim, model.world
    reward = model.trainer.discriminator.reward
    joint = JointAgentVecEnv(spec, toy.toy_transition, 1, reward, hid, seed=0,
                             platform=PolicySampler(w.platform_policy, platform_action_space(spec)))
    respond = PolicySampler(w.joint_policy, response_action_space(spec))
    policy = PolicyAgentVecEnv(spec, toy.toy_transition, 1, respond, reward, hid, seed=0)
    return model, joint, policy


@pytest.mark.parametrize("which", ["joint", "policy"])
def test_single_env_views_pass_both_checkers(toy_data, which):
    _, joint, policy = _single_envs(toy_data[0])
    env = SingleEnvView(joint if which == "joint" else policy)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)


def test_horizon_sets_truncation_and_terminal_observation(toy_data):
    model, _, _ = _single_envs(toy_data[0])
    env = model.trainer.agents[0].env  # the joint agent's batched env, 16 trajectories
    obs = env.reset()
    assert obs.shape == (16, 3 + 1 + 1)
    for t in range(toy.HORIZON):
        obs, rewards, dones, infos = env.step(np.zeros((16, 1), np.float32))
        assert rewards.shape == (16,) and np.isfinite(rewards).all() and (rewards >= 0).all()
        if t < toy.HORIZON - 1:
            assert not dones.any() and not any("terminal_observation" in i for i in infos)
    assert dones.all()
    assert all(i["TimeLimit.truncated"] for i in infos)
    terminal = np.stack([i["terminal_observation"] for i in infos])
    # terminal observations continue the trajectory (tw went 1..7, 1 and wraps to 2); new ones restart at tw=1
    tw_term = terminal[:, 0] * model.spec.obs_norm.std[0] + model.spec.obs_norm.mean[0]
    tw_new = obs[:, 0] * model.spec.obs_norm.std[0] + model.spec.obs_norm.mean[0]
    np.testing.assert_allclose(tw_term, 2.0, atol=1e-4)
    np.testing.assert_allclose(tw_new, 1.0, atol=1e-4)
    samples = env.generated_samples()
    assert samples[0].shape == (16 * toy.HORIZON, 3)


def test_variable_length_episodes_end_at_their_own_length():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(30, 6, 2)).astype(np.float32)
    lengths = rng.integers(1, 7, size=30)
    data = TrajectoryDataset.from_arrays(obs, rng.normal(size=(30, 6, 1)), rng.normal(size=(30, 6, 1)),
                                         lengths=lengths)
    step = lambda o, a, b: o + 0.1 * b  # noqa: E731
    model = DEMER(data, step, **small_model_kwargs(n_envs=64))
    env = model.trainer.agents[1].env
    env.reset()
    starts = env._length.copy()
    done_at = np.full(64, -1)
    for t in range(6):
        _, _, dones, _ = env.step(np.zeros((64, 1), np.float32))
        done_at[(done_at < 0) & dones] = t + 1
    np.testing.assert_array_equal(done_at, starts)
    assert set(np.unique(starts)) <= set(lengths.tolist())


def test_env_is_reproducible_under_its_seed(toy_data):
    _, joint, _ = _single_envs(toy_data[0])
    runs = []
    for _ in range(2):
        joint.seed(7)
        o = [joint.reset()]
        for _ in range(5):
            o.append(joint.step(np.full((1, 1), 0.3, np.float32))[0])
        runs.append(np.concatenate(o))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_transition_with_wrong_output_is_refused(toy_data):
    _, joint, _ = _single_envs(toy_data[0])
    joint.transition = lambda o, a, b: o[:, :2]
    joint.reset()
    with pytest.raises(ValueError, match=r"transition: expected next_obs of shape \(1, 3\), found \(1, 2\)"):
        joint.step(np.zeros((1, 1), np.float32))
    joint.transition = lambda o, a, b: o * np.nan
    with pytest.raises(ValueError, match="transition: expected finite next_obs"):
        joint.step(np.zeros((1, 1), np.float32))


def test_wrappers_depend_on_no_part_of_sb3_demer():
    import ast
    import pathlib

    for path in pathlib.Path(wrappers_dir()).glob("*.py"):
        tree = ast.parse(path.read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert not any(m == "sb3_demer" or m.startswith("sb3_demer.") for m in imported), path.name


def wrappers_dir():
    import wrappers

    return wrappers.__path__[0]


def test_checkpoint_state_round_trip_continues_the_same_trajectories(toy_data):
    _, joint, _ = _single_envs(toy_data[0])
    joint.reset()
    joint.step(np.zeros((1, 1), np.float32))
    state = joint.get_state()
    after = [joint.step(np.full((1, 1), 0.2, np.float32))[0] for _ in range(6)]
    joint.set_state(state)
    again = [joint.step(np.full((1, 1), 0.2, np.float32))[0] for _ in range(6)]
    np.testing.assert_array_equal(np.concatenate(after), np.concatenate(again))
    with pytest.raises(ValueError, match="state: expected 1 trajectories, found 3"):
        joint.set_state({**state, "t": np.zeros(3, np.int64)})


def test_joint_env_needs_exactly_one_platform_source(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    reward = model.trainer.discriminator.reward
    with pytest.raises(ValueError, match="platform, replay_act_a: expected exactly one source .* found neither"):
        JointAgentVecEnv(model.spec, toy.toy_transition, 2, reward, 1)
    with pytest.raises(ValueError, match=r"replay_act_a: expected shape \(120, 8, 1\), found \(3, 8, 1\)"):
        JointAgentVecEnv(model.spec, toy.toy_transition, 2, reward, 1, replay_act_a=np.zeros((3, 8, 1)))
