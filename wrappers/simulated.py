"""Batched simulators of the two DEMER agents' worlds, as SB3 ``VecEnv``.

Each env runs ``n_envs`` simulated trajectories at once (Algorithm 1, lines 5-17): every step is one call of
the other agent's policy, one call of the discriminator reward and one call of the user's transition, for all
trajectories together.  Agents see *normalised* observations and act in normalised action units (the
:class:`~sb3_demer.data.Normalizer` of the training data); the transition and the reward receive raw units.

* :class:`PolicyAgentVecEnv` -- the platform ``pi_a`` is the learning agent: it emits ``a_A``, the current joint
  policy ``pi_hb`` answers ``a_B`` inside the env, reward ``r^A = -log(1 - D(o_A, a_A, 0))`` (paper eq. 17).
* :class:`JointAgentVecEnv` -- the joint policy ``pi_hb`` is the learning agent: it observes ``<o_A, a_A, eps>``
  with ``a_A`` drawn from the current ``pi_a`` inside the env and ``eps ~ N(0, I)`` the exogenous noise of the
  hidden confounder (see :mod:`sb3_demer.policies`), emits ``a_B``, reward ``r^HB = -log(1 - D(o_A, a_A, a_B))``
  (paper eq. 16).

A trajectory starts from the first observation of a randomly drawn logged episode and lasts as long as that
episode; at its end the env reports ``terminal_observation`` and ``TimeLimit.truncated = True`` so that SB3
bootstraps the value (SB3 issue #633), then starts a new trajectory in that slot.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from sb3_demer.data import DataSpec

#: ``transition(obs, act_a, act_b) -> next_obs``, batched numpy arrays in raw units.
Transition = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: ``reward(obs_n, act_a_n, act_b_n | None) -> (n,)`` in normalised units (the discriminator's reward).
SimReward = Callable[[np.ndarray, np.ndarray, np.ndarray | None], np.ndarray]


def box(low: np.ndarray, high: np.ndarray) -> spaces.Box:
    """Float32 box from per-dimension bounds."""
    return spaces.Box(low=np.asarray(low, np.float32), high=np.asarray(high, np.float32), dtype=np.float32)


def unbounded_box(dim: int) -> spaces.Box:
    return spaces.Box(low=-np.inf, high=np.inf, shape=(dim,), dtype=np.float32)


def check_transition_output(next_obs: Any, n: int, obs_dim: int) -> np.ndarray:
    """Validate what a user transition returned for a batch of ``n`` states."""
    arr = np.asarray(next_obs)
    if arr.shape != (n, obs_dim):
        raise ValueError(f"transition: expected next_obs of shape {(n, obs_dim)}, found {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise TypeError(f"transition: expected numeric next_obs, found dtype {arr.dtype}")
    if not np.isfinite(arr).all():
        raise ValueError("transition: expected finite next_obs, found NaN/inf")
    return arr.astype(np.float32, copy=False)


def check_reward_output(reward: Any, n: int, where: str = "") -> np.ndarray:
    """Validate what a user reward function returned for a batch of ``n`` rows: one finite number per row.

    :param where: appended to the error message (e.g. ``" at step 3"``)
    :return: the rewards as float64 ``(n,)``
    """
    arr = np.asarray(reward, dtype=np.float64).reshape(-1)
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise ValueError(f"reward_fn: expected {n} finite rewards (one per row), found shape {arr.shape} with "
                         f"{int((~np.isfinite(arr)).sum())} non-finite{where}")
    return arr


class PolicySampler:
    """Batched actions of an SB3 actor-critic policy, drawn with the caller's own torch generator.

    Sampling with an explicit generator keeps a seeded env reproducible whatever else uses torch's global RNG
    (``generator=None`` uses the global one).

    :param policy: an SB3 policy with a diagonal Gaussian action distribution
    :param action_space: actions are clipped to it, as SB3 does before ``env.step``
    """

    def __init__(self, policy: BasePolicy, action_space: spaces.Box) -> None:
        self.policy = policy
        self.low = th.as_tensor(action_space.low)
        self.high = th.as_tensor(action_space.high)

    @th.no_grad()
    def __call__(self, obs: np.ndarray, generator: th.Generator | None, deterministic: bool = False) -> np.ndarray:
        """:param obs: normalised observations ``(n, obs_dim)`` -> actions ``(n, act_dim)``"""
        dist = self.policy.get_distribution(th.as_tensor(obs, device=self.policy.device)).distribution
        action = dist.mean.cpu()
        if not deterministic:
            action = action + dist.stddev.cpu() * th.randn(action.shape, generator=generator)
        return th.clamp(action, self.low, self.high).numpy()


class SimulatedVecEnv(VecEnv):
    """Shared trajectory machinery of the two agent envs; subclasses say who acts and which reward applies.

    :param spec: statistics of the logged data (start states, lengths, normalisers, action ranges)
    :param transition: the predefined transition ``transition(obs, act_a, act_b) -> next_obs`` (raw units)
    :param n_envs: number of simulated trajectories ``N``
    :param hidden_dim: dimension of the hidden confounder's exogenous noise (0: no confounder, as in MAIL)
    :param seed: seed of the env's own random generators
    """

    #: ``"a"`` or ``"hb"``: which discriminator task this env's samples and rewards belong to
    role: str = ""

    def __init__(
        self,
        spec: DataSpec,
        transition: Transition | None,
        n_envs: int,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        hidden_dim: int = 0,
        seed: int | None = None,
    ) -> None:
        if n_envs < 1:
            raise ValueError(f"n_envs: expected >= 1, found {n_envs}")
        self.render_mode = None
        super().__init__(n_envs, observation_space, action_space)
        self.data_spec = spec
        self.transition = transition
        self.hidden_dim = hidden_dim
        self.reward_fn: SimReward | None = None
        self._actions: np.ndarray | None = None
        self._obs_raw = np.zeros((n_envs, spec.obs_dim), np.float32)
        self._t = np.zeros(n_envs, np.int64)
        self._length = np.ones(n_envs, np.int64)
        self._episode = np.zeros(n_envs, np.int64)
        self._samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.record_samples = True
        self.seed(seed)

    # ------------------------------------------------------------------ subclass hooks
    def _agent_obs(self, obs_raw: np.ndarray, episode: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Normalised agent observations for raw states ``(m, obs_dim)``; may draw the other agent's action.

        :param episode: index of the logged episode each row started from ``(m,)``
        :param t: time step of each row ``(m,)``
        """
        raise NotImplementedError

    def _joint_actions(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(act_a_n, act_b_n)`` of the current step given the learning agent's (clipped) ``actions``."""
        raise NotImplementedError

    def _reward(self, obs_n: np.ndarray, act_a_n: np.ndarray, act_b_n: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # ------------------------------------------------------------------ VecEnv API
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Re-seed the env's numpy and torch generators (start states, hidden noise, the other agent's samples)."""
        self._rng = np.random.default_rng(seed)
        self._torch_rng = th.Generator()
        self._torch_rng.manual_seed(int(self._rng.integers(2**62)))
        return [seed] * self.num_envs

    def _sample_starts(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` random logged episodes: their first observations, lengths and indices."""
        idx = self._rng.integers(0, self.data_spec.init_obs.shape[0], size=n)
        return self.data_spec.init_obs[idx].astype(np.float32), self.data_spec.lengths[idx], idx

    def reset(self) -> np.ndarray:
        if self._seeds[0] is not None:
            self.seed(self._seeds[0])
            self._reset_seeds()
        self._obs_raw, self._length, self._episode = self._sample_starts(self.num_envs)
        self._t[:] = 0
        return self._agent_obs(self._obs_raw, self._episode, self._t)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_async must be called before step_wait"
        if self.transition is None:
            raise RuntimeError("transition: this world was loaded without a transition; pass transition= to load()")
        actions = np.clip(self._actions, self.action_space.low, self.action_space.high)
        obs_n = self.data_spec.obs_norm.normalize(self._obs_raw)
        act_a_n, act_b_n = self._joint_actions(actions)
        rewards = self._reward(obs_n, act_a_n, act_b_n).astype(np.float32)
        if self.record_samples:
            self._samples.append((obs_n, act_a_n, act_b_n))

        next_raw = check_transition_output(
            self.transition(
                self._obs_raw.copy(), self.data_spec.act_a_norm.denormalize(act_a_n), self.data_spec.act_b_norm.denormalize(act_b_n)
            ),
            self.num_envs,
            self.data_spec.obs_dim,
        )
        self._t += 1
        dones = self._t >= self._length
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            # One batched call of the other agent's policy for both the terminal observations (SB3 bootstraps the
            # value on them) and the new trajectories' first observations.
            done_idx = np.flatnonzero(dones)
            term_episode, term_t = self._episode[done_idx], self._t[done_idx]
            start_raw, start_len, start_episode = self._sample_starts(done_idx.size)
            new_raw = next_raw.copy()
            new_raw[done_idx] = start_raw
            self._length[done_idx] = start_len
            self._episode[done_idx] = start_episode
            self._t[done_idx] = 0
            both = self._agent_obs(np.concatenate([next_raw[done_idx], new_raw]),
                                   np.concatenate([term_episode, self._episode]), np.concatenate([term_t, self._t]))
            terminal, new_obs = both[: done_idx.size], both[done_idx.size :]
            for j, i in enumerate(done_idx):
                infos[i]["terminal_observation"] = terminal[j]
                infos[i]["TimeLimit.truncated"] = True
        else:
            new_raw = next_raw
            new_obs = self._agent_obs(new_raw, self._episode, self._t)
        self._obs_raw = new_raw
        return new_obs, rewards, dones, infos

    def close(self) -> None:
        pass

    # The trajectories are one batched object, so attribute access treats every index alike.
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        return [getattr(self, method_name)(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    # ------------------------------------------------------------------ generated samples for the discriminator
    def clear_samples(self) -> None:
        """Forget the recorded generated samples (called at the start of every rollout)."""
        self._samples = []

    def generated_samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalised ``(obs, act_a, act_b)`` of every step since :meth:`clear_samples`, each ``(n, dim)``."""
        if not self._samples:
            raise RuntimeError("no generated samples recorded: step the env first")
        return tuple(np.concatenate(part) for part in zip(*self._samples, strict=True))  # type: ignore[return-value]


class PolicyAgentVecEnv(SimulatedVecEnv):
    """The policy agent ``pi_a``'s world: it emits ``a_A``; the joint policy ``pi_hb`` answers inside.

    Observation: normalised ``o_A`` ``(obs_dim,)``.  Action: normalised ``a_A`` within the logged range.
    Reward: ``r^A = -log(1 - D(o_A, a_A, 0))``.  Call :meth:`set_joint_policy` before stepping.
    """

    role = "a"

    def __init__(self, spec: DataSpec, transition: Transition | None, n_envs: int, hidden_dim: int = 0,
                 seed: int | None = None) -> None:
        act_space = box(spec.act_a_norm.normalize(spec.act_a_low), spec.act_a_norm.normalize(spec.act_a_high))
        super().__init__(spec, transition, n_envs, unbounded_box(spec.obs_dim), act_space, hidden_dim, seed)
        self.joint_sampler: PolicySampler | None = None

    def set_joint_policy(self, policy: BasePolicy, action_space: spaces.Box) -> None:
        self.joint_sampler = PolicySampler(policy, action_space)

    def _agent_obs(self, obs_raw: np.ndarray, episode: np.ndarray, t: np.ndarray) -> np.ndarray:
        return self.data_spec.obs_norm.normalize(obs_raw)

    def _joint_actions(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        assert self.joint_sampler is not None, "call set_joint_policy() first"
        obs_n = self.data_spec.obs_norm.normalize(self._obs_raw)
        eps = self._rng.standard_normal((self.num_envs, self.hidden_dim)).astype(np.float32)
        act_b = self.joint_sampler(np.concatenate([obs_n, actions, eps], axis=1), self._torch_rng)
        return actions, act_b

    def _reward(self, obs_n: np.ndarray, act_a_n: np.ndarray, act_b_n: np.ndarray) -> np.ndarray:
        assert self.reward_fn is not None, "no reward_fn: attach a DiscriminatorCallback"
        return self.reward_fn(obs_n, act_a_n, None)


class JointAgentVecEnv(SimulatedVecEnv):
    """The joint policy ``pi_hb``'s world: it observes ``<o_A, a_A, eps>`` and emits ``a_B``.

    ``a_A`` comes from the current ``pi_a`` (call :meth:`set_policy_a`) or, with :meth:`set_replay`, is replayed
    from the logged episode whose start state the trajectory uses (GAIL's static platform; the terminal
    observation, used only for SB3's value bootstrap, repeats the episode's last logged action).
    Reward: ``r^HB = -log(1 - D(o_A, a_A, a_B))``.
    """

    role = "hb"

    def __init__(self, spec: DataSpec, transition: Transition | None, n_envs: int, hidden_dim: int = 0,
                 seed: int | None = None) -> None:
        obs_dim = spec.obs_dim + spec.act_a_dim + hidden_dim
        act_space = box(spec.act_b_norm.normalize(spec.act_b_low), spec.act_b_norm.normalize(spec.act_b_high))
        super().__init__(spec, transition, n_envs, unbounded_box(obs_dim), act_space, hidden_dim, seed)
        self.policy_a_sampler: PolicySampler | None = None
        self.replay_act_a: np.ndarray | None = None
        self._act_a_n = np.zeros((n_envs, spec.act_a_dim), np.float32)

    def set_policy_a(self, policy: BasePolicy, action_space: spaces.Box) -> None:
        self.policy_a_sampler = PolicySampler(policy, action_space)

    def set_replay(self, act_a: np.ndarray) -> None:
        """Replay logged platform actions instead of querying ``pi_a``.

        :param act_a: normalised logged ``a_A`` ``(n_episodes, T, act_a_dim)``, episodes as in the spec
        """
        expected = (self.data_spec.init_obs.shape[0], int(self.data_spec.lengths.max()), self.data_spec.act_a_dim)
        if act_a.shape != expected:
            raise ValueError(f"act_a: expected replay actions of shape {expected}, found {act_a.shape}")
        self.replay_act_a = act_a.astype(np.float32)

    def _agent_obs(self, obs_raw: np.ndarray, episode: np.ndarray, t: np.ndarray) -> np.ndarray:
        obs_n = self.data_spec.obs_norm.normalize(obs_raw)
        if self.replay_act_a is not None:
            step = np.minimum(t, self.data_spec.lengths[episode] - 1)
            act_a = self.replay_act_a[episode, step]
        else:
            assert self.policy_a_sampler is not None, "call set_policy_a() or set_replay() first"
            act_a = self.policy_a_sampler(obs_n, self._torch_rng)
        eps = self._rng.standard_normal((obs_raw.shape[0], self.hidden_dim)).astype(np.float32)
        # The last num_envs rows are the observations the trajectories continue from.
        self._act_a_n = act_a[-self.num_envs :]
        return np.concatenate([obs_n, act_a, eps], axis=1)

    def _joint_actions(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._act_a_n, actions

    def _reward(self, obs_n: np.ndarray, act_a_n: np.ndarray, act_b_n: np.ndarray) -> np.ndarray:
        assert self.reward_fn is not None, "no reward_fn: attach a DiscriminatorCallback"
        return self.reward_fn(obs_n, act_a_n, act_b_n)
