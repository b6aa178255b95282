"""The rebuilt world: what every reconstruction method produces and what users keep, predict with and deploy.

A :class:`ReconstructedWorld` holds the statistics of the logged data (:class:`~sb3_demer.data.DataSpec`), the
learned joint response policy ``pi_hb = pi_b o pi_h`` (:class:`~sb3_demer.policies.ConfounderPolicy`) and, where
the method learns one, the platform policy ``pi_a``.  It predicts in raw units, hosts new platform policies
(:meth:`make_env`, :meth:`make_vec_env`) and saves/loads itself.  It holds no optimiser, agent or discriminator:
those belong to the trainers in :mod:`sb3_demer.training`, and loading a world to predict builds none of them.

.. code-block:: python

    world = ReconstructedWorld.load("world.zip", transition=my_transition)
    a_A, _ = world.predict(obs)                       # SB3-style: the learned platform policy
    a_B = world.predict_action_b(obs, a_A)            # the learned response, hidden action at its mean
    venv = world.make_vec_env(256, reward_fn=my_platform_reward)
"""

from __future__ import annotations

import copy
import os
import warnings
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import get_device, set_random_seed
from torch import nn

from sb3_demer.config import ACTIVATIONS, ADDITIVE_KNOTS, LINEAR_EFFECTS, WorldConfig
from sb3_demer.data import DataSpec, TrajectoryDataset
from sb3_demer.mixture import MixturePolicy
from sb3_demer.policies import ConfounderPolicy
from sb3_demer.serialization import SavedFile, read_file, write_file
from sb3_demer.start_latents import step_noise
from wrappers.common import (
    ExtrapolationWarning,
    PlatformReward,
    PolicySampler,
    Transition,
    agent_actions,
    check_categories_of,
    unbounded_box,
)
from wrappers.simulated import joint_observation_space, platform_action_space, response_action_space


def _raw_stats(spec: DataSpec) -> list[float]:
    """``a_A``'s normalising mean and spread, ``[mean..., std...]``, for a known map of the raw action."""
    if getattr(spec.act_a_norm, "space", None) is not None:
        raise ValueError(f"action_map: a known map of the raw action needs a continuous a_A, found "
                         f"{spec.act_a_norm.space}")
    return [*map(float, spec.act_a_norm.mean), *map(float, spec.act_a_norm.std)]


def joint_policy_kwargs(spec: DataSpec, config: WorldConfig) -> dict[str, Any]:
    """Constructor arguments of the joint policy ``pi_hb`` beyond its spaces and learning-rate schedule."""
    if config.linear_obs >= spec.obs_dim:
        raise ValueError(f"linear_obs: expected fewer columns than o_A's {spec.obs_dim} (the body reads the rest), "
                         f"found {config.linear_obs}")
    return {
        "obs_act_dim": spec.obs_dim + spec.act_a_width,
        "hidden_dim": config.hidden_dim,
        "memory_dim": config.memory_dim,
        "hidden_obs_dim": spec.obs_dim if config.deconfound else None,
        "episode_latent": config.episode_latent,
        "hidden_types": config.hidden_types,
        "linear_act_dim": spec.act_a_width + config.linear_obs if config.action_effect in LINEAR_EFFECTS else 0,
        "action_knots": list(ADDITIVE_KNOTS) if config.action_effect == "additive" else [],
        "action_features": spec.act_a_width if config.action_effect == "factored" else 0,
        "act_a_dim": spec.act_a_width,
        "action_map": config.action_map,
        "act_a_stats": _raw_stats(spec) if config.action_map else [],
        "masked_obs": config.response_obs == "exogenous",
        "hidden_own": config.hidden_transition == "exogenous",
        "centred_hidden": config.hidden_effect == "centred",
        "hidden_net_arch": list(config.net_arch),
        "net_arch": {"pi": list(config.joint_arch), "vf": list(config.net_arch)},
        "activation_fn": getattr(nn, ACTIVATIONS[config.activation_fn]),
        **config.policy_kwargs,
    }


def network_columns(world: Any) -> np.ndarray:
    """The observation columns that a network of ``world``'s response reads, booleans ``(obs_dim,)``: those ``pi_h``
    reads (none where its hidden state evolves by itself, ``hidden_transition="exogenous"``) and those ``pi_b``'s body
    reads (all but the ``linear_obs`` columns that enter linearly beside ``a_A``), less the columns neither reads
    (``response_obs="exogenous"``).  Where an observation lies past the logs only in the other columns, the world
    extrapolates by its fitted slope there, not by a network (:class:`~sb3_demer.certificate.Certifier`'s
    ``state_columns="network"``).  A world of another kind: every column."""
    inner = getattr(world, "world", world)
    spec, config = getattr(inner, "spec", None), getattr(inner, "config", None)
    if not isinstance(spec, DataSpec):
        raise ValueError(f"world: expected a rebuilt world (with the logs' DataSpec), found {type(world).__name__}")
    obs_dim = spec.obs_dim
    if not isinstance(config, WorldConfig):
        return np.ones(obs_dim, bool)
    linear = config.linear_obs if config.action_effect in LINEAR_EFFECTS else 0
    body = np.arange(obs_dim) < obs_dim - linear
    hidden = np.full(obs_dim, config.hidden_dim > 0 and config.hidden_transition != "exogenous")
    read = body | hidden
    keep = getattr(inner.joint_policy.mlp_extractor, "obs_keep", None)
    if keep is not None:
        read &= keep.detach().cpu().numpy()[:obs_dim] > 0
    return read


def platform_spaces(spec: DataSpec, config: WorldConfig) -> tuple[Any, Any]:
    """``pi_a``'s observation space, ``<o_A>`` (``<o_A, a_H>`` in a deconfounding world), and its training action box
    (the logged range widened by ``act_a_margin``; its predictions stay within the logged range)."""
    width = spec.obs_dim + (config.hidden_dim if config.deconfound else 0)
    return unbounded_box(width), platform_action_space(spec, config.act_a_margin)


def platform_policy_class(config: WorldConfig) -> type[ActorCriticPolicy]:
    """The class of ``pi_a``: SB3's ``MlpPolicy``, or a Gaussian mixture (``platform_components > 1``)."""
    return MixturePolicy if config.platform_components > 1 else ActorCriticPolicy


def platform_policy_kwargs(config: WorldConfig) -> dict[str, Any]:
    """Constructor arguments of the platform policy ``pi_a`` (an SB3 ``MlpPolicy`` or a :class:`MixturePolicy`)."""
    mixture = {"n_components": config.platform_components} if config.platform_components > 1 else {}
    return {"net_arch": {"pi": list(config.net_arch), "vf": list(config.net_arch)},
            "activation_fn": getattr(nn, ACTIVATIONS[config.activation_fn]), **mixture, **config.policy_kwargs}


def platform_input(world: ReconstructedWorld, obs_n: np.ndarray, deterministic: bool,
                   generator: th.Generator | None) -> np.ndarray:
    """What a world's ``pi_a`` reads for normalised observations: ``o_A``, or in a deconfounding world ``<o_A, a_H>``
    with the hidden state drawn from ``pi_h`` at an episode's first step (memory 0; at its mean if
    ``deterministic``): the logged policy as it acts on a user it knows nothing about yet."""
    if not world.config.deconfound:
        return obs_n
    pad = np.zeros((obs_n.shape[0], world.spec.act_a_width), np.float32)  # pi_h does not read a_A there
    hidden = world.joint_policy.hidden_action(np.concatenate([obs_n, pad], axis=1), deterministic, generator)
    return np.concatenate([obs_n, hidden], axis=1).astype(np.float32)


def columns_of(field: str, x: Any, names: dict[str, tuple[str, ...]] | None) -> Any:
    """A pandas DataFrame's columns of ``field`` (by the world's feature names) as ``(n, dim)``; else ``x`` itself."""
    if not (hasattr(x, "columns") and hasattr(x, "to_numpy")):
        return x
    cols = (names or {}).get(field)
    if cols is None:
        raise ValueError(f"{field}: a DataFrame is read by the feature names the world was trained with, and this "
                         f"world has none for {field} (train on named data: from_dataframe, or from_arrays(..., "
                         f"{field}_names=...)); pass an array instead")
    missing = [c for c in cols if c not in x.columns]
    if missing:
        raise ValueError(f"{field}: expected columns {list(cols)}, missing {missing} (found {list(x.columns)})")
    return x[list(cols)].to_numpy(dtype=np.float32)


def _observations(x: Any, dim: int, names: dict[str, tuple[str, ...]] | None = None) -> tuple[np.ndarray, bool]:
    """Observations as float32 ``(n, dim)`` and whether one observation ``(dim,)`` was given (as SB3's ``predict``)."""
    arr = np.asarray(columns_of("obs", x, names), dtype=np.float32)
    if not ((arr.ndim == 1 and arr.shape[0] == dim) or (arr.ndim == 2 and arr.shape[1] == dim)):
        raise ValueError(f"obs: expected shape ({dim},) or (n, {dim}), found {np.shape(x)}")
    return _finite("obs", arr.reshape(-1, dim)), arr.ndim == 1


def _companion(name: str, x: Any, dim: int, n: int, single: bool,
               names: dict[str, tuple[str, ...]] | None = None) -> np.ndarray:
    """An action that goes with ``n`` observations, as float32 ``(n, dim)``.

    Accepted: ``(n, dim)``; for one observation ``(dim,)``; where ``dim == 1`` a scalar (broadcast to every row) or
    ``(n,)`` (one value per row); a DataFrame with the world's columns of ``name``.
    """
    arr = np.asarray(columns_of(name, x, names), dtype=np.float32)
    if arr.ndim == 0 and dim == 1:
        arr = np.full((n, 1), arr, np.float32)
    elif arr.ndim == 1 and single and arr.shape[0] == dim:
        arr = arr[None]
    elif arr.ndim == 1 and dim == 1 and arr.shape[0] == n:
        arr = arr[:, None]
    elif arr.ndim == 2 and arr.shape[1] == dim and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} rows as obs, found {arr.shape[0]}")
    elif not (arr.ndim == 2 and arr.shape == (n, dim)):
        expected = f"{(dim,)} for one observation" if single else f"{(n, dim)} for {n} observations"
        raise ValueError(f"{name}: expected shape {expected}{' (or a scalar)' if dim == 1 else ''}, "
                         f"found {np.shape(x)}")
    return _finite(name, arr)


def _categories(name: str, space: Any, arr: np.ndarray) -> np.ndarray:
    """A discrete field's rows refused unless each is a category of ``space`` (a continuous field: as it is)."""
    return arr if space is None else check_categories_of(space, arr, arr.shape[0], name)


def _finite(name: str, arr: np.ndarray) -> np.ndarray:
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values, found NaN/inf")
    return arr


def require_transition(given: Transition | None, own: Transition | None, what: str) -> Transition:
    """The transition to simulate with: the one ``given`` to the call, else the object's ``own``; refused if neither."""
    transition = given or own
    if transition is None:
        raise ValueError(f"transition: this {what} was loaded without a transition; pass transition=")
    return transition


class RangeMonitor:
    """Counts the rows whose platform action lies outside the logged range; warns the first time, or refuses.

    :param low: smallest logged ``a_A`` per dimension
    :param high: largest logged ``a_A`` per dimension
    """

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low, self.high = np.asarray(low), np.asarray(high)
        #: refuse (``ValueError``) instead of warning
        self.strict = False
        self.rows = self.outside = 0
        self._warned = False

    def check(self, act_a: np.ndarray) -> None:
        """Count ``act_a`` ``(n, act_a_dim)``; warn once (``ExtrapolationWarning``) or refuse where ``strict``."""
        act_a = np.asarray(act_a).reshape(-1, self.low.shape[0])
        outside = ((act_a < self.low) | (act_a > self.high)).any(axis=1)
        k = int(outside.sum())
        self.rows += int(act_a.shape[0])
        self.outside += k
        if k == 0:
            return
        first = act_a[int(np.flatnonzero(outside)[0])]
        msg = (f"act_a: {k} of {act_a.shape[0]} rows outside the logged range [{self.low.tolist()}, "
               f"{self.high.tolist()}] (first {first.tolist()}); the world extrapolates there")
        if self.strict:
            raise ValueError(msg + " (act_a_range.strict = True refuses)")
        if not self._warned:
            self._warned = True
            warnings.warn(msg + "; counted in act_a_range.outside, shown once (act_a_range.strict = True refuses)",
                          ExtrapolationWarning, stacklevel=5)


#: the logged users' posterior draws a world keeps (``start_latents="posterior"``), saved in ``latents.npz``
_LATENTS = ("start_noise", "start_hidden")


class ReconstructedWorld:
    """A rebuilt world: data statistics, the learned response ``pi_hb`` and, where learned, the platform ``pi_a``.

    Build one with :meth:`build` (fresh networks, for a trainer) or :meth:`load` (a saved file); the reconstruction
    classes (:class:`~sb3_demer.DEMER`, ...) hand theirs out as ``model.world``.

    :param spec: statistics of the training data
    :param config: what the networks are
    :param joint_policy: ``pi_hb``
    :param platform_policy: ``pi_a`` (``None`` for GAIL and SUP, whose platform acts from the data)
    :param transition: the predefined transition, needed to simulate (``make_env``, ``make_vec_env``)
    :param num_timesteps: steps its training took (simulated steps, or logged samples for SUP)
    """

    def __init__(self, spec: DataSpec, config: WorldConfig, joint_policy: ConfounderPolicy,
                 platform_policy: ActorCriticPolicy | None = None, transition: Transition | None = None,
                 num_timesteps: int = 0) -> None:
        if config.learn_platform != (platform_policy is not None):
            raise ValueError(f"platform_policy: expected {'a policy' if config.learn_platform else 'None'} "
                             f"(learn_platform={config.learn_platform}), found {type(platform_policy).__name__}")
        self.spec, self.config = spec, config
        self.joint_policy, self.platform_policy = joint_policy, platform_policy
        self.transition = transition
        self.num_timesteps = int(num_timesteps)
        #: rows asked about and how many had ``a_A`` outside the logged range (``.strict = True``: refuse them)
        self.act_a_range = RangeMonitor(spec.act_a_low, spec.act_a_high)
        self._memory: np.ndarray | None = None  # with a hidden memory: each row's memory <last a_H, 1>
        self.start_noise: np.ndarray | None = None  # logged users' first hidden noise (sb3_demer.start_latents)
        self.start_hidden: np.ndarray | None = None  # and their first hidden actions (a switch takes one)

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, spec: DataSpec, config: WorldConfig, transition: Transition | None = None,
              learning_rate: Any = 3e-4, seed: int | None = None, device: th.device | str = "auto") -> ReconstructedWorld:
        """Fresh networks.  With a seed, ``pi_hb`` is built after ``set_random_seed(seed)`` and ``pi_a`` after
        ``set_random_seed(seed + 1)``, exactly as SB3 builds the policy of an algorithm with those seeds.

        :param learning_rate: the agents' learning rate or schedule (SB3's policies own their optimiser)
        """
        device = get_device(device)
        schedule = learning_rate if callable(learning_rate) else (lambda _progress: float(learning_rate))
        if seed is not None:
            set_random_seed(seed, using_cuda=device.type == "cuda")
        joint = ConfounderPolicy(joint_observation_space(spec, config.hidden_dim, config.memory_dim),
                                 response_action_space(spec), schedule, **joint_policy_kwargs(spec, config)).to(device)
        platform = None
        if config.learn_platform:
            if seed is not None:
                set_random_seed(seed + 1, using_cuda=device.type == "cuda")
            platform = platform_policy_class(config)(*platform_spaces(spec, config), schedule,
                                                     **platform_policy_kwargs(config)).to(device)
        return cls(spec, config, joint, platform, transition)

    @property
    def method(self) -> str:
        return self.config.method

    @property
    def hidden_dim(self) -> int:
        return self.config.hidden_dim

    @property
    def hidden_memory(self) -> bool:
        """Whether ``pi_h`` observes its previous hidden action (the world keeps a latent state per trajectory)."""
        return self.config.hidden_memory

    @property
    def learns_platform(self) -> bool:
        """Whether the world has a learned platform policy ``pi_a``."""
        return self.platform_policy is not None

    @property
    def device(self) -> th.device:
        return self.joint_policy.device

    # ------------------------------------------------------------------ predictions (raw units in and out)
    def _require_platform(self) -> ActorCriticPolicy:
        if self.platform_policy is None:
            raise NotImplementedError(f"{self.method} learns no platform policy: its platform acts from the data")
        return self.platform_policy

    def predict_action_a(self, obs: np.ndarray, deterministic: bool = True,
                         generator: th.Generator | None = None) -> np.ndarray:
        """Platform actions of the learned ``pi_a``: ``obs`` ``(n, obs_dim)`` -> ``a_A`` ``(n, act_a_dim)``.

        Shapes, for every ``predict_*`` and ``log_prob_*``: one observation ``(obs_dim,)`` in, one result out (an
        action ``(dim,)``, a log-probability ``()``); a batch ``(n, obs_dim)`` in, a batch out.  A world trained on
        named columns also takes pandas DataFrames: ``obs`` (and ``act_a``, ``act_b``) are read from their columns
        by name (one frame may hold all of them).
        """
        policy = self._require_platform()
        obs, single = _observations(obs, self.spec.obs_dim, self.spec.feature_names)
        x = platform_input(self, self.spec.obs_norm.normalize(obs), deterministic, generator)
        act = PolicySampler(policy, platform_action_space(self.spec))(x, generator, deterministic)
        out = self.spec.act_a_norm.denormalize(act)
        return out[0] if single else out

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """SB3's ``predict`` for the learned platform policy ``pi_a`` (raw units), so ``evaluate_policy`` takes it.

        :param observation: one observation ``(obs_dim,)`` or a batch ``(n, obs_dim)``
        :return: ``(actions, state)``: one action ``(act_a_dim,)`` for one observation, else ``(n, act_a_dim)``;
            ``state`` is passed through (the policy has no memory)
        """
        return self.predict_action_a(observation, deterministic=deterministic), state

    def _joint_input(self, obs: np.ndarray, act_a: np.ndarray) -> tuple[np.ndarray, bool]:
        """Normalised ``<o_A, a_A>`` ``(n, obs_dim + act_a_dim)`` and whether one observation was given."""
        names = self.spec.feature_names
        obs, single = _observations(obs, self.spec.obs_dim, names)
        act_a = _categories("act_a", self.spec.act_a_space, _companion("act_a", act_a, self.spec.act_a_dim, obs.shape[0],
                                                             single, names))
        self.act_a_range.check(act_a)
        x = np.concatenate([self.spec.obs_norm.normalize(obs), self.spec.act_a_norm.normalize(act_a)], axis=1)
        return x, single

    def memory_view(self) -> ReconstructedWorld:
        """This world with a per-row memory of its own (the networks shared): what each simulator predicts with, so
        that two envs of one world (a training env and an evaluation env) never restart each other's rows."""
        view = copy.copy(self)
        view._memory = None
        return view

    def start_episodes(self, rows: np.ndarray | None = None) -> None:
        """With a hidden memory: rows ``rows`` (``None``: every row) start a new episode at their next
        :meth:`predict_action_b` (their memory back to zero).  Without one it does nothing.  Simulators call it when
        trajectories restart; :func:`~sb3_demer.evaluation.metrics.simulate_open_loop` before it starts."""
        if rows is None or self._memory is None:
            self._memory = None
        else:
            self._memory[np.asarray(rows, np.int64)] = 0.0

    def predict_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                         generator: th.Generator | None = None) -> np.ndarray:
        """Responses of the learned joint policy ``pi_hb``: ``(n, obs_dim), (n, act_a_dim)`` -> ``(n, act_b_dim)``.

        With a hidden memory row ``i`` is one trajectory from call to call (each call is its next step; its hidden
        action is kept for the next) until :meth:`start_episodes` restarts it; the first call, or a call with
        another number of rows, starts every row.

        :param deterministic: the hidden action at its mean (``eps = 0``) and ``a_B`` at its mean; otherwise
            both are sampled
        """
        x, single = self._joint_input(obs, act_a)
        n = x.shape[0]
        if self.hidden_memory and (self._memory is None or self._memory.shape[0] != n):
            self._memory = np.zeros((n, self.config.memory_dim), np.float32)
        out, memory = self._respond(x, self._memory, deterministic, generator)
        if self.hidden_memory:
            self._memory = memory
        return out[0] if single else out

    def _respond(self, x: np.ndarray, memory: np.ndarray | None, deterministic: bool,
                 generator: th.Generator | None, eps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """One step of ``pi_hb`` for checked, normalised ``<o_A, a_A>`` rows, their memories (``None``: none) and the
        hidden noise ``eps`` if drawn already (a joint simulation): the raw responses and the memories it leaves."""
        if eps is None:  # and the memory as the step reads it (a kept state may switch to another user's)
            eps, memory = step_noise(self, x.shape[0], memory, deterministic, generator)
        joint_obs = np.concatenate([x, eps] if memory is None else [x, memory, eps], axis=1)
        sampler = PolicySampler(self.joint_policy, response_action_space(self.spec))
        out = self.spec.act_b_norm.denormalize(sampler(joint_obs, generator, deterministic))
        return out, None if memory is None else self.joint_policy.next_memory(joint_obs)

    def predict_episodes(self, episodes: TrajectoryDataset, deterministic: bool = True,
                         generator: th.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Responses and hidden actions along logged episodes, the hidden memory carried from step to step:
        ``(act_b (n_episodes, T, act_b_dim), a_H (n_episodes, T, hidden_dim))``, NaN at padding (see
        :func:`sb3_demer.episodes.predict_episodes`)."""
        from sb3_demer.episodes import predict_episodes

        return predict_episodes(self, episodes, deterministic, generator)

    def predict_hidden(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                       generator: th.Generator | None = None, memory: np.ndarray | None = None) -> np.ndarray:
        """Hidden actions of the learned ``pi_h``: ``(n, obs_dim), (n, act_a_dim)`` -> ``a_H`` ``(n, hidden_dim)``.

        ``a_H`` has no logged units: it lives in the space the joint policy learned, identified only up to an
        invertible map (compare it with a true confounder after e.g. the best affine fit).

        :param deterministic: the mean hidden action (``eps = 0``); otherwise a sample
        :param memory: with a hidden memory, the previous hidden actions ``(n, hidden_dim)`` (``None``: zero, as at an
            episode's first step); it keeps no state
        """
        x, single = self._joint_input(obs, act_a)
        if memory is not None:
            if not self.hidden_memory:
                raise ValueError("memory: this world has no hidden memory (hidden_memory = False)")
            memory = np.asarray(memory, np.float32)
            memory = memory[None] if single and memory.ndim == 1 else memory
            if np.shape(memory) != (x.shape[0], self.hidden_dim):
                raise ValueError(f"memory: expected the previous hidden actions, shape {(x.shape[0], self.hidden_dim)}, "
                                 f"found {np.shape(memory)}")
            memory = self.joint_policy.memory_of(memory)
        out = self.joint_policy.hidden_action(x, deterministic, generator, memory)
        return out[0] if single else out

    @th.no_grad()
    def log_prob_b(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray, n_samples: int = 64,
                   seed: int = 0, chunk: int = 8192) -> np.ndarray:
        """``log p(a_B | o_A, a_A)`` per row ``(n,)``, in raw units (densities of the unclipped Gaussians; for a
        discrete ``a_B`` the log-probability of the logged categories).

        With a hidden confounder the hidden action is marginalised by Monte Carlo:
        ``log (1/S) sum_s p(a_B | o_A, a_A, eps_s)`` with ``S = n_samples`` draws of ``eps`` (log-mean-exp); without
        one (MAIL, GAIL, SUP) the Gaussian is exact and ``n_samples`` is ignored.
        """
        if self.hidden_memory:
            raise ValueError("hidden_memory: this world's response depends on each episode's past, so a row alone has "
                             "no likelihood; use sequence_log_prob_b(episodes)")
        x, single = self._joint_input(obs, act_a)
        y = self.spec.act_b_norm.normalize(_categories("act_b", self.spec.act_b_space, _companion(
            "act_b", act_b, self.spec.act_b_dim, x.shape[0], single, self.spec.feature_names)))
        space = self.joint_policy.action_space
        hid = self.hidden_dim
        s = n_samples if hid > 0 else 1
        gen = th.Generator().manual_seed(seed)
        out = []
        for i in range(0, x.shape[0], chunk):
            xb, yb = th.as_tensor(x[i : i + chunk]), th.as_tensor(y[i : i + chunk])
            m = xb.shape[0]
            eps = th.randn(s, m, hid, generator=gen)
            inp = th.cat([xb.expand(s, m, -1), eps], dim=2).reshape(s * m, -1).to(self.device)
            yb = agent_actions(space, yb.repeat(s, 1).to(self.device))
            lp = self.joint_policy.get_distribution(inp).log_prob(yb).reshape(s, m)
            out.append((th.logsumexp(lp, dim=0) - np.log(s)).cpu().numpy())
        # normalised -> raw units: p_raw(y) = p_norm((y - mean) / std) / prod(std) (categories: unchanged)
        lp = np.concatenate(out) - self.spec.act_b_norm.log_scale()
        return lp[0] if single else lp

    def sequence_log_prob_b(self, episodes: TrajectoryDataset, n_samples: int = 64, seed: int = 0,
                            chunk: int = 8192) -> np.ndarray:
        """Per-step ``log p(a_B_t | o_A, a_A, a_B before t)`` ``(n_episodes, T)`` of logged episodes, raw units, NaN at
        padding (a particle filter of ``n_samples`` particles with a hidden memory; see
        :func:`sb3_demer.episodes.sequence_log_prob_b`)."""
        from sb3_demer.episodes import sequence_log_prob_b

        return sequence_log_prob_b(self, episodes, n_samples, seed, chunk)

    @th.no_grad()
    def log_prob_a(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        """``log pi_a(a_A | o_A)`` per row ``(n,)``, raw units (a deconfounding world's: 64 draws of ``a_H`` mixed)."""
        policy = self._require_platform()
        names = self.spec.feature_names
        obs, single = _observations(obs, self.spec.obs_dim, names)
        act_a = _companion("act_a", act_a, self.spec.act_a_dim, obs.shape[0], single, names)
        obs_n = self.spec.obs_norm.normalize(obs)
        y = agent_actions(policy.action_space, th.as_tensor(self.spec.act_a_norm.normalize(act_a))).to(self.device)
        draws, gen = (64 if self.config.deconfound else 1), th.Generator().manual_seed(0)  # a_H marginalised
        lps = [policy.get_distribution(th.as_tensor(platform_input(self, obs_n, draws == 1, gen)).to(self.device))
               .log_prob(y) for _ in range(draws)]
        lp = (th.logsumexp(th.stack(lps), dim=0) - np.log(draws)).cpu().numpy() - self.spec.act_a_norm.log_scale()
        return lp[0] if single else lp

    # ------------------------------------------------------------------ hosting a new platform policy
    def make_env(self, reward_fn: PlatformReward, transition: Transition | None = None,
                 deterministic_response: bool = False) -> Any:
        """The rebuilt world as a ``gymnasium.Env`` for training a new platform policy.

        The platform acts ``a_A`` (raw units, within the logged range; a discrete ``a_A``: its categories, in its
        ``Discrete`` / ``MultiDiscrete`` / ``MultiBinary`` space), the learned ``pi_hb`` responds, the transition
        moves the state, ``reward_fn(obs, act_a, act_b) -> (n,)`` scores the step; a transition with a ``terminal``
        rule ends the episode where it says so.

        :param reward_fn: the platform's batched reward
        :param transition: overrides the transition given at construction/load
        :param deterministic_response: respond with the mean response instead of sampling
        """
        from sb3_demer.reconstructed_env import ReconstructedEnv

        return ReconstructedEnv(self, require_transition(transition, self.transition, "world"), reward_fn,
                                deterministic_response=deterministic_response)

    def make_vec_env(self, n_envs: int, reward_fn: PlatformReward, transition: Transition | None = None,
                     deterministic_response: bool = False, seed: int | None = None, penalty: Any = None,
                     penalty_coef: float = 1.0, halt_threshold: float | None = None,
                     halt_penalty: float = 0.0) -> Any:
        """The rebuilt world for ``n_envs`` trajectories at once, as a batched SB3 ``VecEnv``.

        Same semantics as :meth:`make_env`, one call of the response model per step for all trajectories.

        :param penalty: an uncertainty score ``(obs, act_a) -> (n,)`` whose ``penalty_coef`` multiple is subtracted
            from every reward (see :class:`~sb3_demer.reconstructed_env.ReconstructedVecEnv`), or ``"support"``
            (:class:`~sb3_demer.uncertainty.PlatformSupport`, worlds with ``pi_a``); a world alone has no
            discriminator or ensemble: ``"discriminator"`` is offered by the reconstruction (``model.make_vec_env``),
            ``"ensemble"`` by :class:`~sb3_demer.ensemble.Ensemble`
        :param penalty_coef: ``lambda``
        :param halt_threshold: end a trajectory where the uncertainty exceeds it (MOReL); ``None``: never
        :param halt_penalty: extra reward subtracted at a halting step
        """
        from sb3_demer.reconstructed_env import penalised_vec_env

        return penalised_vec_env(self, require_transition(transition, self.transition, "world"), reward_fn, n_envs,
                                 deterministic_response, seed, penalty, penalty_coef, halt_threshold, halt_penalty)

    # ------------------------------------------------------------------ save / load
    def save(self, path: str | os.PathLike, training: dict[str, Any] | None = None,
             tensors: dict[str, Any] | None = None, arrays: dict[str, dict[str, np.ndarray]] | None = None,
             train_json: dict[str, Any] | None = None) -> None:
        """Write the world to one zip (see :mod:`sb3_demer.serialization`); a trainer adds its own state.

        :param training: the trainer's configuration and counters (``meta.json``'s ``training``)
        :param tensors: further state dicts (optimisers, discriminator, checkpoint state)
        :param arrays: further ``.npz`` groups
        :param train_json: a checkpoint's JSON state
        """
        meta = {"method": self.method, "world": self.config.to_dict(), "training": training,
                "num_timesteps": self.num_timesteps}
        kept = {"latents": {k: getattr(self, k) for k in _LATENTS if getattr(self, k) is not None}}
        write_file(path, meta, {"spec": self.spec.to_arrays(), **(kept if kept["latents"] else {}), **(arrays or {})},
                   {**self.state_dicts(), **(tensors or {})}, train_json)

    @classmethod
    def from_saved(cls, saved: SavedFile, transition: Transition | None = None,
                   device: th.device | str = "auto") -> ReconstructedWorld:
        """The world in a parsed file (see :func:`~sb3_demer.serialization.read_file`)."""
        config = WorldConfig.from_dict(saved.meta["world"])
        world = cls.build(DataSpec.from_arrays(saved.arrays["spec"]), config, transition, device=device)
        world.load_state_dicts(saved.tensors)
        world.num_timesteps = int(saved.meta.get("num_timesteps", 0))
        for k in _LATENTS:
            setattr(world, k, saved.arrays.get("latents", {}).get(k))
        return world

    @classmethod
    def load(cls, path: str | os.PathLike, transition: Transition | None = None,
             device: th.device | str = "auto") -> ReconstructedWorld:
        """Read the world from a file written by any reconstruction's ``save`` (never runs code from it).

        :param transition: the predefined transition, needed to simulate
        """
        return cls.from_saved(read_file(path), transition, device)

    def state_dicts(self) -> dict[str, Any]:
        """The networks' state dicts, as saved (``joint``, ``policy_a``)."""
        out = {"joint": self.joint_policy.state_dict()}
        if self.platform_policy is not None:
            out["policy_a"] = self.platform_policy.state_dict()
        return out

    def load_state_dicts(self, states: dict[str, Any]) -> None:
        """Load ``joint`` (and ``policy_a``) weights, e.g. another world's :meth:`state_dicts`."""
        self.joint_policy.load_state_dict(states["joint"])
        if self.platform_policy is not None:
            self.platform_policy.load_state_dict(states["policy_a"])

    def __repr__(self) -> str:
        s = self.spec
        return (f"ReconstructedWorld(method={self.method}, obs_dim={s.obs_dim}, act_a_dim={s.act_a_dim}, "
                f"act_b_dim={s.act_b_dim}, hidden_dim={self.hidden_dim}, learns_platform={self.learns_platform})")


__all__ = ["ExtrapolationWarning", "RangeMonitor", "ReconstructedWorld", "columns_of", "joint_policy_kwargs",
           "network_columns", "platform_policy_class", "platform_policy_kwargs", "require_transition"]
