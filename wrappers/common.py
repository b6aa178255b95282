"""Types and checks shared by the simulators and by ``sb3_demer``; this package depends on no part of ``sb3_demer``.

``sb3_demer`` imports from here (never the other way), so the rebuilt worlds' central types live in one place:

* :data:`Transition` -- the user's predefined transition ``transition(obs, act_a, act_b) -> next_obs``; a
  transition object may also know where an episode ends (a user who leaves), its ``terminal(obs, act_a, act_b) ->
  (n,) bool`` (:func:`terminal_of`);
* :data:`SimReward` -- the reward of an agent's simulator (the discriminator's, in normalised units);
* :data:`PlatformReward` -- the user's platform reward ``reward_fn(obs, act_a, act_b) -> (n,)``;
* :class:`WorldSpec` -- what a simulator needs to know of the logged data (``sb3_demer.data.DataSpec`` is one);
* :func:`to_features` / :func:`to_actions` -- an agent's actions in a discrete space (``Discrete``,
  ``MultiDiscrete``, ``MultiBinary``) as the one-hot rows the other networks read, and back.

**Discrete fields.**  A discrete ``a_A`` or ``a_B`` is, in raw units, one integer category per column (``0 ..
n - 1``); the agent whose action it is acts in the matching Gymnasium space (so SB3 gives it a categorical or
Bernoulli distribution), and everything else (the other agent, the discriminator, the hidden confounder) reads it
one-hot: a column with ``n`` categories becomes ``n`` features.  These are the "normalised units" of a discrete field.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy

#: the discrete Gymnasium spaces a field may have
DISCRETE_SPACES = (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)

#: ``transition(obs, act_a, act_b) -> next_obs``, batched numpy arrays in raw units
#: (``(n, obs_dim)``, ``(n, act_a_dim)``, ``(n, act_b_dim)`` -> ``(n, obs_dim)``).
Transition = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: ``reward(obs_n, act_a_n, act_b_n | None) -> (n,)`` in normalised units (``None``: the platform task).
SimReward = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"], np.ndarray]
#: ``reward_fn(obs, act_a, act_b) -> (n,)``, batched, raw units: the platform's objective in a rebuilt world.
PlatformReward = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: ``sample(x_n, generator) -> actions_n``: the other agent's batched actions (normalised units).
Sampler = Callable[[np.ndarray, "th.Generator | None"], np.ndarray]


class ExtrapolationWarning(UserWarning):
    """A rebuilt world was asked about (or clipped) platform actions outside the range of the logs it was trained on
    (raised by :class:`sb3_demer.world.RangeMonitor` and the rebuilt envs; ``sb3_demer.world`` re-exports it)."""


class _Norm(Protocol):
    #: number of normalised features (``dim`` for a continuous field, the categories' total for a discrete one)
    width: int
    #: the field's Gymnasium space for a discrete field, ``None`` for a continuous one
    space: spaces.Space | None

    def normalize(self, x: np.ndarray) -> np.ndarray: ...

    def denormalize(self, x: np.ndarray) -> np.ndarray: ...


class WorldSpec(Protocol):
    """What the simulators read of the logged data: dimensions, start states, lengths, normalisers, ranges."""

    obs_dim: int
    act_a_dim: int
    act_b_dim: int
    init_obs: np.ndarray
    lengths: np.ndarray
    obs_norm: _Norm
    act_a_norm: _Norm
    act_b_norm: _Norm
    act_a_low: np.ndarray
    act_a_high: np.ndarray
    act_b_low: np.ndarray
    act_b_high: np.ndarray


def is_discrete(space: spaces.Space | None) -> bool:
    """Whether ``space`` is one of :data:`DISCRETE_SPACES`."""
    return isinstance(space, DISCRETE_SPACES)


def category_counts(space: spaces.Space) -> np.ndarray:
    """Categories per column of a discrete space: ``Discrete(n)`` -> ``[n]``, ``MultiDiscrete(nvec)`` -> ``nvec``,
    ``MultiBinary(d)`` -> ``[2] * d``."""
    if isinstance(space, spaces.Discrete):
        return np.array([int(space.n)], np.int64)
    if isinstance(space, spaces.MultiDiscrete):
        return np.asarray(space.nvec, np.int64).reshape(-1)
    if isinstance(space, spaces.MultiBinary):
        return np.full(int(np.prod(space.shape)), 2, np.int64)
    raise TypeError(f"space: expected one of {[c.__name__ for c in DISCRETE_SPACES]}, found {space}")


def to_features(space: spaces.Space, actions: Any) -> np.ndarray:
    """An agent's batched actions in a discrete ``space`` as one-hot rows ``(n, sum of categories)`` (float32)."""
    counts = category_counts(space)
    idx = np.asarray(actions).reshape(-1, counts.size).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.zeros((idx.shape[0], int(counts.sum())), np.float32)
    out[np.arange(idx.shape[0])[:, None], offsets + idx] = 1.0
    return out


def to_actions(space: spaces.Space, features: Any) -> Any:
    """One-hot (or any score) rows ``(n, sum of categories)`` as an agent's actions in a discrete ``space``: the
    largest score per column; ``(n,)`` for ``Discrete``, ``(n, d)`` otherwise (a numpy array or a torch tensor, as
    given)."""
    counts = category_counts(space)
    if isinstance(features, th.Tensor):
        parts = [blk.argmax(dim=1) for blk in th.split(features, counts.tolist(), dim=1)]
        out = th.stack(parts, dim=1)
        if isinstance(space, spaces.MultiBinary):
            out = out.float()
        return out[:, 0] if isinstance(space, spaces.Discrete) else out
    features = np.asarray(features)
    bounds = np.cumsum(counts)[:-1]
    out = np.stack([blk.argmax(axis=1) for blk in np.split(features, bounds, axis=1)], axis=1)
    return out[:, 0] if isinstance(space, spaces.Discrete) else out


def agent_actions(space: spaces.Space, features: Any) -> Any:
    """Normalised features as the actions an SB3 policy with ``action_space = space`` scores (``log_prob``): a
    ``Box``'s as they are, a discrete space's by :func:`to_actions`."""
    return to_actions(space, features) if is_discrete(space) else features


def check_categories_of(space: spaces.Space, actions: Any, n: int, name: str = "action") -> np.ndarray:
    """Discrete actions (or responses) for ``n`` rows as raw codes ``(n, dim)`` float32, refused unless every one is
    a category of ``space`` (the message names ``name``)."""
    counts = category_counts(space)
    arr = np.asarray(actions)
    if arr.size != n * counts.size:
        raise ValueError(f"{name}: expected {n} action(s) of {space}, found shape {arr.shape}")
    arr = arr.reshape(n, counts.size)
    bad = ~np.isfinite(arr.astype(np.float64)) | (arr != np.round(arr)) | (arr < 0) | (arr >= counts)
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        raise ValueError(f"{name}: expected categories of {space} (0 .. n - 1 per column), found {arr[i].tolist()}")
    return arr.astype(np.float32)


def with_absorbing_rows(real: tuple[np.ndarray, ...], n_absorbing: int) -> tuple[np.ndarray, ...]:
    """Samples ``(obs, act_a, act_b)`` followed by ``n_absorbing`` absorbing rows (zero features), and the flag of
    every row (1 for the absorbing ones) as a fourth array."""
    rows = [np.concatenate([np.asarray(x, np.float32), np.zeros((n_absorbing, x.shape[1]), np.float32)])
            for x in real[:3]]
    flags = np.concatenate([np.zeros(real[0].shape[0], np.float32), np.ones(n_absorbing, np.float32)])
    return (*rows, flags)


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


def terminal_of(transition: Any) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None:
    """The transition's known end of an episode, ``transition.terminal(obs, act_a, act_b) -> (n,) bool`` in raw units
    (``None``: episodes end at their time limit only).

    A world whose episodes end by an action (a user leaves the session) states the rule with its transition, as
    the transition itself is known: the simulators then end a trajectory there (*terminated*, no value bootstrap)
    and otherwise at the longest logged episode's length (*truncated*)."""
    terminal = getattr(transition, "terminal", None)
    if terminal is not None and not callable(terminal):
        raise TypeError(f"transition.terminal: expected a callable (obs, act_a, act_b) -> (n,) bool, found {terminal!r}")
    return terminal


def check_terminal_output(ended: Any, n: int) -> np.ndarray:
    """Validate what ``transition.terminal`` returned for ``n`` rows: one boolean (or 0/1) per row."""
    arr = np.asarray(ended).reshape(-1)
    if arr.shape != (n,) or not (arr.dtype == np.bool_ or np.isin(arr, (0, 1)).all()):
        raise ValueError(f"transition.terminal: expected {n} booleans (one per row), found shape {arr.shape}, dtype "
                         f"{arr.dtype}")
    return arr.astype(bool)


def check_reward_output(reward: Any, n: int, where: str = "", name: str = "reward_fn") -> np.ndarray:
    """Validate what a user reward function returned for a batch of ``n`` rows: one finite number per row.

    :param where: appended to the error message (e.g. ``" at step 3"``)
    :param name: the function named in the error message
    :return: the rewards as float64 ``(n,)``
    """
    arr = np.asarray(reward, dtype=np.float64).reshape(-1)
    if arr.shape != (n,) or not np.isfinite(arr).all():
        what = "rewards" if name == "reward_fn" else "values"
        raise ValueError(f"{name}: expected {n} finite {what} (one per row), found shape {arr.shape} with "
                         f"{int((~np.isfinite(arr)).sum())} non-finite{where}")
    return arr


def _sample_categorical(probs: th.Tensor, generator: th.Generator | None, deterministic: bool) -> th.Tensor:
    if deterministic:
        return probs.argmax(dim=1)
    return th.multinomial(probs.cpu(), 1, generator=generator)[:, 0]


class PolicySampler:
    """Batched actions of an SB3 actor-critic policy, drawn with the caller's own torch generator.

    Sampling with an explicit generator keeps a seeded env reproducible whatever else uses torch's global RNG
    (``generator=None`` uses the global one).  An instance is a :data:`Sampler`.

    :param policy: an SB3 policy with a diagonal Gaussian action distribution (a ``Box`` ``action_space``; or a
        distribution with a ``draw(generator, deterministic)`` method, such as a Gaussian mixture) or a categorical /
        Bernoulli one (a discrete ``action_space``)
    :param action_space: a ``Box``: actions are clipped to it, as SB3 does before ``env.step``; a discrete space:
        actions are returned one-hot (:func:`to_features`), the mode where ``deterministic``
    """

    def __init__(self, policy: BasePolicy, action_space: spaces.Space) -> None:
        self.policy, self.space = policy, action_space
        if not is_discrete(action_space):
            self.low = th.as_tensor(action_space.low)
            self.high = th.as_tensor(action_space.high)

    @th.no_grad()
    def __call__(self, obs: np.ndarray, generator: th.Generator | None, deterministic: bool = False) -> np.ndarray:
        """:param obs: normalised observations ``(n, obs_dim)`` -> actions ``(n, act_dim)`` (one-hot ``(n, width)``
        for a discrete space)"""
        wrapper = self.policy.get_distribution(th.as_tensor(obs, device=self.policy.device))
        if hasattr(wrapper, "draw"):  # a distribution that draws its own samples (sb3_demer.mixture)
            return th.clamp(wrapper.draw(generator, deterministic), self.low, self.high).numpy()
        dist = wrapper.distribution
        if is_discrete(self.space):
            return to_features(self.space, self._discrete(dist, generator, deterministic).numpy())
        action = dist.mean.cpu()
        if not deterministic:
            action = action + dist.stddev.cpu() * th.randn(action.shape, generator=generator)
        return th.clamp(action, self.low, self.high).numpy()

    def _discrete(self, dist: Any, generator: th.Generator | None, deterministic: bool) -> th.Tensor:
        if isinstance(self.space, spaces.MultiBinary):  # independent Bernoullis
            probs = dist.probs.cpu()
            if deterministic:
                return (probs > 0.5).long()
            return (th.rand(probs.shape, generator=generator) < probs).long()
        parts = dist if isinstance(dist, list) else [dist]  # MultiDiscrete: one Categorical per column
        return th.stack([_sample_categorical(d.probs, generator, deterministic) for d in parts], dim=1)
