"""The rebuilt world as a ``gymnasium.Env``: a new platform policy acts, the learned response model answers."""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

from wrappers.common import (
    ExtrapolationWarning,
    PlatformReward,
    Transition,
    box,
    check_categories_of,
    check_reward_output,
    check_terminal_output,
    check_transition_output,
    is_discrete,
    terminal_of,
)
from wrappers.simulated import SimulatedVecEnv

_CLIP_MESSAGE = ("action: {} is outside the logged action box [{}, {}] and is clipped to it (every step's info says "
                 "action_clipped; this warning is shown once per env)")


def platform_space(spec: Any) -> spaces.Space:
    """The platform's action space in raw units: the logged box of ``a_A``, or its discrete space (raw categories
    are the agent's actions)."""
    return spec.act_a_space if spec.act_a_space is not None else box(spec.act_a_low, spec.act_a_high)


def own_memory(model: Any) -> Any:
    """The response an env predicts with: for a world with a hidden memory a view with a memory of its own
    (:meth:`~sb3_demer.world.ReconstructedWorld.memory_view`), else ``model`` itself."""
    if getattr(model, "hidden_memory", False):
        return getattr(model, "world", model).memory_view()
    return model


class ReconstructedEnv(gym.Env):
    """A reconstruction hosting a new platform policy (raw units in and out).

    Each episode starts from the first observation of a randomly drawn logged episode and lasts as long as that
    episode (the end is a time limit: ``truncated=True``; with a transition that knows where episodes end,
    ``transition.terminal``, until that rule says so, ``terminated=True``, or else the longest logged length).  A step: the platform acts ``a_A`` (clipped to the
    logged range; ``info["action_clipped"]`` says so, and the first time an ``ExtrapolationWarning``; a discrete
    ``a_A`` acts in its ``Discrete`` / ``MultiDiscrete`` / ``MultiBinary`` space, never clipped), the learned
    joint policy responds ``a_B``, ``reward_fn(obs, a_A, a_B)`` scores it and the transition gives the next
    observation.  ``info`` holds ``act_b``.

    .. code-block:: python

        env = model.make_env(reward_fn=my_platform_reward)
        PPO("MlpPolicy", env).learn(100_000)

    :param model: a rebuilt world (anything with ``spec`` and ``predict_action_b``: a reconstruction, its ``world``)
    :param transition: ``transition(obs, act_a, act_b) -> next_obs``, batched
    :param reward_fn: ``reward_fn(obs, act_a, act_b) -> (n,)``, batched
    :param deterministic_response: use the mean response instead of a sample
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, model: Any, transition: Transition, reward_fn: PlatformReward,
                 deterministic_response: bool = False) -> None:
        if not callable(reward_fn):
            raise TypeError(f"reward_fn: expected a callable (obs, act_a, act_b) -> reward, found {reward_fn!r}")
        self.model = own_memory(model)
        self.spec_data = model.spec
        self.transition = transition
        self.reward_fn = reward_fn
        self.deterministic_response = deterministic_response
        s = self.spec_data
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(s.obs_dim,), dtype=np.float32)
        self.action_space: spaces.Space = platform_space(s)
        self._generator = th.Generator()
        self._obs = np.zeros(s.obs_dim, np.float32)
        self._t = 0
        self._length = 1
        self._warned_clip = False
        self._terminal = terminal_of(transition)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._generator.manual_seed(int(self.np_random.integers(2**62)))
        start = getattr(self.model, "start_episodes", None)  # a response with a state per trajectory: a new one
        if start is not None:
            start(None)
        i = int(self.np_random.integers(self.spec_data.init_obs.shape[0]))
        self._obs = self.spec_data.init_obs[i].astype(np.float32)
        self._length = int(self.spec_data.lengths[i] if self._terminal is None else self.spec_data.lengths.max())
        self._t = 0
        return self._obs.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if is_discrete(self.action_space):
            raw = act_a = check_categories_of(self.action_space, action, 1)
        else:
            raw = np.asarray(action, np.float32).reshape(1, -1)
            act_a = np.clip(raw, self.action_space.low, self.action_space.high)
        clipped = bool((act_a != raw).any())
        if clipped and not self._warned_clip:
            self._warned_clip = True
            warnings.warn(_CLIP_MESSAGE.format(raw[0].tolist(), self.action_space.low.tolist(),
                                               self.action_space.high.tolist()), ExtrapolationWarning, stacklevel=2)
        obs = self._obs[None]
        act_b = self.model.predict_action_b(obs, act_a, deterministic=self.deterministic_response,
                                            generator=self._generator)
        reward = check_reward_output(self.reward_fn(obs.copy(), act_a.copy(), act_b.copy()), 1)
        self._obs = check_transition_output(self.transition(obs.copy(), act_a, act_b), 1, obs.shape[1])[0]
        terminated = self._terminal is not None and bool(check_terminal_output(
            self._terminal(obs.copy(), act_a.copy(), act_b.copy()), 1)[0])
        self._t += 1
        truncated = not terminated and self._t >= self._length
        return (self._obs.copy(), float(reward[0]), terminated, truncated,
                {"act_b": act_b[0], "action_clipped": clipped})


class ReconstructedVecEnv(SimulatedVecEnv):
    """The rebuilt world for ``n_envs`` platform trajectories at once, as an SB3 ``VecEnv`` (raw units).

    The batched twin of :class:`ReconstructedEnv`: one call of the learned response model, of ``reward_fn`` and
    of the transition per step for all trajectories, the same start states, lengths and truncation
    (``terminal_observation``, ``TimeLimit.truncated``) as the training simulators.

    .. code-block:: python

        venv = model.make_vec_env(n_envs=256, reward_fn=my_platform_reward, seed=0)
        PPO("MlpPolicy", venv).learn(1_000_000)

    **Pessimism** (offline model-based RL's answer to a policy exploiting the world's errors): with an
    ``uncertainty`` score ``u(obs, act_a) -> (n,)`` (:mod:`sb3_demer.uncertainty`), the reward is
    ``reward_fn(...) - penalty_coef * u`` (MOPO) and, with ``halt_threshold``, a trajectory whose ``u`` exceeds it
    ends there, *terminated* (no value bootstrap), after receiving ``-halt_penalty`` on top (MOReL).  Every step's
    ``info`` holds ``uncertainty`` and ``penalty``, a halted one ``halted=True``;
    :func:`~sb3_demer.platform.train_platform_policy` logs them to TensorBoard (``penalty/``).

    :param model: a trained reconstruction (or an :class:`~sb3_demer.ensemble.Ensemble`, or any object with ``spec``
        and ``predict_action_b``)
    :param transition: ``transition(obs, act_a, act_b) -> next_obs``, batched
    :param reward_fn: ``reward_fn(obs, act_a, act_b) -> (n,)``, batched
    :param n_envs: number of trajectories
    :param deterministic_response: use the mean response instead of a sample
    :param seed: seed of start states and response sampling
    :param uncertainty: the score ``(obs, act_a) -> (n,)`` in raw units (``None``: no penalty, no halting)
    :param penalty_coef: ``lambda``, the weight of the uncertainty subtracted from every reward
    :param halt_threshold: end a trajectory where ``u`` exceeds it (``None``: never)
    :param halt_penalty: extra reward subtracted at a halting step
    """

    role = "platform"

    def __init__(self, model: Any, transition: Transition, reward_fn: PlatformReward, n_envs: int,
                 deterministic_response: bool = False, seed: int | None = None,
                 uncertainty: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None, penalty_coef: float = 0.0,
                 halt_threshold: float | None = None, halt_penalty: float = 0.0) -> None:
        if not callable(reward_fn):
            raise TypeError(f"reward_fn: expected a callable (obs, act_a, act_b) -> reward, found {reward_fn!r}")
        if uncertainty is not None and not callable(uncertainty):
            raise TypeError(f"uncertainty: expected a callable (obs, act_a) -> (n,), found {uncertainty!r}")
        for name, value in (("penalty_coef", penalty_coef), ("halt_penalty", halt_penalty)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, found {value}")
        if halt_threshold is not None and not np.isfinite(halt_threshold):
            raise ValueError(f"halt_threshold: expected a finite value or None, found {halt_threshold}")
        if uncertainty is None and (penalty_coef > 0 or halt_threshold is not None):
            raise ValueError("uncertainty: penalty_coef > 0 or a halt_threshold needs an uncertainty score, found None")
        s = model.spec
        super().__init__(s, transition, n_envs, spaces.Box(-np.inf, np.inf, shape=(s.obs_dim,), dtype=np.float32),
                         platform_space(s), seed=seed)
        self.model, self.platform_reward = own_memory(model), reward_fn
        self.deterministic_response = deterministic_response
        self.record_samples = False
        self.uncertainty, self.penalty_coef = uncertainty, float(penalty_coef)
        self.halt_threshold, self.halt_penalty = halt_threshold, float(halt_penalty)
        self._u = np.zeros(n_envs)
        self._halt: np.ndarray | None = None
        self._warned_clip = False

    def _agent_obs(self, obs_raw: np.ndarray, episode: np.ndarray, step: np.ndarray, slots: np.ndarray,
                   memory: np.ndarray) -> np.ndarray:
        return obs_raw.astype(np.float32)

    def _trajectories_started(self, slots: np.ndarray | None) -> None:
        start = getattr(self.model, "start_episodes", None)  # a response with a state per trajectory (row)
        if start is not None:
            start(slots)

    def _prepare_actions(self, actions: np.ndarray) -> np.ndarray:
        if is_discrete(self.action_space):  # raw categories, checked
            return check_categories_of(self.action_space, actions, self.num_envs)
        return super()._prepare_actions(actions)

    def _joint_actions(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        act_b = self.model.predict_action_b(self._obs_raw, actions, deterministic=self.deterministic_response,
                                            generator=self._torch_rng)
        if self.uncertainty is not None:
            self._u = check_reward_output(self.uncertainty(self._obs_raw.copy(), actions.copy()), self.num_envs,
                                          name="uncertainty")
        s = self.data_spec
        return s.act_a_norm.normalize(actions), s.act_b_norm.normalize(act_b)

    def _reward(self, obs_n: np.ndarray, act_a_n: np.ndarray, act_b_n: np.ndarray) -> np.ndarray:
        s = self.data_spec
        reward = check_reward_output(self.platform_reward(self._obs_raw.copy(), s.act_a_norm.denormalize(act_a_n),
                                                          s.act_b_norm.denormalize(act_b_n)), self.num_envs)
        if self.uncertainty is None:
            return reward
        reward = reward - self.penalty_coef * self._u
        if self.halt_threshold is not None:
            self._halt = self._u > self.halt_threshold
            reward = reward - self.halt_penalty * self._halt
        return reward

    def _halted(self) -> np.ndarray | None:
        return self._halt

    def step_wait(self) -> Any:
        assert self._actions is not None, "step_async must be called before step_wait"
        if is_discrete(self.action_space):
            clipped = np.zeros(self.num_envs, bool)
        else:
            low, high = self.action_space.low, self.action_space.high
            clipped = ((self._actions < low) | (self._actions > high)).any(axis=1)
        if clipped.any() and not self._warned_clip:
            self._warned_clip = True
            first = self._actions[int(np.flatnonzero(clipped)[0])]
            warnings.warn(_CLIP_MESSAGE.format(first.tolist(), low.tolist(), high.tolist()), ExtrapolationWarning,
                          stacklevel=2)
        obs, rewards, dones, infos = super().step_wait()
        for i, info in enumerate(infos):
            info["action_clipped"] = bool(clipped[i])
        if self.uncertainty is not None:
            for i, info in enumerate(infos):
                info["uncertainty"] = float(self._u[i])
                info["penalty"] = float(self.penalty_coef * self._u[i])
        return obs, rewards, dones, infos


def penalised_vec_env(model: Any, transition: Transition, reward_fn: PlatformReward, n_envs: int,
                      deterministic_response: bool = False, seed: int | None = None, penalty: Any = None,
                      penalty_coef: float = 1.0, halt_threshold: float | None = None,
                      halt_penalty: float = 0.0) -> ReconstructedVecEnv:
    """``model.make_vec_env``: a :class:`ReconstructedVecEnv` whose ``penalty`` is resolved by
    :func:`~sb3_demer.uncertainty.resolve_uncertainty` (no penalty: ``penalty_coef`` is ignored)."""
    from sb3_demer.uncertainty import resolve_uncertainty

    uncertainty = resolve_uncertainty(model, penalty, transition)
    return ReconstructedVecEnv(model, transition, reward_fn, n_envs, deterministic_response, seed, uncertainty,
                               penalty_coef if uncertainty is not None else 0.0, halt_threshold, halt_penalty)
