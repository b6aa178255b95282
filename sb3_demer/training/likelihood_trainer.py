"""Maximum marginal likelihood of the logs, with no simulation: the fast way to DEMER's best measured worlds.

:class:`LikelihoodTrainer` fits a world's networks -- ``pi_a(a_A | o_A)`` and the confounder embedded policy
``pi_hb = pi_b o pi_h`` -- by minibatch Adam on the logged data's negative log-likelihood, the hidden action
integrated out by Monte Carlo (:func:`~sb3_demer.training.likelihood.marginal_nll`; with a hidden memory, the
episodes' likelihood by a particle filter, :func:`~sb3_demer.training.likelihood.sequence_nll`).  It holds out
part of the training episodes, keeps each network's parameters with the best held-out likelihood and stops a
network after ``patience`` epochs without improvement.  It builds no SB3 algorithm, simulator, critic or
discriminator: what the adversarial trainer does with ``adversarial_updates=False`` (its likelihood term alone)
at the cost of a few epochs over the logs.

In a deconfounding world (``WorldConfig.deconfound``) the hidden state is drawn before the platform acts and the
model of the logged platform policy reads it: ``pi_a`` is then fitted together with ``pi_hb`` to the episodes' joint
likelihood of both logged actions (one particle filter weighs the particles by both), so the hidden state is
identified from what the logged policy did as well as from the responses.

The same loop with one network and no hidden action is behaviour cloning: SUP's
:class:`~sb3_demer.training.bc.BehaviourCloningTrainer` is this class under SUP's names.

Like the adversarial trainer it logs to TensorBoard, takes SB3 callbacks (``on_step`` once per epoch), shows a
progress bar over the logged samples processed, writes resumable checkpoints and continues from them bit for bit.
"""

from __future__ import annotations

import copy
import os
import time
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from torch import nn

from sb3_demer.aimed import find_aimed_actions
from sb3_demer.config import ACTIVATIONS, LikelihoodConfig, WorldConfig
from sb3_demer.data import TrajectoryDataset
from sb3_demer.exogenous import read_exogenous
from sb3_demer.progress import progress_bar as progress_bar_for
from sb3_demer.serialization import SavedFile
from sb3_demer.training import checkpoint
from sb3_demer.training.base import TrainerBase, check_transition, torch_threads
from sb3_demer.training.likelihood import (
    actor_parameters,
    minibatches,
    nll,
    normalised_episodes,
    normalised_steps,
    validation_nll,
)
from sb3_demer.training.posterior import HiddenPosterior
from sb3_demer.training.types import type_warm_start
from sb3_demer.world import ReconstructedWorld
from wrappers.common import Transition


def _steps_where(steps: tuple[th.Tensor, ...], data: TrajectoryDataset, where: np.ndarray | None,
                 device: th.device) -> tuple[th.Tensor, ...]:
    """The rows of ``data``'s valid steps ``steps`` where ``where`` ``(n_episodes, horizon)`` holds (all: ``None``)."""
    if where is None:
        return steps
    rows = th.as_tensor(where[data.mask], device=device)
    return tuple(x[rows] for x in steps)


def _check_aimed_component(world_config: WorldConfig, config: Any) -> None:
    """``config.aimed_component`` names the components of a deconfounding world's mixture of two Gaussians: refused
    for any other world, before the detector runs."""
    if getattr(config, "aimed_component", False) and not (
            world_config.deconfound and world_config.hidden_memory and world_config.platform_components == 2):
        raise ValueError(f"aimed_component: names the components of a deconfounding world's mixture of two "
                         f"Gaussians, expected deconfound=True, hidden_memory=True and platform_components=2, found "
                         f"deconfound={world_config.deconfound}, hidden_memory={world_config.hidden_memory}, "
                         f"platform_components={world_config.platform_components}")


class LikelihoodTrainer(TrainerBase):
    """Fits a world's ``pi_hb`` (and ``pi_a``) by maximum marginal likelihood with a held-out early stop.

    :param data: logged episodes
    :param transition: the predefined transition (checked here; used when the world is simulated)
    :param world_config: the networks (any method's: DEMER's hidden action and memory, MAIL's, GAIL's)
    :param config: split, patience, minibatches, learning rate, Monte-Carlo draws, seed
    :param init: a saved file to continue from (its weights, optimisers and counters)
    :param kwargs: ``tensorboard_log``, ``device``, ``verbose``, ``n_threads`` (see :class:`TrainerBase`)
    """

    #: what a saved file records as ``training.kind``, and the configuration class it holds
    kind: ClassVar[str] = "likelihood"
    config_class: ClassVar[type] = LikelihoodConfig
    #: TensorBoard group
    log_prefix: ClassVar[str] = "likelihood"

    def __init__(self, data: TrajectoryDataset, transition: Transition, world_config: WorldConfig, config: Any,
                 init: SavedFile | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        check_transition(data, transition)
        _check_aimed_component(world_config, config)
        self.data, self.world_config, self.config = data, world_config, config
        spec = data.spec().with_act_b_margin(world_config.act_b_margin)
        self.world = ReconstructedWorld.build(spec, world_config, transition, config.learning_rate, config.seed,
                                              self.device)
        read = read_exogenous(self.world, data)
        if read is not None and self.verbose:
            print(f"response_obs='exogenous': pi_h and pi_b read the observation columns {np.flatnonzero(read).tolist()}")
        self.policies = {"pi_hb": ("hb", self.world.joint_policy)}
        #: a deconfounding world's pi_a reads the hidden state: it is fitted with pi_hb, to the episodes' likelihood
        #: of both logged actions, and kept with it
        self._platform = self.world.platform_policy if world_config.deconfound else None
        self._proposal = self._build_proposal(spec, world_config, config)
        joint = [m for m in (self.world.joint_policy, self._platform, self._proposal) if m is not None]
        self._kept: dict[str, nn.Module] = {"pi_hb": joint[0] if len(joint) == 1 else nn.ModuleList(joint)}
        if self._platform is None and self.world.platform_policy is not None:
            self.policies["pi_a"] = ("a", self.world.platform_policy)
            self._kept["pi_a"] = self.world.platform_policy
        self.optimizers = {name: th.optim.Adam(actor_parameters(self._kept[name]), lr=config.learning_rate)
                           for name in self.policies}
        decay = getattr(config, "lr_decay", 1.0)  # SUP's BCConfig keeps a constant rate
        self.schedulers = {} if decay == 1.0 else {
            name: th.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=decay, patience=config.lr_patience,
                                                          threshold=1e-6, threshold_mode="abs")
            for name, opt in self.optimizers.items()}
        seed = config.seed
        #: one generator per network (minibatches and noise), so that one network's early stop leaves the others'
        #: random streams as they were
        self.generators = {name: th.Generator().manual_seed((0 if seed is None else seed) + i)
                           for i, name in enumerate(self.policies)}
        fit_idx, val_idx = data.split_index(config.val_fraction, seed=seed)
        fit, val = data.subset(fit_idx), data.subset(val_idx)
        to_t = lambda d: tuple(th.as_tensor(x, device=self.device) for x in normalised_steps(spec, d))  # noqa: E731
        self._fit, self._val = to_t(fit), to_t(val)
        #: the detector of the aimed steps (``response_steps="unaimed"`` or ``"pinned"``), else None
        counts, pinned, self.aimed = self._response_steps(data, config)
        fit_counts, val_counts = (None, None) if counts is None else (counts[fit_idx], counts[val_idx])
        fit_pinned, val_pinned = (None, None) if pinned is None else (pinned[fit_idx], pinned[val_idx])
        #: the response's logged steps (all of them unless ``response_steps="unaimed"``)
        self._fit_b, self._val_b = (_steps_where(self._fit, fit, fit_counts, self.device),
                                    _steps_where(self._val, val, val_counts, self.device))
        memory = world_config.hidden_memory  # pi_hb's likelihood is then that of whole episodes
        fit_labels, val_labels = self._components(config, fit_idx, val_idx)
        draws = config.centre_draws if getattr(config, "response_steps", "all") == "deviation" else 0
        fit_episodes = (normalised_episodes(spec, fit, self.device, fit_counts, fit_labels, fit_pinned, draws)
                        if memory else None)
        self._fit_episodes = fit_episodes
        if world_config.hidden_types and fit.n_episodes < world_config.hidden_types:
            raise ValueError(f"hidden_types: the types start from a clustering of the training episodes: expected at "
                             f"least {world_config.hidden_types} of them after the held-out split, found "
                             f"{fit.n_episodes}")
        self._val_episodes = (normalised_episodes(spec, val, self.device, val_counts, val_labels, val_pinned, draws)
                              if memory else None)
        n_samples = getattr(config, "n_samples", 1)
        self._batches = {name: minibatches(name, role, policy, self._fit if role == "a" else self._fit_b, fit_episodes,
                                           config.batch_size, self.world.hidden_dim, n_samples, self.generators[name],
                                           self._platform if role == "hb" else None,
                                           self._proposal if role == "hb" else None)
                         for name, (role, policy) in self.policies.items()}
        self.num_timesteps, self.n_epochs_trained = 0, 0
        self.best_val_nll = float("inf")  # pi_hb's, the response model's
        if init is not None:
            self._load_training_state(init)

    def _response_steps(self, data: TrajectoryDataset, config: Any
                        ) -> tuple[np.ndarray | None, np.ndarray | None, Any]:
        """``(steps, pinned, detector)`` for ``config.response_steps``: where the response is fitted and where its
        fit reaches the hidden state only, each ``(n_episodes, horizon)`` booleans of ``data`` or ``None`` (every
        step; none), and the :class:`~sb3_demer.aimed.AimedActions` that found the aimed steps (``None`` with
        ``"all"``)."""
        steps = getattr(config, "response_steps", "all")
        if steps == "all":
            return None, None, None
        pins = steps in ("pinned", "deviation")
        if pins and not self.world_config.hidden_memory:  # WorldConfig: a memory has hidden_dim > 0
            raise ValueError(f"response_steps: {steps!r} leaves the aimed steps' responses to a persistent hidden "
                             f"state, expected a world with hidden_memory=True and hidden_dim > 0, found "
                             f"hidden_memory={self.world_config.hidden_memory}, "
                             f"hidden_dim={self.world_config.hidden_dim}")
        if steps == "deviation":
            self._check_deviation(data)
        aimed = find_aimed_actions(data, seed=0 if config.seed is None else config.seed)
        if self.verbose:
            print(f"response_steps={steps!r}: {aimed}")
        if pins:
            return None, aimed.logged, aimed  # normalised_episodes masks the padding
        counts = data.mask & ~aimed.logged
        if not counts.any():
            raise ValueError(f"response_steps: every logged step's action is aimed ({aimed}): no step is left to fit "
                             f"the response on; use response_steps='all' or 'pinned'")
        return counts, None, aimed

    def _check_deviation(self, data: TrajectoryDataset) -> None:
        """Refuse ``response_steps="deviation"`` where its centre is not defined: without a kept hidden state (the
        new users are drawn at an episode's first step) or with a response that is neither Bernoulli nor Gaussian."""
        if not self.world_config.episode_latent:
            raise ValueError("response_steps: 'deviation' centres the aimed steps' gradient on new users' kept hidden "
                             "state, expected a world with episode_latent > 0, found episode_latent=0")
        space = data.spec().act_b_space
        if space is not None and not isinstance(space, spaces.MultiBinary):
            raise ValueError(f"response_steps: 'deviation' needs a Bernoulli (MultiBinary) or Gaussian (Box) response "
                             f"a_B, found act_b_space={space}")

    def _components(self, config: Any, fit_idx: np.ndarray, val_idx: np.ndarray
                    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The logged actions' components of the mixture model of the logged policy, ``(n_episodes, horizon)`` for
        the training and the held-out episodes (``config.aimed_component``: 1 at the steps found aimed, 0 at the
        others), or ``(None, None)``."""
        if not getattr(config, "aimed_component", False):
            return None, None
        aimed = self.aimed.logged.astype(np.int64)
        return aimed[fit_idx], aimed[val_idx]

    def _build_proposal(self, spec: Any, world_config: WorldConfig, config: Any) -> HiddenPosterior | None:
        """The learned proposal of the hidden action's draws (``config.posterior``: the particle filter's with a hidden
        memory, the importance-weighted bound's without), or ``None``."""
        posterior = getattr(config, "posterior", False)
        if world_config.hidden_types:  # the likelihood sums over the types: nothing to propose
            if posterior:
                raise ValueError(f"posterior: a world of hidden_types={world_config.hidden_types} sums its likelihood "
                                 "over the types exactly; a learned posterior has nothing to propose (leave it None)")
            return None
        if not (world_config.deconfound if posterior is None else posterior):
            return None
        if world_config.hidden_dim == 0:
            raise ValueError("posterior: a learned posterior proposes the hidden action's draws; it needs a hidden "
                             "confounder, found hidden_dim=0")
        return HiddenPosterior(spec.obs_dim + spec.act_a_width, spec.act_b_width, world_config.memory_dim,
                               world_config.hidden_dim, list(world_config.net_arch),
                               getattr(nn, ACTIVATIONS[world_config.activation_fn])).to(self.device)

    # ------------------------------------------------------------------ names
    @property
    def steps_per_iteration(self) -> int:
        """Logged samples of one epoch (what one pass over the training split adds to ``num_timesteps``)."""
        return int(self._fit[0].shape[0])

    def _key(self, name: str, what: str) -> str:
        """TensorBoard key of a quantity of network ``name`` (``<group>/<what>`` when there is only one network)."""
        return f"{self.log_prefix}/{what}" if len(self.policies) == 1 else f"{self.log_prefix}/{name}_{what}"

    def _optimizer_name(self, name: str) -> str:
        return f"likelihood_optimizer_{name}"

    def settings(self) -> dict[str, Any]:
        return {**self.world_config.to_dict(), **self.config.to_dict()}

    def _saved_settings(self, saved: SavedFile) -> dict[str, Any]:
        return {**WorldConfig.from_dict(saved.meta["world"]).to_dict(),
                **self.config_class.from_dict(saved.meta["training"]["config"]).to_dict()}

    # ------------------------------------------------------------------ held-out score
    def _val_nll(self, name: str) -> float:
        """Network ``name``'s mean negative log-likelihood per held-out step, with fixed noise (so epochs compare)."""
        role, policy = self.policies[name]
        seed = 0 if self.config.seed is None else self.config.seed + 1
        if role == "a":
            with th.no_grad():
                return nll(policy, "a", *self._val, 0).item()
        samples = self._val_episodes if self._val_episodes is not None else self._val_b
        return validation_nll(policy, samples, self.world.hidden_dim, getattr(self.config, "n_samples", 1), seed,
                              platform=self._platform, proposal=self._proposal)

    def _estimate_switch_rate(self, seed: int) -> None:
        """``WorldConfig(latent_switch="auto")``: the world keeps the rate estimated from the training logs by
        :func:`~sb3_demer.start_latents.estimate_switch_rate`, recorded under ``likelihood/latent_switch``."""
        import dataclasses

        from sb3_demer.start_latents import estimate_switch_rate

        rate, _ = estimate_switch_rate(self.world, self.data, seed=seed)
        self.world.config = dataclasses.replace(self.world.config, latent_switch=rate)
        self.logger.record("likelihood/latent_switch", rate)

    # ------------------------------------------------------------------ the loop
    def learn(self, total_timesteps: int, callback: BaseCallback | None = None, log_interval: int = 1,
              tb_log_name: str | None = None, reset_num_timesteps: bool = True, progress_bar: bool = False,
              checkpoint_dir: str | None = None, checkpoint_every: int = 10,
              resume_from: str | os.PathLike | None = None) -> None:
        """Epochs of minibatch Adam until ``total_timesteps`` logged samples are processed or every network has
        gone ``patience`` epochs without a better held-out likelihood; each network's best parameters are kept.

        :param callback: an SB3 callback already initialised; ``on_step`` is called once per epoch
        :param checkpoint_every: epochs between checkpoints (``<checkpoint_dir>/latest.zip``)
        """
        if int(total_timesteps) < 1:
            raise ValueError(f"total_timesteps: expected >= 1, found {total_timesteps}")
        if checkpoint_every < 1:
            raise ValueError(f"checkpoint_every: expected >= 1, found {checkpoint_every}")
        names = list(self.policies)
        if resume_from is None and self.world_config.hidden_types and self.n_epochs_trained == 0:
            self._start_types()  # a fresh world of hidden types
        run: dict[str, Any] = {
            "target": int(total_timesteps), "processed": 0, "epoch": 0, "log_dir": None,
            "stale": dict.fromkeys(names, 0), "best_val": dict.fromkeys(names, float("inf")),
            "best_state": {k: copy.deepcopy(m.state_dict()) for k, m in self._kept.items()}}
        if resume_from is not None:
            run = self._resume(resume_from)
            reset_num_timesteps = False
        elif reset_num_timesteps:
            self.num_timesteps = 0
        self._open_run(tb_log_name or self.world.method, reset_num_timesteps, run["log_dir"])
        if reset_num_timesteps:
            self._log_hparams({**self.settings(), "method": self.world.method}, self._key("pi_hb", "val_nll"))
        if callback is not None:
            callback.on_training_start(locals(), globals())
        cfg, n_steps, t0 = self.config, self.steps_per_iteration, time.perf_counter()
        with torch_threads(self.n_threads), progress_bar_for(run["target"], progress_bar, "sample",
                                                             self.world.method) as bar:
            bar.update(run["processed"])
            while run["processed"] < run["target"]:
                active = [k for k in names if run["stale"][k] < cfg.patience]
                if not active:
                    break
                losses = {k: self._epoch(k) for k in active}
                run["processed"] += n_steps
                run["epoch"] += 1
                self.num_timesteps += n_steps
                bar.update(n_steps)
                for k in active:
                    val_nll = self._val_nll(k)
                    if not np.isfinite(val_nll):
                        raise FloatingPointError(f"{self.world.method}: non-finite held-out NLL of {k} at epoch "
                                                 f"{run['epoch']}")
                    if k in self.schedulers:
                        self.schedulers[k].step(val_nll)
                        self.logger.record(self._key(k, "learning_rate"), self.optimizers[k].param_groups[0]["lr"])
                    if val_nll < run["best_val"][k] - 1e-6:
                        run["best_val"][k], run["stale"][k] = val_nll, 0
                        run["best_state"][k] = copy.deepcopy(self._kept[k].state_dict())
                    else:
                        run["stale"][k] += 1
                    self.logger.record(self._key(k, "train_nll"), losses[k])
                    self.logger.record(self._key(k, "val_nll"), val_nll)
                if log_interval and run["epoch"] % log_interval == 0:
                    self.logger.record(f"{self.log_prefix}/epoch", run["epoch"])
                    self.logger.record("time/seconds", time.perf_counter() - t0)
                    self.logger.dump(self.num_timesteps)
                if checkpoint_dir is not None and run["epoch"] % checkpoint_every == 0:
                    self.save(os.path.join(checkpoint_dir, "latest.zip"), resumable=run)
                if callback is not None:
                    callback.update_locals(locals())
                    if not callback.on_step():
                        break
        for k, module in self._kept.items():
            module.load_state_dict(run["best_state"][k])
        self.best_val_nll, self.n_epochs_trained = run["best_val"]["pi_hb"], run["epoch"]
        if self.world_config.start_latents == "posterior":  # simulated users drawn where the logs put them
            from sb3_demer.start_latents import posterior_paths

            seed = 0 if self.config.seed is None else self.config.seed
            if self.world_config.latent_switch == "auto":
                self._estimate_switch_rate(seed)
            users = posterior_paths(self.world, self.data, seed=seed)
            self.world.start_noise, self.world.start_hidden = users.noise, users.first
        if callback is not None:
            callback.on_training_end()
        if self.logger.name_to_value:  # what callbacks recorded at the end (an empty dump warns on stdout)
            self.logger.dump(self.num_timesteps)

    def _start_types(self) -> None:
        """Start a world of hidden types from a clustering of its training episodes (``config.type_init_epochs``
        epochs of :func:`~sb3_demer.training.types.type_warm_start`), before the exact likelihood's epochs."""
        epochs = getattr(self.config, "type_init_epochs", 0)
        if epochs and self._fit_episodes is not None:
            with torch_threads(self.n_threads):
                type_warm_start(self.world.joint_policy, self._platform, self._fit_episodes, epochs,
                                self.config.batch_size, self.config.learning_rate, self.generators["pi_hb"])

    def _epoch(self, name: str) -> float:
        """One pass of minibatch Adam over the training units of network ``name``; its mean minibatch loss."""
        n, size, batch_nll = self._batches[name]
        opt, losses = self.optimizers[name], []
        self.policies[name][1].set_training_mode(True)  # a centred hidden part centres on the batch and learns its mean
        perm = th.randperm(n, generator=self.generators[name]).to(self.device)
        for i in range(0, n, size):
            loss = batch_nll(perm[i : i + size])
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        return float(np.mean(losses))

    # ------------------------------------------------------------------ saved and checkpoint state
    def save(self, path: str | os.PathLike, resumable: dict[str, Any] | None = None) -> None:
        """The world plus its optimisers and counters; with ``resumable`` (the run's state) a checkpoint."""
        training = {"kind": self.kind, "config": self.config.to_dict(), "num_timesteps": self.num_timesteps,
                    "n_epochs_trained": self.n_epochs_trained, "best_val_nll": self.best_val_nll}
        tensors: dict[str, Any] = {self._optimizer_name(k): opt.state_dict() for k, opt in self.optimizers.items()}
        tensors.update({f"likelihood_scheduler_{k}": sch.state_dict() for k, sch in self.schedulers.items()})
        if self._proposal is not None:
            tensors["likelihood_posterior"] = self._proposal.state_dict()
        arrays, train_json = {}, None
        if resumable is not None:
            state = {**resumable, "log_dir": self.logger.get_dir(),
                     "generator": {k: g.get_state() for k, g in self.generators.items()},
                     "best_state": {k: dict(v) for k, v in resumable["best_state"].items()}}
            train_json, arrays["train_state"], tensors["train_state"] = checkpoint.split(state)
        self.world.num_timesteps = self.num_timesteps
        os.makedirs(os.path.dirname(os.fspath(path)) or ".", exist_ok=True)
        self.world.save(path, training, tensors, arrays, train_json)

    def _resume(self, path: str | os.PathLike) -> dict[str, Any]:
        saved = self._read_checkpoint(path, self.world.method)
        self._load_training_state(saved)
        run = checkpoint.join(saved.train_json, saved.arrays.get("train_state", {}),  # type: ignore[arg-type]
                              saved.tensors.get("train_state", {}))
        generators = run.pop("generator")
        if not isinstance(run["best_val"], dict):  # a SUP checkpoint of the layout with one network
            run.update({key: {"pi_hb": run[key]} for key in ("stale", "best_val", "best_state")})
            generators = {"pi_hb": generators}
        for k, g in self.generators.items():
            g.set_state(generators[k])
        return run

    def _load_training_state(self, saved: SavedFile) -> None:
        self.world.load_state_dicts(saved.tensors)
        for k, opt in self.optimizers.items():
            if self._optimizer_name(k) in saved.tensors:
                opt.load_state_dict(saved.tensors[self._optimizer_name(k)])
        for k, sch in self.schedulers.items():
            if f"likelihood_scheduler_{k}" in saved.tensors:
                sch.load_state_dict(saved.tensors[f"likelihood_scheduler_{k}"])
        if self._proposal is not None and "likelihood_posterior" in saved.tensors:
            self._proposal.load_state_dict(saved.tensors["likelihood_posterior"])
        training = saved.meta.get("training") or {}
        self.num_timesteps = int(training.get("num_timesteps", 0))
        self.n_epochs_trained = int(training.get("n_epochs_trained", 0))
        self.best_val_nll = float(training.get("best_val_nll", float("inf")))
