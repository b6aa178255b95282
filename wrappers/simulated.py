"""Batched simulators of the two DEMER agents' worlds, as SB3 ``VecEnv``.

Each env runs ``n_envs`` simulated trajectories at once (Algorithm 1, lines 5-17): every step is one call of
the other agent's policy, one call of the discriminator reward and one call of the user's transition, for all
trajectories together.  Agents see *normalised* observations and act in normalised action units (the
normalisers of the training data); the transition and the reward receive raw units.

* :class:`PolicyAgentVecEnv` -- the platform ``pi_a`` is the learning agent: it emits ``a_A``, the current joint
  policy ``pi_hb`` answers ``a_B`` inside the env, reward ``r^A = -log(1 - D(o_A, a_A, 0))`` (paper eq. 17).
* :class:`JointAgentVecEnv` -- the joint policy ``pi_hb`` is the learning agent: it observes ``<o_A, a_A, eps>``
  with ``a_A`` drawn from the current ``pi_a`` inside the env (or replayed from the logs) and ``eps ~ N(0, I)`` the
  exogenous noise of the hidden confounder (see :mod:`sb3_demer.policies`), emits ``a_B``, reward
  ``r^HB = -log(1 - D(o_A, a_A, a_B))`` (paper eq. 16).

Collaborators (the other agent's sampler, the reward) arrive through the constructor.  A trajectory starts from
the first observation of a randomly drawn logged episode (or, with ``start_obs``, from a random logged step of it)
and lasts as long as what is left of that episode (with a transition that knows where episodes end,
``transition.terminal``, until that rule says so, *terminated*, or else the longest logged length); at its end the env reports ``terminal_observation`` and
``TimeLimit.truncated = True`` so that SB3 bootstraps the value (SB3 issue #633; with ``terminal_at_end`` the end is
a true terminal state instead, not bootstrapped), then starts a new trajectory in that slot.  :meth:`SimulatedVecEnv.get_state` / ``set_state`` carry the
trajectory and random-generator state for checkpoints.

**Hidden memory**: with ``memory_dim > 0`` (DEMER's ``hidden_memory``) the joint policy's observation is
``<o_A, a_A, m, eps>``, ``m`` the memory the hidden action ``a_H`` of the trajectory's previous step left (zero at
its first): the env asks ``next_memory`` (the current ``pi_h``) for each step's next memory and carries it per slot (the
terminal observation of an ending trajectory carries its own, the new trajectory in that slot starts from zero).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from wrappers.common import (
    Sampler,
    SimReward,
    Transition,
    WorldSpec,
    box,
    check_terminal_output,
    check_transition_output,
    is_discrete,
    terminal_of,
    to_features,
    unbounded_box,
    with_absorbing_rows,
)


def platform_action_space(spec: WorldSpec, margin: float = 0.0) -> spaces.Space:
    """``pi_a``'s action space: the logged range of ``a_A`` in normalised units, widened by ``margin`` times its
    width on each side (a discrete ``a_A``: its own space, every category)."""
    if spec.act_a_norm.space is not None:
        if margin:
            raise ValueError(f"act_a_margin: a discrete a_A ({spec.act_a_norm.space}) has no range to widen, found "
                             f"{margin}")
        return spec.act_a_norm.space
    low, high = spec.act_a_norm.normalize(spec.act_a_low), spec.act_a_norm.normalize(spec.act_a_high)
    width = high - low
    return box(low - margin * width, high + margin * width)


def response_action_space(spec: WorldSpec) -> spaces.Space:
    """``pi_hb``'s action space: the (possibly widened) logged range of ``a_B`` in normalised units (a discrete
    ``a_B``: its own space, so that SB3 gives ``pi_b`` a categorical or Bernoulli head)."""
    if spec.act_b_norm.space is not None:
        return spec.act_b_norm.space
    return box(spec.act_b_norm.normalize(spec.act_b_low), spec.act_b_norm.normalize(spec.act_b_high))


def joint_observation_space(spec: WorldSpec, hidden_dim: int, memory_dim: int = 0) -> spaces.Box:
    """``pi_hb``'s observation ``<o_A, a_A, eps>`` (with a hidden memory ``<o_A, a_A, m, eps>``; a discrete ``a_A``
    one-hot)."""
    return unbounded_box(spec.obs_dim + spec.act_a_norm.width + memory_dim + hidden_dim)


def as_features(space: spaces.Space, actions: np.ndarray) -> np.ndarray:
    """A learning agent's batched actions as the normalised features the others read: a ``Box`` action clipped to
    the box (as SB3 does before ``env.step``), a discrete one one-hot."""
    if is_discrete(space):
        return to_features(space, actions)
    return np.clip(np.asarray(actions, np.float32).reshape(-1, space.shape[0]), space.low, space.high)


class SimulatedVecEnv(VecEnv):
    """Shared trajectory machinery of the agent envs; subclasses say who acts and which reward applies.

    :param spec: statistics of the logged data (start states, lengths, normalisers, action ranges)
    :param transition: the predefined transition ``transition(obs, act_a, act_b) -> next_obs`` (raw units)
    :param n_envs: number of simulated trajectories ``N``
    :param observation_space: the learning agent's observation space
    :param action_space: the learning agent's action space
    :param hidden_dim: dimension of the hidden confounder's exogenous noise (0: no confounder, as in MAIL)
    :param seed: seed of the env's own random generators
    :param start_obs: the logged observations ``(n_episodes, T, obs_dim)`` (raw units, episodes as in the spec):
        a trajectory then starts at a uniformly drawn step of a random logged episode and lasts for the rest of it
        (``None``: every trajectory starts at an episode's first observation)
    :param terminal_at_end: a trajectory's end is a terminal state (``done`` without ``TimeLimit.truncated``, so
        SB3 does not bootstrap the value there), for logs whose episodes really end at their last step
    :param memory_dim: dimension of the hidden memory ``m`` (0: none)
    :param next_memory: with a memory, ``pi_h``'s batched map from joint observations ``<o_A, a_A, m, eps>`` to the
        next step's memory rows (``ConfounderPolicy.next_memory``)
    :param absorbing: with a transition's ``terminal`` rule, ``(reward of one absorbing step () -> float, gamma)``:
        a trajectory that ends ``k`` steps before its cap is padded with ``k`` absorbing steps, recorded for the
        discriminator (:meth:`generated_samples`), and its last reward gets their discounted reward
        ``r_abs * gamma (1 - gamma^k) / (1 - gamma)`` (DAC's absorbing states; ``None``: none)
    """

    #: ``"a"`` or ``"hb"``: which discriminator task this env's samples and rewards belong to
    role: str = ""

    def __init__(
        self,
        spec: WorldSpec,
        transition: Transition,
        n_envs: int,
        observation_space: spaces.Box,
        action_space: spaces.Space,
        hidden_dim: int = 0,
        seed: int | None = None,
        start_obs: np.ndarray | None = None,
        terminal_at_end: bool = False,
        memory_dim: int = 0,
        next_memory: Callable[[np.ndarray], np.ndarray] | None = None,
        absorbing: tuple[Callable[[], float], float] | None = None,
    ) -> None:
        if n_envs < 1:
            raise ValueError(f"n_envs: expected >= 1, found {n_envs}")
        if not callable(transition):
            raise TypeError(f"transition: expected a callable (obs, act_a, act_b) -> next_obs, found {transition!r}")
        self.render_mode = None
        super().__init__(n_envs, observation_space, action_space)
        self.data_spec = spec
        self.transition = transition
        self.terminal = terminal_of(transition)
        self.hidden_dim = hidden_dim
        if start_obs is not None:
            expected = (spec.init_obs.shape[0], int(spec.lengths.max()), spec.obs_dim)
            if np.shape(start_obs) != expected:
                raise ValueError(f"start_obs: expected shape {expected} (episodes, steps, obs_dim), found "
                                 f"{np.shape(start_obs)}")
            start_obs = np.asarray(start_obs, np.float32)
        self.start_obs, self.terminal_at_end = start_obs, bool(terminal_at_end)
        if memory_dim and (hidden_dim == 0 or next_memory is None):
            raise ValueError(f"memory_dim: a hidden memory needs a hidden confounder and pi_h's next_memory=, found "
                             f"hidden_dim {hidden_dim} and next_memory={next_memory!r}")
        self.memory_dim, self.next_memory = int(memory_dim), next_memory
        if absorbing is not None and self.terminal is None:
            raise ValueError("absorbing: absorbing states pad the trajectories a terminal rule ends; this transition "
                             "has none (transition.terminal)")
        self.absorbing = absorbing
        self._n_absorbing = 0  # absorbing steps recorded since clear_samples
        self._memory = np.zeros((n_envs, self.memory_dim), np.float32)  # what each slot's previous step left
        self._next_memory = self._memory
        self._actions: np.ndarray | None = None
        self._obs_raw = np.zeros((n_envs, spec.obs_dim), np.float32)
        self._t = np.zeros(n_envs, np.int64)
        self._length = np.ones(n_envs, np.int64)
        self._episode = np.zeros(n_envs, np.int64)
        self._offset = np.zeros(n_envs, np.int64)  # logged step each trajectory started from
        self._slots = np.arange(n_envs)
        self._samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.record_samples = True
        self.seed(seed)

    # ------------------------------------------------------------------ subclass hooks
    def _agent_obs(self, obs_raw: np.ndarray, episode: np.ndarray, step: np.ndarray, slots: np.ndarray,
                   memory: np.ndarray) -> np.ndarray:
        """Normalised agent observations for raw states ``(m, obs_dim)``; may draw the other agent's action.

        :param episode: index of the logged episode each row started from ``(m,)``
        :param step: the step of that logged episode each row stands at ``(m,)`` (its start step + time)
        :param slots: the trajectory slot of each row ``(m,)``
        :param memory: each row's hidden memory ``(m, memory_dim)`` (width 0 without one)
        """
        raise NotImplementedError

    def _prepare_actions(self, actions: np.ndarray) -> np.ndarray:
        """The learning agent's actions as :meth:`_joint_actions` takes them (:func:`as_features`)."""
        return as_features(self.action_space, actions)

    def _joint_actions(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(act_a_n, act_b_n)`` of the current step given the learning agent's (clipped, or one-hot) ``actions``; with a hidden
        memory it also sets ``self._next_memory``, the memory rows this step's hidden actions leave
        ``(n_envs, memory_dim)``."""
        raise NotImplementedError

    def _reward(self, obs_n: np.ndarray, act_a_n: np.ndarray, act_b_n: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _trajectories_started(self, slots: np.ndarray | None) -> None:
        """Trajectory slots ``slots`` (``None``: all) start anew from the next step on (a hook for simulators whose
        response carries a state per trajectory)."""

    def _halted(self) -> np.ndarray | None:
        """Trajectories that end at this step before their time limit (``(n_envs,)`` bool, after ``_reward``):
        they end *terminated* (SB3 does not bootstrap them) and ``info["halted"]`` is set; ``None``: none."""
        return None

    # ------------------------------------------------------------------ VecEnv API
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Re-seed the env's numpy and torch generators (start states, hidden noise, the other agent's samples)."""
        self._rng = np.random.default_rng(seed)
        self._torch_rng = th.Generator()
        self._torch_rng.manual_seed(int(self._rng.integers(2**62)))
        return [seed] * self.num_envs

    def _sample_starts(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``n`` random logged episodes: the start observations, the steps left, the episodes and start steps."""
        idx = self._rng.integers(0, self.data_spec.init_obs.shape[0], size=n)
        lengths = self.data_spec.lengths[idx]
        offset = np.zeros(n, np.int64)
        if self.start_obs is not None:  # a logged step of the episode
            offset = np.minimum((self._rng.random(n) * lengths).astype(np.int64), lengths - 1)
        if self.terminal is not None:  # the rule ends a trajectory; the longest logged episode caps it
            lengths = np.full(n, int(self.data_spec.lengths.max()), np.int64)
        start = self.data_spec.init_obs[idx].astype(np.float32) if self.start_obs is None else self.start_obs[idx, offset]
        return start, lengths - offset, idx, offset

    def reset(self) -> np.ndarray:
        if self._seeds[0] is not None:
            self.seed(self._seeds[0])
            self._reset_seeds()
        self._obs_raw, self._length, self._episode, self._offset = self._sample_starts(self.num_envs)
        self._t[:] = 0
        self._memory = np.zeros((self.num_envs, self.memory_dim), np.float32)
        self._trajectories_started(None)
        return self._agent_obs(self._obs_raw, self._episode, self._offset + self._t, self._slots, self._memory)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_async must be called before step_wait"
        actions = self._prepare_actions(self._actions)
        obs_n = self.data_spec.obs_norm.normalize(self._obs_raw)
        act_a_n, act_b_n = self._joint_actions(actions)
        rewards = self._reward(obs_n, act_a_n, act_b_n).astype(np.float32)
        if self.record_samples:
            self._samples.append((obs_n, act_a_n, act_b_n))

        s = self.data_spec
        raw_a, raw_b = s.act_a_norm.denormalize(act_a_n), s.act_b_norm.denormalize(act_b_n)
        next_raw = check_transition_output(self.transition(self._obs_raw.copy(), raw_a, raw_b), self.num_envs,
                                           s.obs_dim)
        ended = None if self.terminal is None else check_terminal_output(
            self.terminal(self._obs_raw.copy(), raw_a.copy(), raw_b.copy()), self.num_envs)
        self._t += 1
        self._memory = self._next_memory
        halted = self._halted()
        timed_out = self._t >= self._length
        dones = timed_out | (False if halted is None else halted) | (False if ended is None else ended)
        if self.absorbing is not None and ended is not None and ended.any():
            pad = (self._length - self._t)[ended]  # the steps to the cap this trajectory will not live
            r_abs, gamma = float(self.absorbing[0]()), float(self.absorbing[1])
            rewards[ended] += (r_abs * gamma * (1.0 - gamma**pad) / (1.0 - gamma)).astype(np.float32)
            if self.record_samples:
                self._n_absorbing += int(pad.sum())
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            # One batched call of the other agent's policy for both the terminal observations (SB3 bootstraps the
            # value on them) and the new trajectories' first observations.
            done_idx = np.flatnonzero(dones)
            term_episode, term_step = self._episode[done_idx], self._offset[done_idx] + self._t[done_idx]
            start_raw, start_len, start_episode, start_offset = self._sample_starts(done_idx.size)
            new_raw = next_raw.copy()
            new_raw[done_idx] = start_raw
            self._length[done_idx] = start_len
            self._episode[done_idx] = start_episode
            self._offset[done_idx] = start_offset
            self._t[done_idx] = 0
            term_memory = self._memory[done_idx]
            self._memory = self._memory.copy()
            self._memory[done_idx] = 0.0  # a new trajectory's memory starts from zero
            self._trajectories_started(done_idx)
            both = self._agent_obs(np.concatenate([next_raw[done_idx], new_raw]),
                                   np.concatenate([term_episode, self._episode]),
                                   np.concatenate([term_step, self._offset + self._t]),
                                   np.concatenate([done_idx, self._slots]),
                                   np.concatenate([term_memory, self._memory]))
            terminal, new_obs = both[: done_idx.size], both[done_idx.size :]
            for j, i in enumerate(done_idx):
                infos[i]["terminal_observation"] = terminal[j]
                if halted is not None and halted[i]:
                    infos[i]["halted"] = True
                elif not (self.terminal_at_end or (ended is not None and ended[i])):
                    infos[i]["TimeLimit.truncated"] = True
        else:
            new_raw = next_raw
            new_obs = self._agent_obs(new_raw, self._episode, self._offset + self._t, self._slots, self._memory)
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

    # ------------------------------------------------------------------ checkpoint state
    def get_state(self) -> dict[str, Any]:
        """The trajectories in flight and the random generators: ``np.ndarray``, ``torch.Tensor`` and JSON values."""
        return {"obs_raw": self._obs_raw.copy(), "t": self._t.copy(), "length": self._length.copy(),
                "episode": self._episode.copy(), "offset": self._offset.copy(), "rng": self._rng.bit_generator.state,
                "torch_rng": self._torch_rng.get_state(), "memory": self._memory.copy()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue exactly where :meth:`get_state` was taken (same spec and ``n_envs``)."""
        if np.shape(state["t"]) != (self.num_envs,):
            raise ValueError(f"state: expected {self.num_envs} trajectories, found {np.shape(state['t'])[0]}")
        self._obs_raw = np.array(state["obs_raw"], np.float32)
        self._t, self._length, self._episode = (np.array(state[k], np.int64) for k in ("t", "length", "episode"))
        self._offset = np.array(state.get("offset", np.zeros(self.num_envs)), np.int64)  # older checkpoints: none
        self._memory = np.array(state.get("memory", np.zeros((self.num_envs, self.memory_dim))), np.float32)
        self._rng.bit_generator.state = state["rng"]
        self._torch_rng.set_state(state["torch_rng"])

    # ------------------------------------------------------------------ generated samples for the discriminator
    def clear_samples(self) -> None:
        """Forget the recorded generated samples (the trainer calls it before every rollout)."""
        self._samples = []
        self._n_absorbing = 0

    def generated_samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Normalised ``(obs, act_a, act_b)`` of every step since :meth:`clear_samples`, each ``(n, dim)``, then the
        absorbing steps recorded (zero rows) and every row's absorbing flag ``(n,)``."""
        if not self._samples:
            raise RuntimeError("no generated samples recorded: step the env first")
        steps = tuple(np.concatenate(part) for part in zip(*self._samples, strict=True))
        return with_absorbing_rows(steps, self._n_absorbing)  # type: ignore[return-value]


class PolicyAgentVecEnv(SimulatedVecEnv):
    """The policy agent ``pi_a``'s world: it emits ``a_A``; the joint policy ``pi_hb`` answers inside.

    Observation: normalised ``o_A`` ``(obs_dim,)``.  Action: normalised ``a_A`` within the logged range (widened by
    ``act_a_margin`` times its width on each side).
    Reward: ``r^A = reward_fn(o_A, a_A, None)``, the discriminator's ``-log(1 - D(o_A, a_A, 0))``.

    :param respond: ``pi_hb``'s batched sampler ``(<o_A, a_A, eps>_n, generator) -> a_B_n``
    :param reward_fn: the discriminator's reward
    :param act_a_margin: widening of the action box (see :func:`platform_action_space`)
    :param options: ``start_obs``, ``terminal_at_end``, ``memory_dim``, ``next_memory`` (see :class:`SimulatedVecEnv`)
    """

    role = "a"

    def __init__(self, spec: WorldSpec, transition: Transition, n_envs: int, respond: Sampler, reward_fn: SimReward,
                 hidden_dim: int = 0, seed: int | None = None, act_a_margin: float = 0.0, **options: Any) -> None:
        super().__init__(spec, transition, n_envs, unbounded_box(spec.obs_dim),
                         platform_action_space(spec, act_a_margin), hidden_dim, seed, **options)
        self.respond, self.reward_fn = respond, reward_fn

    def _agent_obs(self, obs_raw: np.ndarray, episode: np.ndarray, step: np.ndarray, slots: np.ndarray,
                   memory: np.ndarray) -> np.ndarray:
        return self.data_spec.obs_norm.normalize(obs_raw)

    def _joint_actions(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs_n = self.data_spec.obs_norm.normalize(self._obs_raw)
        eps = self._rng.standard_normal((self.num_envs, self.hidden_dim)).astype(np.float32)
        joint_obs = np.concatenate([obs_n, actions, self._memory, eps], axis=1)
        act_b = self.respond(joint_obs, self._torch_rng)
        if self.memory_dim:
            assert self.next_memory is not None
            self._next_memory = np.asarray(self.next_memory(joint_obs), np.float32)
        return actions, act_b

    def _reward(self, obs_n: np.ndarray, act_a_n: np.ndarray, act_b_n: np.ndarray) -> np.ndarray:
        return self.reward_fn(obs_n, act_a_n, None)


class JointAgentVecEnv(SimulatedVecEnv):
    """The joint policy ``pi_hb``'s world: it observes ``<o_A, a_A, eps>`` and emits ``a_B``.

    ``a_A`` comes from ``platform`` (the current ``pi_a``) or, with ``replay_act_a``, is replayed from the logged
    episode (and step) the trajectory started from (GAIL's static platform; the terminal observation, used only for
    SB3's value bootstrap, repeats the episode's last logged action).  With both, the first ``replay_fraction`` of
    the trajectory slots replay the logged programs and the others follow ``pi_a``: the response agent keeps
    training on the programs the logs hold however narrow ``pi_a`` becomes.
    Reward: ``r^HB = reward_fn(o_A, a_A, a_B)``, the discriminator's ``-log(1 - D(o_A, a_A, a_B))``.

    :param reward_fn: the discriminator's reward
    :param platform: ``pi_a``'s batched sampler ``(o_A_n, generator) -> a_A_n``
    :param replay_act_a: normalised logged ``a_A`` ``(n_episodes, T, act_a_width)``, episodes as in the spec
    :param replay_fraction: with both ``platform`` and ``replay_act_a``: the share of slots that replay, in
        ``(0, 1]`` (``None`` with only one source)
    :param options: ``start_obs``, ``terminal_at_end``, ``memory_dim``, ``next_memory`` (see :class:`SimulatedVecEnv`)
    """

    role = "hb"

    def __init__(self, spec: WorldSpec, transition: Transition, n_envs: int, reward_fn: SimReward,
                 hidden_dim: int = 0, platform: Sampler | None = None, replay_act_a: np.ndarray | None = None,
                 seed: int | None = None, replay_fraction: float | None = None, **options: Any) -> None:
        if platform is None and replay_act_a is None:
            raise ValueError("platform, replay_act_a: expected a source of platform actions, found neither")
        if platform is not None and replay_act_a is not None:
            if replay_fraction is None or not 0.0 < replay_fraction <= 1.0:
                raise ValueError("replay_fraction: expected a share in (0, 1] of the slots that replay the logged "
                                 f"programs when both platform and replay_act_a are given, found {replay_fraction!r}")
        elif replay_fraction is not None:
            raise ValueError(f"replay_fraction: needs both platform and replay_act_a, found {replay_fraction!r} with "
                             f"only {'platform' if platform is not None else 'replay_act_a'}")
        super().__init__(spec, transition, n_envs,
                         joint_observation_space(spec, hidden_dim, options.get("memory_dim", 0)),
                         response_action_space(spec), hidden_dim, seed, **options)
        if replay_act_a is not None:
            expected = (spec.init_obs.shape[0], int(spec.lengths.max()), spec.act_a_norm.width)
            if np.shape(replay_act_a) != expected:
                raise ValueError(f"replay_act_a: expected shape {expected}, found {np.shape(replay_act_a)}")
            replay_act_a = np.asarray(replay_act_a, np.float32)
        self.platform, self.replay_act_a, self.reward_fn = platform, replay_act_a, reward_fn
        n_replay = 0 if replay_act_a is None else n_envs if platform is None else int(round(replay_fraction * n_envs))
        #: the slots whose platform actions are replayed from the logs
        self.replay_slots = np.arange(n_envs) < n_replay
        self._act_a_n = np.zeros((n_envs, spec.act_a_norm.width), np.float32)
        self._joint_obs = np.zeros((n_envs, self.observation_space.shape[0]), np.float32)

    def _agent_obs(self, obs_raw: np.ndarray, episode: np.ndarray, step: np.ndarray, slots: np.ndarray,
                   memory: np.ndarray) -> np.ndarray:
        obs_n = self.data_spec.obs_norm.normalize(obs_raw)
        if self.platform is not None:
            act_a = self.platform(obs_n, self._torch_rng)
        else:
            act_a = np.zeros((obs_raw.shape[0], self.data_spec.act_a_norm.width), np.float32)
        replay = self.replay_slots[slots]
        if replay.any():
            assert self.replay_act_a is not None
            ep = episode[replay]
            act_a[replay] = self.replay_act_a[ep, np.minimum(step[replay], self.data_spec.lengths[ep] - 1)]
        eps = self._rng.standard_normal((obs_raw.shape[0], self.hidden_dim)).astype(np.float32)
        out = np.concatenate([obs_n, act_a, memory, eps], axis=1)
        # The last num_envs rows are the observations the trajectories continue from.
        self._act_a_n, self._joint_obs = act_a[-self.num_envs :], out[-self.num_envs :]
        return out

    def _joint_actions(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.memory_dim:
            assert self.next_memory is not None
            self._next_memory = np.asarray(self.next_memory(self._joint_obs), np.float32)
        return self._act_a_n, actions

    def _reward(self, obs_n: np.ndarray, act_a_n: np.ndarray, act_b_n: np.ndarray) -> np.ndarray:
        return self.reward_fn(obs_n, act_a_n, act_b_n)

    def get_state(self) -> dict[str, Any]:
        return {**super().get_state(), "act_a_n": self._act_a_n.copy(), "joint_obs": self._joint_obs.copy()}

    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        self._act_a_n = np.array(state["act_a_n"], np.float32)
        if "joint_obs" in state:  # older checkpoints: none (no memory)
            self._joint_obs = np.array(state["joint_obs"], np.float32)
