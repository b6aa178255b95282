"""Behaviour cloning: maximum likelihood of the logged responses, the whole of SUP.

:class:`BehaviourCloningTrainer` fits a world's response policy ``pi_b(a_B | o_A, a_A)`` (no platform agent, no
hidden confounder) by minibatch Adam on the negative log-likelihood, holds out part of the training episodes and
keeps the parameters with the best held-out likelihood (early stopping with ``patience``).  It builds no SB3
algorithm, simulator or discriminator; like the adversarial trainer it logs to TensorBoard, takes SB3 callbacks,
writes resumable checkpoints and continues from them bit for bit.
"""

from __future__ import annotations

import copy
import os
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_demer.config import BCConfig, WorldConfig
from sb3_demer.data import TrajectoryDataset
from sb3_demer.progress import progress_bar as progress_bar_for
from sb3_demer.serialization import SavedFile
from sb3_demer.training import checkpoint
from sb3_demer.training.base import TrainerBase, check_transition, torch_threads
from sb3_demer.training.likelihood import actor_parameters, nll, normalised_steps
from sb3_demer.world import ReconstructedWorld
from wrappers.common import Transition


class BehaviourCloningTrainer(TrainerBase):
    """Fits a world's response policy by maximum likelihood with a held-out early stop (SUP).

    :param data: logged episodes
    :param transition: the predefined transition (checked here; used when the world is simulated)
    :param world_config: the networks (``hidden_dim = 0``, no platform policy)
    :param config: split, patience, minibatches, learning rate, seed
    :param init: a saved file to continue from (its weights, optimiser and counters)
    :param kwargs: ``tensorboard_log``, ``device``, ``verbose``, ``n_threads`` (see :class:`TrainerBase`)
    """

    def __init__(self, data: TrajectoryDataset, transition: Transition, world_config: WorldConfig, config: BCConfig,
                 init: SavedFile | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if world_config.hidden_dim or world_config.learn_platform:
            raise ValueError("world_config: behaviour cloning fits a response without a hidden confounder or a "
                             f"platform policy, found hidden_dim={world_config.hidden_dim}, "
                             f"learn_platform={world_config.learn_platform}")
        check_transition(data, transition)
        self.data, self.world_config, self.config = data, world_config, config
        spec = data.spec().with_act_b_margin(world_config.act_b_margin)
        self.world = ReconstructedWorld.build(spec, world_config, transition, config.learning_rate, config.seed,
                                              self.device)
        self.optimizer = th.optim.Adam(actor_parameters(self.world.joint_policy), lr=config.learning_rate)
        seed = config.seed
        self.generator = th.Generator().manual_seed(0 if seed is None else seed)
        fit, val = data.split(config.val_fraction, seed=seed)
        to_t = lambda d: tuple(th.as_tensor(x, device=self.device) for x in normalised_steps(spec, d))  # noqa: E731
        self._fit, self._val = to_t(fit), to_t(val)
        self.num_timesteps, self.n_epochs_trained, self.best_val_nll = 0, 0, float("inf")
        if init is not None:
            self._load_training_state(init)

    def settings(self) -> dict[str, Any]:
        return {**self.world_config.to_dict(), **self.config.to_dict()}

    def _saved_settings(self, saved: SavedFile) -> dict[str, Any]:
        return {**WorldConfig.from_dict(saved.meta["world"]).to_dict(),
                **BCConfig.from_dict(saved.meta["training"]["config"]).to_dict()}

    def _val_nll(self) -> float:
        seed = 0 if self.config.seed is None else self.config.seed + 1
        with th.no_grad():
            return nll(self.world.joint_policy, "hb", *self._val, 0, th.Generator().manual_seed(seed)).item()

    def learn(self, total_timesteps: int, callback: BaseCallback | None = None, log_interval: int = 1,
              tb_log_name: str = "SUP", reset_num_timesteps: bool = True, progress_bar: bool = False,
              checkpoint_dir: str | None = None, checkpoint_every: int = 10,
              resume_from: str | os.PathLike | None = None) -> None:
        """Epochs of minibatch Adam until ``total_timesteps`` logged samples are processed or ``patience`` epochs
        pass without a better held-out likelihood; the best parameters are kept.

        :param callback: an SB3 callback already initialised; ``on_step`` is called once per epoch
        :param checkpoint_every: epochs between checkpoints (``<checkpoint_dir>/latest.zip``)
        """
        if int(total_timesteps) < 1:
            raise ValueError(f"total_timesteps: expected >= 1, found {total_timesteps}")
        if checkpoint_every < 1:
            raise ValueError(f"checkpoint_every: expected >= 1, found {checkpoint_every}")
        run = {"target": int(total_timesteps), "processed": 0, "epoch": 0, "stale": 0, "best_val": float("inf"),
               "best_state": copy.deepcopy(self.world.joint_policy.state_dict()), "log_dir": None}
        if resume_from is not None:
            run = self._resume(resume_from)
            reset_num_timesteps = False
        elif reset_num_timesteps:
            self.num_timesteps = 0
        self._open_run(tb_log_name, reset_num_timesteps, run["log_dir"])
        if reset_num_timesteps:
            self._log_hparams({**self.settings(), "method": self.world.method}, "sup/val_nll")
        if callback is not None:
            callback.on_training_start(locals(), globals())
        policy, cfg, n = self.world.joint_policy, self.config, self._fit[0].shape[0]
        t0 = time.perf_counter()
        with torch_threads(self.n_threads), progress_bar_for(run["target"], progress_bar, "sample",
                                                             self.world.method) as bar:
            bar.update(run["processed"])
            while run["processed"] < run["target"] and run["stale"] < cfg.patience:
                perm = th.randperm(n, generator=self.generator).to(self.device)
                losses = []
                for i in range(0, n, cfg.batch_size):
                    idx = perm[i : i + cfg.batch_size]
                    loss = nll(policy, "hb", *(x[idx] for x in self._fit), 0, self.generator)
                    self.optimizer.zero_grad()
                    loss.backward()
                    self.optimizer.step()
                    losses.append(loss.item())
                    run["processed"] += idx.shape[0]
                    bar.update(idx.shape[0])
                run["epoch"] += 1
                self.num_timesteps += n
                val_nll = self._val_nll()
                if not np.isfinite(val_nll):
                    raise FloatingPointError(f"{self.world.method}: non-finite held-out NLL at epoch {run['epoch']}")
                if val_nll < run["best_val"] - 1e-6:
                    run.update(best_val=val_nll, best_state=copy.deepcopy(policy.state_dict()), stale=0)
                else:
                    run["stale"] += 1
                if log_interval and run["epoch"] % log_interval == 0:
                    for key, value in (("sup/train_nll", float(np.mean(losses))), ("sup/val_nll", val_nll),
                                       ("sup/epoch", run["epoch"]), ("time/seconds", time.perf_counter() - t0)):
                        self.logger.record(key, value)
                    self.logger.dump(self.num_timesteps)
                if checkpoint_dir is not None and run["epoch"] % checkpoint_every == 0:
                    self.save(os.path.join(checkpoint_dir, "latest.zip"), resumable=run)
                if callback is not None:
                    callback.update_locals(locals())
                    if not callback.on_step():
                        break
        policy.load_state_dict(run["best_state"])
        self.best_val_nll, self.n_epochs_trained = run["best_val"], run["epoch"]
        if callback is not None:
            callback.on_training_end()
        if self.logger.name_to_value:  # what callbacks recorded at the end (an empty dump warns on stdout)
            self.logger.dump(self.num_timesteps)

    # ------------------------------------------------------------------ saved and checkpoint state
    def save(self, path: str | os.PathLike, resumable: dict[str, Any] | None = None) -> None:
        """The world plus its optimiser and counters; with ``resumable`` (the run's state) a checkpoint."""
        training = {"kind": "bc", "config": self.config.to_dict(), "num_timesteps": self.num_timesteps,
                    "n_epochs_trained": self.n_epochs_trained, "best_val_nll": self.best_val_nll}
        tensors: dict[str, Any] = {"bc_optimizer": self.optimizer.state_dict()}
        arrays, train_json = {}, None
        if resumable is not None:
            state = {**resumable, "log_dir": self.logger.get_dir(), "generator": self.generator.get_state(),
                     "best_state": dict(resumable["best_state"])}
            train_json, arrays["train_state"], tensors["train_state"] = checkpoint.split(state)
        self.world.num_timesteps = self.num_timesteps
        os.makedirs(os.path.dirname(os.fspath(path)) or ".", exist_ok=True)
        self.world.save(path, training, tensors, arrays, train_json)

    def _resume(self, path: str | os.PathLike) -> dict[str, Any]:
        saved = self._read_checkpoint(path, self.world.method)
        self._load_training_state(saved)
        run = checkpoint.join(saved.train_json, saved.arrays.get("train_state", {}),  # type: ignore[arg-type]
                              saved.tensors.get("train_state", {}))
        self.generator.set_state(run.pop("generator"))
        return run

    def _load_training_state(self, saved: SavedFile) -> None:
        self.world.load_state_dicts(saved.tensors)
        if "bc_optimizer" in saved.tensors:
            self.optimizer.load_state_dict(saved.tensors["bc_optimizer"])
        training = saved.meta.get("training") or {}
        self.num_timesteps = int(training.get("num_timesteps", 0))
        self.n_epochs_trained = int(training.get("n_epochs_trained", 0))
        self.best_val_nll = float(training.get("best_val_nll", float("inf")))
