"""Train a new platform policy in a rebuilt (or the true) world with any SB3 algorithm, and deploy it.

The user's goal 2: once a world is reconstructed, ``train_platform_policy`` trains the platform on it and returns a
:class:`PlatformPolicy`, a batched ``obs -> act_a`` callable in raw units that can be evaluated in another world
(:func:`~sb3_demer.evaluation.metrics.policy_return`), A/B-tested, saved and loaded.

.. code-block:: python

    venv = demer.make_vec_env(n_envs=256, reward_fn=platform_reward, seed=0)
    policy = train_platform_policy(venv, algo="PPO", total_timesteps=200_000, seed=0)
    actions = policy(obs)                      # (n, act_a_dim), raw units
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize

from wrappers.common import category_counts, is_discrete, to_features
from wrappers.rescale import VecRescaleAction, VecResidualAction, around_base, from_unit

#: PPO settings for short-horizon platform problems, over SB3's defaults (``algo_kwargs`` overrides them).
PLATFORM_DEFAULTS: dict[str, dict[str, Any]] = {
    "PPO": {"n_steps": 32, "batch_size": 1024, "n_epochs": 10, "learning_rate": 3e-4, "gamma": 0.95},
    "TRPO": {"n_steps": 32, "gamma": 0.95},
    "A2C": {"n_steps": 16, "gamma": 0.95},
}


class WorldInfoLogger(BaseCallback):
    """Logs what a rebuilt world reports in its steps' ``info`` to TensorBoard, once per rollout.

    ``world/action_clipped_rate`` (share of steps whose action was outside the action box and clipped) and, in a
    penalised world, ``penalty/uncertainty_mean``, ``penalty/uncertainty_max``, ``penalty/penalty_mean`` (the reward
    subtracted per step) and ``penalty/halt_rate`` (halted trajectories per step).  :func:`train_platform_policy`
    adds it for a :class:`~sb3_demer.reconstructed_env.ReconstructedVecEnv`.
    """

    def __init__(self) -> None:
        super().__init__()
        self._reset()

    def _reset(self) -> None:
        self._u: list[float] = []
        self._p: list[float] = []
        self._halts = self._clipped = self._steps = 0

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            self._steps += 1
            self._clipped += bool(info.get("action_clipped", False))
            if "uncertainty" in info:
                self._u.append(info["uncertainty"])
                self._p.append(info["penalty"])
                self._halts += bool(info.get("halted", False))
        return True

    def _on_rollout_end(self) -> None:
        if self._steps:
            self.logger.record("world/action_clipped_rate", self._clipped / self._steps)
        if self._u:
            self.logger.record("penalty/uncertainty_mean", float(np.mean(self._u)))
            self.logger.record("penalty/uncertainty_max", float(np.max(self._u)))
            self.logger.record("penalty/penalty_mean", float(np.mean(self._p)))
            self.logger.record("penalty/halt_rate", self._halts / len(self._u))
        self._reset()


class PlatformPolicy:
    """A trained platform policy: raw observations ``(n, obs_dim)`` -> raw platform actions ``(n, act_a_dim)``.

    It applies the observation normalisation the agent was trained with, acts deterministically (the mean action)
    and maps the agent's ``[-1, 1]`` actions onto the world's action box (a discrete agent's actions are the
    world's categories as they are).

    :param model: the SB3 agent
    :param obs_mean: observation mean of the training ``VecNormalize``
    :param obs_var: its variance
    :param low: lower bounds of the action box (raw units); ``None`` for a discrete action space (the agent's
        actions are the categories)
    :param high: upper bounds (``None`` likewise)
    :param clip_obs: ``VecNormalize.clip_obs``
    :param epsilon: ``VecNormalize.epsilon``
    :param base_policy: for a residual policy, the base ``obs -> actions`` it adjusts (``None``: the agent's
        actions span the whole box)
    :param residual_scale: the largest adjustment of the base action per dimension
    """

    def __init__(self, model: BaseAlgorithm, obs_mean: np.ndarray, obs_var: np.ndarray, low: np.ndarray,
                 high: np.ndarray, clip_obs: float = 10.0, epsilon: float = 1e-8, base_policy: Any = None,
                 residual_scale: Any = None) -> None:
        self.model = model
        self.base_policy = base_policy
        self.residual_scale = None if residual_scale is None else np.asarray(residual_scale, np.float64)
        self.obs_mean, self.obs_var = np.asarray(obs_mean, np.float64), np.asarray(obs_var, np.float64)
        self.low = None if low is None else np.asarray(low, np.float64)
        self.high = None if high is None else np.asarray(high, np.float64)
        self.clip_obs, self.epsilon = float(clip_obs), float(epsilon)
        #: the verdict of a :class:`~sb3_demer.certificate.Certifier` (``train_platform_policy(certify=...)``), as
        #: its dict; saved with the policy
        self.certificate: dict[str, Any] | None = None

    def __call__(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Raw platform actions ``(n, act_a_dim)`` for raw observations ``(n, obs_dim)`` (the mean action)."""
        obs = np.asarray(obs, np.float64)
        if obs.ndim != 2 or obs.shape[1] != self.obs_mean.shape[0]:
            raise ValueError(f"obs: expected shape (n, {self.obs_mean.shape[0]}), found {obs.shape}")
        x = np.clip((obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon), -self.clip_obs, self.clip_obs)
        action, _ = self.model.predict(x.astype(np.float32), deterministic=deterministic)
        if self.base_policy is not None:
            return around_base(action, self.base_policy(obs), self.residual_scale, self.low, self.high)
        if self.low is None:  # discrete: the categories, one row per observation
            return np.asarray(action, np.float32).reshape(obs.shape[0], -1)
        return from_unit(action, self.low, self.high)

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """SB3's ``predict``, so ``evaluate_policy`` and ``EvalCallback`` take the policy (raw units).

        :param observation: one raw observation ``(obs_dim,)`` or a batch ``(n, obs_dim)``
        :param deterministic: the mean action; otherwise a sample of the agent's distribution
        :return: ``(actions, state)``: one action for one observation, a batch for a batch; ``state`` passed through
        """
        obs = np.asarray(observation, np.float64)
        actions = self(obs[None] if obs.ndim == 1 else obs, deterministic=deterministic)
        return (actions[0] if obs.ndim == 1 else actions), state

    def save(self, path: str | os.PathLike) -> None:
        """One zip: the SB3 agent's own zip and the normalisation/bounds as JSON."""
        path = os.fspath(path)
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        agent = path + ".agent.zip"
        self.model.save(agent)
        meta = {"algo": type(self.model).__name__, "obs_mean": self.obs_mean.tolist(), "obs_var": self.obs_var.tolist(),
                "low": None if self.low is None else self.low.tolist(),
                "high": None if self.high is None else self.high.tolist(), "clip_obs": self.clip_obs, "epsilon": self.epsilon,
                "base_policy": _qualname(self.base_policy),
                "residual_scale": None if self.residual_scale is None else self.residual_scale.tolist(),
                "certificate": self.certificate}
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr("platform_policy.json", json.dumps(meta))
            zf.write(agent, "agent.zip")
        os.remove(agent)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str = "auto", base_policy: Any = None) -> PlatformPolicy:
        """Read a policy written by :meth:`save`.

        :param base_policy: a residual policy's base, which the file names but does not hold (nothing in the file
            is imported or run); it must be the function of that name
        """
        import io

        from sb3_demer.config import resolve_algo

        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"path: no such file {path!r}")
        with zipfile.ZipFile(path) as zf:
            if "platform_policy.json" not in zf.namelist():
                raise ValueError(f"path: {path!r} is not a platform policy (no platform_policy.json)")
            meta = json.loads(zf.read("platform_policy.json"))
            agent = io.BytesIO(zf.read("agent.zip"))
        expected = meta.get("base_policy")
        if expected != _qualname(base_policy):
            raise ValueError(f"base_policy: expected {expected or 'None'} (the base this policy adjusts), found "
                             f"{_qualname(base_policy) or 'None'}")
        model = resolve_algo(meta["algo"])[1].load(agent, device=device)
        policy = cls(model, meta["obs_mean"], meta["obs_var"], meta["low"], meta["high"], meta["clip_obs"],
                     meta["epsilon"], base_policy, meta.get("residual_scale"))
        policy.certificate = meta.get("certificate")
        return policy


def _qualname(fn: Any) -> str | None:
    """``module:name`` of a function (``None`` for ``None``)."""
    if fn is None:
        return None
    return f"{getattr(fn, '__module__', '?')}:{getattr(fn, '__qualname__', type(fn).__qualname__)}"


def behaviour_clone(policy: Any, obs: np.ndarray, actions: np.ndarray, n_epochs: int = 20, batch_size: int = 256,
                    learning_rate: float = 1e-3, seed: int = 0) -> float:
    """Maximum-likelihood fit of an SB3 policy's actor (and its action spread) to ``(obs, actions)`` pairs in the
    agent's own units (normalised observations, actions in ``[-1, 1]``); the critic is left alone. The warm start's
    fit (:func:`~sb3_demer.training.likelihood.fit_actors`) applied to a platform agent.

    :return: the last minibatch's negative log-likelihood
    """
    import torch as th

    from sb3_demer.training.likelihood import fit_actors

    x = np.asarray(obs, np.float32)
    if is_discrete(policy.action_space):  # categories, scored one-hot
        y = to_features(policy.action_space, actions)
    else:
        y = np.clip(np.asarray(actions, np.float32), -1.0, 1.0)
    losses = fit_actors({"platform": ("a", policy)}, (x, y, np.zeros((x.shape[0], 0), np.float32)), 0, n_epochs,
                        batch_size, learning_rate, th.Generator().manual_seed(seed), policy.device)
    return losses["platform"]


class BehaviourRegulariser(BaseCallback):
    """Behaviour-regularised policy search: after every policy update, ``steps`` Adam steps on the logged actions'
    negative log-likelihood under the agent's policy (its actor only), at the logged states.

    The proximal form of a behaviour-cloning term in the objective, as TD3+BC adds one for model-free offline RL,
    for any SB3 algorithm (TRPO's natural-gradient step has no place for an extra loss term): the policy improves
    on the rebuilt world's reward but is pulled back towards what the logs show wherever it drifts away from it.
    ``steps x learning_rate`` is its weight.  ``train_platform_policy(behaviour=...)`` adds it.

    :param obs: logged states ``(n, obs_dim)``, raw units (normalised with the agent's running statistics each time)
    :param actions: the logged actions in the agent's units (``[-1, 1]``; categories for a discrete platform, scored
        one-hot as :func:`behaviour_clone` does)
    :param steps: Adam steps after each update
    :param learning_rate: their step size
    :param batch_size: logged pairs per step
    :param seed: seed of the minibatches
    """

    def __init__(self, obs: np.ndarray, actions: np.ndarray, steps: int = 5, learning_rate: float = 1e-3,
                 batch_size: int = 256, seed: int = 0) -> None:
        super().__init__()
        if steps < 1 or not learning_rate > 0:
            raise ValueError(f"behaviour_steps, behaviour_lr: expected >= 1 and > 0, found {steps}, {learning_rate}")
        self.obs, self.actions = np.asarray(obs, np.float64), actions
        self.steps, self.learning_rate, self.batch_size = int(steps), float(learning_rate), int(batch_size)
        self.rng = np.random.default_rng(seed)
        self.last_nll = float("nan")

    def _on_training_start(self) -> None:
        import torch as th

        from sb3_demer.training.likelihood import actor_parameters

        self.optimizer = th.optim.Adam(actor_parameters(self.model.policy), lr=self.learning_rate)
        self._updates_seen = 0
        if is_discrete(self.model.policy.action_space):
            self.actions = to_features(self.model.policy.action_space, self.actions)

    def _on_rollout_start(self) -> None:
        import torch as th

        from sb3_demer.training.likelihood import nll

        if self.model._n_updates == self._updates_seen:  # no policy update since the last pull (the first rollout)
            return
        self._updates_seen = self.model._n_updates
        policy, norm = self.model.policy, self.model.get_vec_normalize_env()
        x = norm.normalize_obs(self.obs) if norm is not None else self.obs
        x, y = th.as_tensor(np.asarray(x, np.float32)), th.as_tensor(np.asarray(self.actions, np.float32))
        for _ in range(self.steps):
            idx = th.as_tensor(self.rng.integers(0, x.shape[0], min(self.batch_size, x.shape[0])))
            loss = nll(policy, "a", x[idx].to(policy.device), y[idx].to(policy.device), y[idx].to(policy.device), 0)
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            self.last_nll = loss.item()
        self.logger.record("behaviour/nll", self.last_nll)

    def _on_step(self) -> bool:
        return True


def _agent_units(rescaled: Any, discrete: bool, base_policy: Any, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """Logged raw actions in the agent's units: ``[-1, 1]`` over the box, the adjustment of ``base_policy``, or the
    categories of a discrete platform (what :func:`behaviour_clone` and :class:`BehaviourRegulariser` fit)."""
    if discrete:
        return act
    if base_policy is not None:
        unit = (act - np.asarray(base_policy(obs), np.float64)) / rescaled.scale
    else:
        unit = 2.0 * (act - rescaled.low) / (rescaled.high - rescaled.low) - 1.0
    return np.clip(unit, -1.0, 1.0).astype(np.float32)


def _logged_pairs(name: str, pairs: Any, act_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Logged ``(obs, act_a)`` checked: two ``(n, dim)`` arrays of one length, ``act_dim`` action columns."""
    obs, act = (np.asarray(x, np.float64) for x in pairs)
    if obs.ndim != 2 or act.ndim != 2 or obs.shape[0] != act.shape[0] or act.shape[1] != act_dim:
        raise ValueError(f"{name}: expected (obs (n, obs_dim), act_a (n, {act_dim})), found shapes {obs.shape}, "
                         f"{act.shape}")
    return obs, act


def train_platform_policy(venv: VecEnv, algo: str | type = "PPO", total_timesteps: int = 200_000,
                          seed: int | None = None, tensorboard_log: str | None = None, tb_log_name: str = "platform",
                          callback: Any = None, progress_bar: bool = False, policy_kwargs: dict[str, Any] | None = None,
                          algo_kwargs: dict[str, Any] | None = None, base_policy: Any = None,
                          residual_scale: Any = None, verbose: int = 0,
                          warm_start: tuple[np.ndarray, np.ndarray] | None = None,
                          warm_start_epochs: int = 20, behaviour: tuple[np.ndarray, np.ndarray] | None = None,
                          behaviour_steps: int = 5, behaviour_lr: float = 1e-3,
                          certify: Callable[[PlatformPolicy], Any] | None = None) -> PlatformPolicy:
    """Train a platform policy with an SB3 algorithm in a world with a bounded ``Box`` or a discrete action space.

    The agent acts in ``[-1, 1]`` (:class:`~wrappers.rescale.VecRescaleAction`; in a discrete space (``Discrete``,
    ``MultiDiscrete``, ``MultiBinary``) it picks the categories itself), sees normalised observations and
    rewards (``VecNormalize``); episode returns are logged in raw units (``VecMonitor``: ``rollout/ep_rew_mean``).

    :param venv: the world, e.g. ``model.make_vec_env(...)`` (its clipped actions and, with a ``penalty``, its
        uncertainty are logged under ``world/`` and ``penalty/``: :class:`WorldInfoLogger`) or a ``ReconstructedVecEnv`` on a true response
    :param algo: ``"PPO"``, ``"TRPO"``, ``"A2C"`` or an SB3 algorithm class
    :param total_timesteps: environment steps
    :param algo_kwargs: over :data:`PLATFORM_DEFAULTS`
    :param base_policy: make a *residual* policy: the agent's ``[-1, 1]`` actions adjust this batched
        ``obs -> actions`` (e.g. the existing policy) by at most ``residual_scale``
        (:class:`~wrappers.rescale.VecResidualAction`), keeping it near the programs the logs contain
    :param residual_scale: largest adjustment per action dimension (required with ``base_policy``)
    :param warm_start: logged ``(obs, act_a)`` (raw units, ``(n, dim)`` each): before the RL training the agent's
        observation normaliser is set to the logged states' statistics and its actor is fitted to the logged
        programs by maximum likelihood (:func:`behaviour_clone`, ``warm_start_epochs`` epochs), so that it starts
        as the logged policy (a residual agent: as its logged adjustment of ``base_policy``)
    :param behaviour: logged ``(obs, act_a)`` (raw units): behaviour-regularised search, ``behaviour_steps`` Adam
        steps of size ``behaviour_lr`` on their negative log-likelihood after every update
        (:class:`BehaviourRegulariser`; logged as ``behaviour/nll``)
    :param certify: a :class:`~sb3_demer.certificate.Certifier` (any ``policy -> Certificate``): the trained policy
        is checked against the logged one before it is returned; the verdict is in ``policy.certificate`` (a dict:
        ``deploy``, ``reason``, ``certified_value``, ...), logged as ``certificate/*`` and saved with the policy
    :return: the trained :class:`PlatformPolicy`
    """
    from sb3_demer.config import resolve_algo
    from sb3_demer.reconstructed_env import ReconstructedVecEnv

    if total_timesteps < 1:
        raise ValueError(f"total_timesteps: expected >= 1, found {total_timesteps}")
    name, algo_class = resolve_algo(algo)
    kwargs = {**PLATFORM_DEFAULTS.get(name, {}), **(algo_kwargs or {})}
    if "batch_size" in kwargs:
        kwargs["batch_size"] = min(kwargs["batch_size"], kwargs.get("n_steps", 2048) * venv.num_envs)
    discrete = is_discrete(venv.action_space)
    if base_policy is not None:
        if discrete:
            raise ValueError(f"base_policy: a residual policy adjusts continuous programs; this world's platform "
                             f"actions are {venv.action_space}")
        if residual_scale is None:
            raise ValueError("residual_scale: expected the largest adjustment per action dimension, found None")
        rescaled: Any = VecResidualAction(venv, base_policy, residual_scale)
    else:
        rescaled = venv if discrete else VecRescaleAction(venv)  # a discrete agent acts in the world's own space
    env = VecNormalize(VecMonitor(rescaled), norm_obs=True, norm_reward=True, gamma=kwargs.get("gamma", 0.99))
    model = algo_class("MlpPolicy", env, seed=seed, tensorboard_log=tensorboard_log, policy_kwargs=policy_kwargs,
                       verbose=verbose, **kwargs)
    act_dim = category_counts(venv.action_space).size if discrete else rescaled.low.shape[0]
    logged = {name: _logged_pairs(name, pairs, act_dim) for name, pairs in (("warm_start", warm_start),
                                                                          ("behaviour", behaviour)) if pairs is not None}
    if "warm_start" in logged:
        obs, act = logged["warm_start"]
        env.obs_rms.mean, env.obs_rms.var, env.obs_rms.count = obs.mean(0), obs.var(0), float(obs.shape[0])
        x = np.clip((obs - env.obs_rms.mean) / np.sqrt(env.obs_rms.var + env.epsilon), -env.clip_obs, env.clip_obs)
        behaviour_clone(model.policy, x, _agent_units(rescaled, discrete, base_policy, obs, act), warm_start_epochs,
                        seed=seed or 0)
    extra: list[BaseCallback] = [WorldInfoLogger()] if isinstance(venv, ReconstructedVecEnv) else []
    if "behaviour" in logged:
        obs, act = logged["behaviour"]
        extra.append(BehaviourRegulariser(obs, _agent_units(rescaled, discrete, base_policy, obs, act),
                                          behaviour_steps, behaviour_lr, seed=seed or 0))
    if extra:  # what the world reports per step (clipping, uncertainty) in TensorBoard; the behaviour term
        user = [] if callback is None else list(callback) if isinstance(callback, list) else [callback]
        callback = CallbackList(extra + [c if isinstance(c, BaseCallback) else ConvertCallback(c) for c in user])
    model.learn(total_timesteps, callback=callback, tb_log_name=tb_log_name, progress_bar=progress_bar)
    low, high = (None, None) if discrete else (rescaled.low, rescaled.high)
    policy = PlatformPolicy(model, env.obs_rms.mean, env.obs_rms.var, low, high, env.clip_obs, env.epsilon,
                            base_policy, None if base_policy is None else rescaled.scale)
    if certify is not None:
        verdict = certify(policy)
        policy.certificate = verdict.to_dict() if hasattr(verdict, "to_dict") else dict(verdict)
        model.logger.record("certificate/deploy", float(policy.certificate["deploy"]))
        if policy.certificate.get("certified_value") is not None:
            model.logger.record("certificate/certified_value", policy.certificate["certified_value"])
        model.logger.record("certificate/logged_value", policy.certificate["logged_value"]["mean"])
        model.logger.dump(model.num_timesteps)
    return policy
