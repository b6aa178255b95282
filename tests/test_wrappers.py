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


def test_joint_env_platform_sources_are_checked(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    reward, spec = model.trainer.discriminator.reward, model.spec
    platform = PolicySampler(model.world.platform_policy, platform_action_space(spec))
    logged = np.zeros((120, 8, 1), np.float32)
    with pytest.raises(ValueError, match="platform, replay_act_a: expected a source of platform actions, found neither"):
        JointAgentVecEnv(spec, toy.toy_transition, 2, reward, 1)
    with pytest.raises(ValueError, match=r"replay_act_a: expected shape \(120, 8, 1\), found \(3, 8, 1\)"):
        JointAgentVecEnv(spec, toy.toy_transition, 2, reward, 1, replay_act_a=np.zeros((3, 8, 1)))
    with pytest.raises(ValueError, match=r"replay_fraction: expected a share in \(0, 1\] .* found None"):
        JointAgentVecEnv(spec, toy.toy_transition, 2, reward, 1, platform=platform, replay_act_a=logged)
    with pytest.raises(ValueError, match="replay_fraction: needs both platform and replay_act_a, found 0.5 with only "
                                         "platform"):
        JointAgentVecEnv(spec, toy.toy_transition, 2, reward, 1, platform=platform, replay_fraction=0.5)
    with pytest.raises(ValueError, match=r"start_obs: expected shape \(120, 8, 3\) \(episodes, steps, obs_dim\)"):
        JointAgentVecEnv(spec, toy.toy_transition, 2, reward, 1, platform=platform, start_obs=np.zeros((120, 8, 2)))


def _logged_world(n_episodes=12, horizon=6, seed=0):
    """Logs whose every value names its episode and step: obs = (episode, step), a_A = 10 episode + step."""
    rng = np.random.default_rng(seed)
    ep, t = np.meshgrid(np.arange(n_episodes), np.arange(horizon), indexing="ij")
    obs = np.stack([ep, t], axis=2).astype(np.float32)
    act_a = (10.0 * ep + t)[..., None].astype(np.float32)
    data = TrajectoryDataset.from_arrays(obs, act_a, rng.normal(size=(n_episodes, horizon, 1)),
                                         lengths=rng.integers(2, horizon + 1, size=n_episodes))

    def transition(obs, act_a, act_b):  # the logged rule: the next step of the same episode
        return obs + np.array([0.0, 1.0], np.float32)

    return data, transition


def _raw(spec, obs_n, act_a_n):
    return spec.obs_norm.denormalize(obs_n), spec.act_a_norm.denormalize(act_a_n)


def test_replay_fraction_replays_logged_programs_in_its_share_of_the_slots():
    data, transition = _logged_world()
    spec = data.spec()
    constant = lambda obs, gen: np.full((obs.shape[0], 1), 0.25, np.float32)  # noqa: E731
    env = JointAgentVecEnv(spec, transition, 8, lambda o, a, b: np.zeros(len(o)), 0, platform=constant,
                           replay_act_a=spec.act_a_norm.normalize(data.act_a), replay_fraction=0.25, seed=1)
    assert env.replay_slots.tolist() == [True, True] + [False] * 6
    obs = env.reset()
    for _ in range(20):  # through several episode ends
        o, a = _raw(spec, obs[:, :2], obs[:, 2:3])
        episode, step = np.rint(o[:, 0]), np.rint(o[:, 1])
        np.testing.assert_allclose(a[:2, 0], 10 * episode[:2] + step[:2], atol=1e-3)  # the logged program
        np.testing.assert_allclose(obs[2:, 2], 0.25)  # pi_a's
        obs, _, _, infos = env.step(np.zeros((8, 1), np.float32))


def test_random_starts_begin_at_logged_steps_and_run_to_the_episode_end():
    data, transition = _logged_world()
    spec = data.spec()
    env = JointAgentVecEnv(spec, transition, 64, lambda o, a, b: np.zeros(len(o)), 0,
                           replay_act_a=spec.act_a_norm.normalize(data.act_a), start_obs=data.obs, seed=2)
    obs = env.reset()
    o, a = _raw(spec, obs[:, :2], obs[:, 2:3])
    episode, step = np.rint(o[:, 0]).astype(int), np.rint(o[:, 1]).astype(int)
    assert (step > 0).any() and (step == 0).any()  # not only first steps
    assert (step < data.lengths[episode]).all()
    np.testing.assert_allclose(a[:, 0], 10 * episode + step, atol=1e-3)  # the program logged at that very step
    left, first = data.lengths[episode] - step, np.ones(64, bool)  # first: the trajectories started by reset
    for k in range(1, int(left.max()) + 1):
        obs, _, dones, infos = env.step(np.zeros((64, 1), np.float32))
        np.testing.assert_array_equal(dones[first], (left == k)[first])  # it ends where its episode ends
        assert all(i.get("TimeLimit.truncated") for i, d in zip(infos, dones, strict=True) if d)
        first &= ~dones


def test_terminal_at_end_ends_trajectories_without_a_time_limit(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(terminal_at_end=True))
    env = model.trainer.agents[0].env
    assert env.terminal_at_end
    env.reset()
    for _ in range(toy.HORIZON):
        _, _, dones, infos = env.step(np.zeros((16, 1), np.float32))
    assert dones.all()
    assert not any("TimeLimit.truncated" in i for i in infos) and all("terminal_observation" in i for i in infos)
