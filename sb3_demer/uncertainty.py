"""How far to trust a rebuilt world at a program: uncertainty scores, and choosing the penalty weight.

A platform policy trained freely in a rebuilt world drifts to programs the logs never show, where the world is
wrong and usually too optimistic.  Offline model-based RL answers with pessimism: MOPO subtracts ``lambda x`` an
uncertainty from the reward, MOReL ends an episode where the uncertainty is high.  This module provides the
uncertainties; :class:`~sb3_demer.reconstructed_env.ReconstructedVecEnv` applies them (``make_vec_env(...,
penalty=..., penalty_coef=..., halt_threshold=...)``).

Every score is a batched callable ``(obs, act_a) -> (n,)`` in raw units, higher meaning less trustworthy:

* :class:`EnsembleDisagreement` -- how much the members of an :class:`~sb3_demer.ensemble.Ensemble` disagree on the
  response ``a_B`` and on the next observation it leads to, in the data's standard deviations;
* :class:`DiscriminatorScore` -- ``-log D(o_A, a_A, 0)`` of an adversarial world's compatible discriminator (its
  platform task, paper eq. 15): how little the program looks like a logged one;
* :class:`PlatformSupport` -- how far the program is from the learned logged policy ``pi_a``'s mean, in its own
  spread (``log pi_a(mu | o) - log pi_a(a_A | o)``): a support constraint whose width the logs set;
* :class:`BehaviourSupport` -- the same distance under a model of the logged platform policy fitted to the logs by
  maximum likelihood (any method; pass ``penalty=BehaviourSupport.fit(data)``).
* :class:`StateSupport` -- how far the observation is from the logged ones: the distance to the nearest logged
  observation, in the logs' standard deviations per column (whatever the action).
* :class:`LogSupport` -- both, each over the quantile of the logged steps' own (> 1: outside what the logs
  vouch for): the certificate's test of a step (:class:`~sb3_demer.certificate.Certifier`), and with
  ``halt_threshold=1`` a policy search that ends a trajectory where it leaves it.

:func:`select_penalty_coef` picks the penalty weight without the true world: each candidate policy is scored by its
lower-bound return over several validation worlds (by default the ensemble's members), the highest wins.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch as th

from sb3_demer.config import DiscriminatorConfig, WorldConfig
from sb3_demer.discriminator import CompatibleDiscriminator
from sb3_demer.interfaces import DiscriminatorHolder, MemberWorlds, PlatformModel, World
from wrappers.common import Transition

#: the named uncertainties ``make_vec_env(penalty=...)`` accepts
PENALTIES = ("ensemble", "discriminator", "support")
Uncertainty = Callable[[np.ndarray, np.ndarray], np.ndarray]


class EnsembleDisagreement:
    """``u(o, a_A)``: the members' disagreement on the response and the next observation, in the data's units.

    ``u = sqrt(sum_d Var_e[mu_e,d(o, a_A)] / sigma_d^2)`` over the response dimensions (``mu_e`` a member's mean
    response, hidden action at its mean, ``sigma`` the logged standard deviation) and, with a transition, over the
    dimensions of the next observation ``transition(o, a_A, mu_e)`` too: the norm of the ensemble's standard deviation
    in standardised units (MOPO's ``max_e ||Sigma_e||`` is the single-member analogue).  One batched call of every
    member (and of the transition) per step.

    :param ensemble: an :class:`~sb3_demer.ensemble.Ensemble` (its members' ``predict_action_b``)
    :param transition: the predefined transition (``None``: the response only)
    """

    def __init__(self, ensemble: MemberWorlds, transition: Transition | None = None) -> None:
        if len(ensemble.members) < 2:
            raise ValueError(f"ensemble: expected at least 2 members to disagree, found {len(ensemble.members)}")
        self.ensemble, self.transition = ensemble, transition

    def __call__(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        obs, act_a = np.asarray(obs, np.float32), np.asarray(act_a, np.float32)
        spec = self.ensemble.spec
        means = self.ensemble.member_action_b(obs, act_a, deterministic=True)  # (E, n, act_b_dim)
        # standardised units: (a_B - mean) / std, or a discrete a_B's one-hot rows (its members' modes)
        var = spec.act_b_norm.normalize(means).var(axis=0).sum(axis=1)
        if self.transition is not None:
            nxt = np.stack([np.asarray(self.transition(obs.copy(), act_a.copy(), m), np.float64) for m in means])
            var = var + (nxt.var(axis=0) / spec.obs_norm.std**2).sum(axis=1)
        return np.sqrt(var)


class DiscriminatorScore:
    """``u(o, a_A) = -log D(o_A, a_A, 0) = softplus(-logit)``: the compatible discriminator's platform task.

    ``D`` was trained to tell logged programs from ``pi_a``'s; the score is near 0 where it is sure a program is
    logged, ``log 2`` where it cannot tell, large where it is sure the program is not.  It is defined only for worlds
    whose discriminator has a platform task (DEMER and MAIL; GAIL's platform is replayed from the logs).

    :param discriminator: the trained network
    :param spec: the world's data statistics (its normalisers)
    """

    def __init__(self, discriminator: CompatibleDiscriminator, spec: Any) -> None:
        self.discriminator, self.spec = discriminator.eval(), spec

    @classmethod
    def from_saved(cls, saved: Any, spec: Any) -> DiscriminatorScore:
        """The discriminator in a parsed saved file (:func:`~sb3_demer.serialization.read_file`)."""
        training = saved.meta.get("training") or {}
        world = saved.meta["world"]
        if training.get("kind") != "adversarial" or "disc_discriminator" not in saved.tensors:
            raise ValueError(f"penalty: 'discriminator' needs an adversarial world (DEMER, MAIL), found "
                             f"{saved.meta.get('method')}")
        if not world.get("learn_platform", False):
            raise ValueError(f"penalty: 'discriminator' needs a discriminator with a platform task (DEMER, MAIL); "
                             f"{saved.meta.get('method')}'s platform is replayed from the logs")
        disc = CompatibleDiscriminator.build(spec, WorldConfig.from_dict(world),
                                             DiscriminatorConfig.from_dict(training["disc"]))
        disc.load_state_dict(saved.tensors["disc_discriminator"])
        return cls(disc, spec)

    @th.no_grad()
    def __call__(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        device = next(self.discriminator.parameters()).device
        o = th.as_tensor(self.spec.obs_norm.normalize(np.asarray(obs, np.float32)), device=device)
        a = th.as_tensor(self.spec.act_a_norm.normalize(np.asarray(act_a, np.float32)), device=device)
        return th.nn.functional.softplus(-self.discriminator(o, a, None)).cpu().numpy().astype(np.float64)


class PlatformSupport:
    """``u(o, a_A) = log pi_a(mu(o) | o) - log pi_a(a_A | o)``: how far a program is from what the logged platform
    would do, by the learned platform policy ``pi_a`` (DEMER, MAIL), which imitates the logs.

    For ``pi_a``'s diagonal Gaussian this is ``0.5 x ||(a_A - mu(o)) / sigma||^2`` in normalised units: 0 at the
    logged policy's mean program, growing quadratically away from it, scaled by the logged exploration that ``pi_a``
    learned.  As a penalty it is behaviour regularisation (a support constraint) whose width the logs set, not the
    user.

    :param world: a world (or reconstruction) with a learned platform policy
    """

    def __init__(self, world: World) -> None:
        if not (isinstance(world, PlatformModel) and world.learns_platform):
            raise ValueError(f"penalty: 'support' needs a learned platform policy pi_a (DEMER, MAIL), found "
                             f"{getattr(world, 'method', type(world).__name__)}")
        self.world = world

    def __call__(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        mode = self.world.predict_action_a(obs, deterministic=True)
        return np.maximum(self.world.log_prob_a(obs, mode) - self.world.log_prob_a(obs, act_a), 0.0).astype(np.float64)


class BehaviourSupport:
    """``u(o, a_A) = 0.5 x ||(a_A - mu(o)) / sigma(o)||^2``: how far a program is from the logged platform policy,
    by a diagonal-Gaussian model of it fitted to the logs by maximum likelihood (:meth:`fit`), in normalised units.

    Unlike :class:`PlatformSupport` it needs no learned ``pi_a`` (any method's world takes it) and it is centred on
    the logs themselves rather than on an adversarially trained imitation of them.  ``u = log p(mu | o) -
    log p(a_A | o)`` under the fitted model: behaviour regularisation whose width the logged exploration sets.

    :param spec: the statistics of the logs (normalisers)
    :param policy: the fitted model, an SB3 ``ActorCriticPolicy`` on normalised observations and actions
    """

    #: the ``method`` its saved file records
    FILE_KIND = "BehaviourSupport"

    def __init__(self, spec: Any, policy: Any) -> None:
        self.spec, self.policy = spec, policy.eval()

    @staticmethod
    def _network(spec: Any, net_arch: Sequence[int], learning_rate: float = 1e-3) -> Any:
        from stable_baselines3.common.policies import ActorCriticPolicy

        from wrappers.common import unbounded_box
        from wrappers.simulated import platform_action_space

        return ActorCriticPolicy(unbounded_box(spec.obs_dim), platform_action_space(spec), lambda _: learning_rate,
                                 net_arch=list(net_arch), activation_fn=th.nn.Tanh)

    @classmethod
    def fit(cls, data: Any, net_arch: Sequence[int] = (64, 64), n_epochs: int = 50, batch_size: int = 256,
            learning_rate: float = 1e-3, seed: int = 0) -> BehaviourSupport:
        """Fit the logged platform policy ``p(a_A | o_A)`` by maximum likelihood on ``data``'s steps (seconds)."""
        from stable_baselines3.common.utils import set_random_seed

        from sb3_demer.training.likelihood import fit_actors, normalised_steps

        spec = data.spec()
        set_random_seed(seed)
        policy = cls._network(spec, net_arch, learning_rate)
        fit_actors({"platform": ("a", policy)}, normalised_steps(spec, data), 0, n_epochs, batch_size, learning_rate,
                   th.Generator().manual_seed(seed), th.device("cpu"))
        return cls(spec, policy)

    def save(self, path: Any) -> None:
        """Write the fitted model to one zip in the project's file format (JSON, ``.npz``, weights; no pickle)."""
        from sb3_demer.serialization import write_file

        arch = self.policy.net_arch
        pi = list(arch.get("pi", []) if isinstance(arch, dict) else arch)
        write_file(path, {"method": self.FILE_KIND, "net_arch": pi}, {"spec": self.spec.to_arrays()},
                   {"policy": self.policy.state_dict()})

    @classmethod
    def load(cls, path: Any) -> BehaviourSupport:
        """Read a model :meth:`save` wrote (a reconstruction's file is refused, naming what it holds)."""
        from sb3_demer.data import DataSpec
        from sb3_demer.serialization import read_file

        saved = read_file(path, method=cls.FILE_KIND, required=("policy",))
        spec = DataSpec.from_arrays(saved.arrays["spec"])
        policy = cls._network(spec, saved.meta["net_arch"])
        policy.load_state_dict(saved.tensors["policy"])
        return cls(spec, policy)

    @th.no_grad()
    def __call__(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        o = th.as_tensor(self.spec.obs_norm.normalize(np.asarray(obs, np.float32)))
        a = th.as_tensor(self.spec.act_a_norm.normalize(np.asarray(act_a, np.float32)))
        if self.spec.act_a_space is not None:  # a categorical model: log p(mode | o) - log p(a_A | o)
            from wrappers.common import agent_actions

            dist = self.policy.get_distribution(o)
            lp = dist.log_prob(agent_actions(self.policy.action_space, a))
            return (dist.log_prob(dist.mode()) - lp).clamp(min=0).numpy().astype(np.float64)
        dist = self.policy.get_distribution(o).distribution
        return (0.5 * ((a - dist.mean) / dist.stddev).pow(2).sum(dim=1)).numpy().astype(np.float64)


class StateSupport:
    """``u(o, a_A) = min_i ||(o - o_i) / s||``: the distance from an observation to the nearest logged one ``o_i``,
    in units of each column's logged standard deviation ``s`` (a k-d tree, :class:`scipy.spatial.cKDTree`); the
    action is not read.

    A world rebuilt from logs is fitted where the logged observations lie; a policy that leads it to observations
    far from all of them asks it to extrapolate.  How far is far is set by the logs themselves:
    :meth:`threshold` is a quantile of the logged steps' own distances to the nearest step of *another* logged
    episode (within an episode consecutive observations are close, so a step's own episode would make every
    distance small).  Unlike the range of each column, an observation just past the logged range (a trace of
    repeated actions at its bound) is near the logs, and one whose columns are each within range but whose
    combination no logged step held is not.

    :param data: the logs (a :class:`~sb3_demer.data.TrajectoryDataset`)
    :param columns: the observation columns the distance reads, booleans ``(obs_dim,)`` with at least one set
        (``None``: all)
    """

    def __init__(self, data: Any, columns: np.ndarray | None = None) -> None:
        from scipy.spatial import cKDTree

        self.columns = _columns(columns, data.obs.shape[-1])
        obs = data.obs[data.mask][:, self.columns].astype(np.float64)  # finite: the dataset checks its values
        scale = obs.std(axis=0)
        self.scale = np.where(scale > 0, scale, 1.0)
        self.tree = cKDTree(obs / self.scale)
        self.episode = np.repeat(np.arange(data.n_episodes), data.lengths)
        self._own: np.ndarray | None = None
        self.horizon = int(data.lengths.max())

    def __call__(self, obs: np.ndarray, act_a: np.ndarray | None = None) -> np.ndarray:
        return self.tree.query(np.asarray(obs, np.float64)[:, self.columns] / self.scale, k=1)[0]

    def logged_distances(self) -> np.ndarray:
        """Each logged step's distance to the nearest step of another logged episode ``(n_steps,)`` (computed once:
        a query of every step for up to one episode's length of neighbours more)."""
        if self._own is None:
            n = self.tree.n
            k = min(n, self.horizon + 1)
            dist, idx = self.tree.query(self.tree.data, k=k)
            dist, idx = dist.reshape(n, k), idx.reshape(n, k)
            other = self.episode[idx] != self.episode[:, None]
            first = np.where(other.any(axis=1), other.argmax(axis=1), k - 1)  # k - 1: none among k, the farthest
            self._own = dist[np.arange(n), first]
        return self._own

    def threshold(self, quantile: float = 0.01) -> float:
        """The distance beyond which an observation is outside the logs: the ``1 - quantile`` quantile of
        :meth:`logged_distances` (``quantile`` of the logged steps would be outside)."""
        if not 0.0 < quantile < 1.0:
            raise ValueError(f"quantile: expected a share in (0, 1), found {quantile}")
        return float(np.quantile(self.logged_distances(), 1.0 - quantile))


def fit_behaviour(data: Any, seed: int = 0) -> BehaviourSupport:
    """The model of the logged platform policy given the observation that the test and the certificate use: a
    :class:`BehaviourSupport` fitted long enough to find a deterministic rule (200 epochs of
    minibatches of 1,024 steps, and at least 3,000 minibatches)."""
    epochs = max(200, math.ceil(3000 / math.ceil(data.n_steps / 1024)))
    return BehaviourSupport.fit(data, n_epochs=epochs, batch_size=1024, learning_rate=3e-3, seed=seed)


def _columns(columns: np.ndarray | None, obs_dim: int) -> np.ndarray:
    """The observation columns a state test reads, booleans ``(obs_dim,)`` with at least one set (``None``: all)."""
    if columns is None:
        return np.ones(obs_dim, bool)
    columns = np.asarray(columns)
    if columns.dtype != bool or columns.shape != (obs_dim,) or not columns.any():
        raise ValueError(f"columns: expected one boolean per observation column, shape ({obs_dim},), at least one "
                         f"True, found {columns.dtype} of shape {columns.shape} with {int(np.sum(columns))} set")
    return columns


#: what "an observation outside the logs" means (:class:`LogSupport`): far from every logged one
#: (:class:`StateSupport`), or outside the logged range of some column
STATE_REGIONS = ("neighbours", "box")


class LogSupport:
    """``u(o, a_A) = max(s_a(o, a_A) / q_a, s_o(o) / q_o)``: how far a step lies outside what the logs vouch for.

    ``s_a`` is the action's score under a model of the logged platform policy (:class:`BehaviourSupport`) and
    ``q_a`` the ``1 - quantile`` quantile of the logged actions' own scores; ``s_o`` is the observation's distance
    to the logs (:class:`StateSupport`) and ``q_o`` the same quantile of the logged steps' own distances to
    another episode (with ``states="box"``: ``s_o / q_o`` is 2 outside the logged range of some column, else 0).
    ``u > 1``: the step is outside; ``quantile`` of the logged steps themselves are.  The certificate floors the
    reward of such steps (:class:`~sb3_demer.certificate.Certifier`); ``make_vec_env(penalty=LogSupport(data),
    penalty_coef=0, halt_threshold=1)`` ends a simulated trajectory at the first one, so that a policy search
    learns what can be earned where the logs speak.

    :param data: the logs
    :param quantile: the share of the logged steps called outside, by each test
    :param behaviour: a :class:`BehaviourSupport` fitted to ``data`` (``None``:
        :func:`fit_behaviour`)
    :param states: what an observation outside the logs is (:data:`STATE_REGIONS`; ``None``: the action's test
        only)
    :param seed: seeds the behaviour model's fit
    :param columns: the observation columns the state test reads, booleans ``(obs_dim,)`` (``None``: all; none set:
        no state test, as ``states=None``).  A world that reads some columns only through a stated law, linearly
        (:func:`~sb3_demer.world.network_columns`), extrapolates there by that law rather than by a network
    """

    def __init__(self, data: Any, quantile: float = 0.01, behaviour: Any = None, states: str | None = "neighbours",
                 seed: int = 0, columns: np.ndarray | None = None) -> None:
        if not 0.0 < quantile < 1.0:
            raise ValueError(f"quantile: expected a share in (0, 1), found {quantile}")
        if states is not None and states not in STATE_REGIONS:
            raise ValueError(f"states: expected one of {STATE_REGIONS} or None, found {states!r}")
        self.behaviour = fit_behaviour(data, seed) if behaviour is None else behaviour
        obs, act_a, _ = data.flat()
        #: the action score beyond which a step is outside
        self.action_threshold = float(np.quantile(self.behaviour(obs, act_a), 1.0 - quantile))
        self.states: Callable[[np.ndarray], np.ndarray] | None = None
        if columns is not None and not np.any(columns):
            states = None
        if states == "box":
            read = _columns(columns, obs.shape[1])
            low, high = obs[:, read].min(axis=0), obs[:, read].max(axis=0)
            self.states = lambda o: 2.0 * ((o[:, read] < low) | (o[:, read] > high)).any(axis=1)
        elif states == "neighbours":
            near = StateSupport(data, columns)
            radius = max(near.threshold(quantile), 1e-12)  # 0 where the logged steps repeat: any other is outside
            self.states = lambda o: near(o) / radius

    def action_outside(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        """Booleans ``(n,)``: the action is one the logged policy would not take there."""
        return np.asarray(self.behaviour(obs, act_a)) > self.action_threshold

    def state_outside(self, obs: np.ndarray) -> np.ndarray:
        """Booleans ``(n,)``: the observation lies outside the logs (all False without a state test)."""
        obs = np.asarray(obs, np.float64)
        return np.zeros(obs.shape[0], bool) if self.states is None else self.states(obs) > 1.0

    def outside(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        """Booleans ``(n,)``: the step is one the logs do not vouch for, its action or its observation."""
        return self.action_outside(obs, act_a) | self.state_outside(obs)

    def __call__(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        ratio = np.asarray(self.behaviour(obs, act_a), np.float64) / max(self.action_threshold, 1e-12)
        return ratio if self.states is None else np.maximum(ratio, self.states(np.asarray(obs, np.float64)))


def mean_score(scores: Sequence[Uncertainty]) -> Uncertainty:
    """The mean of several scores (an ensemble's members'), itself a score ``(obs, act_a) -> (n,)``."""
    return lambda obs, act_a: np.mean([s(obs, act_a) for s in scores], axis=0)


def resolve_uncertainty(model: World, penalty: str | Uncertainty | None, transition: Transition | None
                        ) -> Uncertainty | None:
    """The score ``make_vec_env(penalty=...)`` names: ``None``, a callable ``(obs, act_a) -> (n,)``, ``"ensemble"``
    (an :class:`~sb3_demer.ensemble.Ensemble`'s disagreement), ``"discriminator"`` (the discriminator score) or
    ``"support"`` (:class:`PlatformSupport`; an ensemble's: the members' mean)."""
    if penalty is None or callable(penalty):
        return penalty
    if penalty == "ensemble":
        if not isinstance(model, MemberWorlds):
            raise ValueError(f"penalty: 'ensemble' needs an Ensemble of reconstructions, found {type(model).__name__} "
                             "(build one with sb3_demer.Ensemble, or use penalty='discriminator')")
        return EnsembleDisagreement(model, transition)
    if penalty == "support":
        if isinstance(model, MemberWorlds):  # an ensemble: the members' mean
            return mean_score([PlatformSupport(m) for m in model.members])
        return PlatformSupport(model)
    if penalty == "discriminator":
        if not isinstance(model, DiscriminatorHolder):
            raise ValueError(f"penalty: 'discriminator' needs the reconstruction that holds the discriminator "
                             f"(DEMER, MAIL: model.make_vec_env), found {type(model).__name__}")
        return model.discriminator_score()
    raise ValueError(f"penalty: expected None, a callable (obs, act_a) -> (n,) or one of {list(PENALTIES)}, "
                     f"found {penalty!r}")


def lower_bound_return(policy: Any, worlds: Sequence[World], reward_fn: Callable, init_obs: np.ndarray,
                       lengths: np.ndarray, transition: Transition, seed: int = 0) -> tuple[float, list[float]]:
    """The policy's smallest mean return over ``worlds`` (each evaluated from the same start states), and all of them.

    :param worlds: validation worlds: an ensemble's members, a reconstruction from held-out logs, ...
    """
    from sb3_demer.evaluation.metrics import policy_return

    returns = [policy_return(w, policy, reward_fn, init_obs, lengths, transition, seed=seed) for w in worlds]
    return float(min(returns)), returns


def select_penalty_coef(policies: Mapping[float, Any], worlds: Sequence[World], reward_fn: Callable,
                        init_obs: np.ndarray, lengths: np.ndarray, transition: Transition,
                        seed: int = 0) -> tuple[float, dict[float, dict[str, Any]]]:
    """The penalty weight whose policy has the highest lower-bound return over ``worlds`` (no true world needed).

    A policy that exploits one member's error scores well in that member only; its minimum over the members is low.

    :param policies: ``{penalty_coef: policy trained with it}`` (include ``0.0`` for the unpenalised policy)
    :return: ``(best coefficient, {coefficient: {"lower_bound": ..., "returns": [...]}})``
    """
    if not policies:
        raise ValueError("policies: expected at least one candidate, found none")
    if not worlds:
        raise ValueError("worlds: expected at least one validation world, found none")
    scores = {}
    for coef, policy in policies.items():
        low, returns = lower_bound_return(policy, worlds, reward_fn, init_obs, lengths, transition, seed)
        scores[float(coef)] = {"lower_bound": low, "returns": returns}
    best = max(scores, key=lambda c: scores[c]["lower_bound"])
    return best, scores


__all__ = ["PENALTIES", "BehaviourSupport", "DiscriminatorScore", "EnsembleDisagreement", "PlatformSupport",
           "lower_bound_return", "mean_score", "resolve_uncertainty", "select_penalty_coef"]
