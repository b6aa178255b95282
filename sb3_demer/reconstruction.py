"""What the four methods share as users see them: SB3's ``learn`` / ``save`` / ``load`` / ``predict`` on a rebuilt world.

A :class:`Reconstruction` pairs the artefact, a :class:`~sb3_demer.world.ReconstructedWorld` (``model.world``), with
the procedure that produces it (``model.trainer``: :class:`~sb3_demer.training.AdversarialTrainer` or
:class:`~sb3_demer.training.BehaviourCloningTrainer`).  Predictions go to the world; ``learn`` to the trainer.
:meth:`Reconstruction.load` reads only the world: no agent, simulator or discriminator is built until ``learn`` asks
for one (and ``learn`` then needs the training data).
"""

from __future__ import annotations

import os
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import configure_logger

from sb3_demer.data import DataSpec, TrajectoryDataset, check_same_features
from sb3_demer.serialization import SavedFile, read_file
from sb3_demer.training.base import init_user_callback
from sb3_demer.world import ReconstructedWorld
from wrappers.common import PlatformReward, Transition

#: what a saved file holds besides the world's weights and a checkpoint's state
_WORLD_TENSORS = ("joint", "policy_a", "train_state")


class Reconstruction:
    """Base of :class:`~sb3_demer.DEMER`, :class:`~sb3_demer.MAIL`, :class:`~sb3_demer.GAIL` and
    :class:`~sb3_demer.SUP`: a rebuilt world and, while it trains, its trainer.

    Subclasses make their configurations in ``__init__`` and say how a trainer is built (:meth:`_make_trainer`).
    """

    #: TensorBoard run name prefix and the ``method`` a saved file records
    method_name: ClassVar[str] = "Reconstruction"

    def _init(self, data: TrajectoryDataset | None, transition: Transition | None, saved: SavedFile | None,
              tensorboard_log: str | None, device: str, verbose: int, n_threads: int | None) -> None:
        if data is not None and not isinstance(data, TrajectoryDataset):
            raise TypeError(f"data: expected a TrajectoryDataset, found {type(data).__name__}")
        self.data, self.transition, self._saved = data, transition, saved
        self._runtime = {"tensorboard_log": tensorboard_log, "device": device, "verbose": verbose,
                         "n_threads": n_threads}
        self._trainer: Any = None
        self.world: ReconstructedWorld

    def _make_trainer(self, init: SavedFile | None) -> Any:
        raise NotImplementedError

    @property
    def trainer(self) -> Any:
        """The procedure that trains :attr:`world` (built on first use after :meth:`load`; needs the data)."""
        if self._trainer is None:
            missing = [name for name, value in (("data", self.data), ("transition", self.transition)) if value is None]
            if missing:
                raise ValueError(f"{', '.join(missing)}: this world was loaded without its "
                                 f"{' and '.join('training data' if m == 'data' else 'transition' for m in missing)};"
                                 f" pass {', '.join(m + '=' for m in missing)} to load() to train it")
            self._trainer = self._make_trainer(self._saved)
            self.world = self._trainer.world
            self._saved = None
        return self._trainer

    # ------------------------------------------------------------------ SB3-like API
    def learn(self, total_timesteps: int, callback: BaseCallback | Any = None, log_interval: int = 1,
              tb_log_name: str | None = None, reset_num_timesteps: bool = True, progress_bar: bool = False,
              checkpoint_dir: str | None = None, checkpoint_every: int = 10,
              resume_from: str | os.PathLike | None = None) -> Reconstruction:
        """Train the world.

        :param total_timesteps: the budget: simulated environment steps of all learning agents together for the
            adversarial methods (one iteration costs :attr:`steps_per_iteration`), logged samples processed for SUP
        :param callback: SB3 callback(s) or a function, with this reconstruction as ``self.model``
        :param log_interval: dump logs every ``log_interval`` updates (epochs for SUP)
        :param tb_log_name: TensorBoard run name (default: the method name)
        :param reset_num_timesteps: start the step counters (and a new TensorBoard run) from zero
        :param progress_bar: show a progress bar over ``total_timesteps``
        :param checkpoint_dir: write a resumable checkpoint ``<checkpoint_dir>/latest.zip`` (atomically) every
            ``checkpoint_every`` iterations (epochs for SUP) and at the end; ``None``: no checkpoints
        :param checkpoint_every: iterations (epochs) between checkpoints
        :param resume_from: a checkpoint of an earlier, interrupted ``learn`` with the same settings: weights,
            optimisers, counters, simulators and random generators are restored and training continues to that
            call's target in the same TensorBoard run; this call's ``total_timesteps`` is then ignored
        """
        trainer = self.trainer
        trainer.learn(total_timesteps, init_user_callback(callback, self), log_interval,
                      tb_log_name or self.method_name, reset_num_timesteps, progress_bar, checkpoint_dir,
                      checkpoint_every, resume_from)
        return self

    @property
    def num_timesteps(self) -> int:
        """Steps trained so far (see ``total_timesteps`` of :meth:`learn`)."""
        return int(self._trainer.num_timesteps if self._trainer is not None else self.world.num_timesteps)

    @property
    def logger(self) -> Logger:
        if self._trainer is None:
            return configure_logger(0, None, "", True)
        return self._trainer.logger

    def set_logger(self, logger: Logger) -> None:
        """Use ``logger`` (from ``stable_baselines3.common.logger.configure``) for the whole training."""
        self.trainer.set_logger(logger)

    def get_env(self) -> Any:
        """The first learning agent's simulator (what ``BaseCallback.training_env`` points to; ``None`` for SUP)."""
        agents = getattr(self._trainer, "agents", None)
        return agents[0].monitor if agents else None

    def get_vec_normalize_env(self) -> None:
        """SB3 callbacks ask for it (``EvalCallback``, ``CheckpointCallback``): the simulators are not normalised by a
        ``VecNormalize`` (the agents' units are the world's own normalisers)."""
        return None

    # ------------------------------------------------------------------ the world (raw units in and out)
    @property
    def spec(self) -> DataSpec:
        return self.world.spec

    @property
    def hidden_dim(self) -> int:
        return self.world.hidden_dim

    @property
    def hidden_memory(self) -> bool:
        return self.world.hidden_memory

    @property
    def learns_platform(self) -> bool:
        return self.world.learns_platform

    @property
    def device(self) -> th.device:
        return self.world.device

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """SB3's ``predict`` for the learned platform policy (see :meth:`ReconstructedWorld.predict`)."""
        return self.world.predict(observation, state, episode_start, deterministic)

    def predict_action_a(self, obs: np.ndarray, deterministic: bool = True,
                         generator: th.Generator | None = None) -> np.ndarray:
        """Platform actions of the learned ``pi_a``: ``(n, obs_dim)`` -> ``(n, act_a_dim)``."""
        return self.world.predict_action_a(obs, deterministic, generator)

    def predict_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                         generator: th.Generator | None = None) -> np.ndarray:
        """Responses of the learned ``pi_hb``: ``(n, obs_dim), (n, act_a_dim)`` -> ``(n, act_b_dim)``."""
        return self.world.predict_action_b(obs, act_a, deterministic, generator)

    def start_episodes(self, rows: np.ndarray | None = None) -> None:
        """Rows ``rows`` (``None``: all) start new episodes (see :meth:`ReconstructedWorld.start_episodes`)."""
        self.world.start_episodes(rows)

    def predict_episodes(self, episodes: TrajectoryDataset, deterministic: bool = True,
                         generator: th.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Responses and hidden actions along logged episodes (see :meth:`ReconstructedWorld.predict_episodes`)."""
        return self.world.predict_episodes(episodes, deterministic, generator)

    def sequence_log_prob_b(self, episodes: TrajectoryDataset, n_samples: int = 64, seed: int = 0,
                            chunk: int = 8192) -> np.ndarray:
        """Per-step log-likelihood of logged episodes (see :meth:`ReconstructedWorld.sequence_log_prob_b`)."""
        return self.world.sequence_log_prob_b(episodes, n_samples, seed, chunk)

    def log_prob_a(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        """``log pi_a(a_A | o_A)`` per row, raw units (see :meth:`ReconstructedWorld.log_prob_a`)."""
        return self.world.log_prob_a(obs, act_a)

    def log_prob_b(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray, n_samples: int = 64,
                   seed: int = 0, chunk: int = 8192) -> np.ndarray:
        """``log p(a_B | o_A, a_A)`` per row, raw units (see :meth:`ReconstructedWorld.log_prob_b`)."""
        return self.world.log_prob_b(obs, act_a, act_b, n_samples, seed, chunk)

    def make_env(self, reward_fn: PlatformReward, transition: Transition | None = None,
                 deterministic_response: bool = False) -> Any:
        """The rebuilt world as a ``gymnasium.Env`` (see :meth:`ReconstructedWorld.make_env`)."""
        return self.world.make_env(reward_fn, transition or self.transition, deterministic_response)

    def make_vec_env(self, n_envs: int, reward_fn: PlatformReward, transition: Transition | None = None,
                     deterministic_response: bool = False, seed: int | None = None, penalty: Any = None,
                     penalty_coef: float = 1.0, halt_threshold: float | None = None,
                     halt_penalty: float = 0.0) -> Any:
        """The rebuilt world as a batched SB3 ``VecEnv`` (see :meth:`ReconstructedWorld.make_vec_env`).

        :param penalty: ``None``, an uncertainty score ``(obs, act_a) -> (n,)``, ``"discriminator"``
            (:meth:`discriminator_score`) or ``"support"`` (:class:`~sb3_demer.uncertainty.PlatformSupport`), both
            DEMER and MAIL only: ``reward - penalty_coef * u``
        """
        if penalty == "discriminator":
            penalty = self.discriminator_score()
        return self.world.make_vec_env(n_envs, reward_fn, transition or self.transition, deterministic_response, seed,
                                       penalty, penalty_coef, halt_threshold, halt_penalty)

    def discriminator_score(self) -> Any:
        """The compatible discriminator's platform task as an uncertainty score ``(obs, act_a) -> (n,)``
        (:class:`~sb3_demer.uncertainty.DiscriminatorScore`; a snapshot: further training does not change it)."""
        import copy

        from sb3_demer.uncertainty import DiscriminatorScore

        disc = getattr(self._trainer, "discriminator", None)
        if disc is not None:
            if "a" not in disc.tasks:
                raise ValueError(f"penalty: 'discriminator' needs a discriminator with a platform task (DEMER, MAIL); "
                                 f"{self.method_name}'s platform is replayed from the logs")
            return DiscriminatorScore(copy.deepcopy(disc.discriminator), self.spec)
        if self._saved is not None:
            return DiscriminatorScore.from_saved(self._saved, self.spec)
        raise ValueError(f"penalty: 'discriminator' needs an adversarial world (DEMER, MAIL), found {self.method_name}")

    # ------------------------------------------------------------------ save / load
    def save(self, path: str | os.PathLike) -> None:
        """Write the world and what further training needs (optimisers, discriminator, counters) to one zip.

        Tensors are state dicts (``torch.load(weights_only=True)``), everything else JSON or ``.npz``: nothing in
        the file is executable.  The write is atomic (``<path>.tmp``, then renamed).
        """
        if self._trainer is not None:
            self._trainer.save(path)
        elif self._saved is not None:  # loaded and not trained since: keep the file's training state
            extra = {k: v for k, v in self._saved.tensors.items() if k not in _WORLD_TENSORS}
            self.world.save(path, self._saved.meta.get("training"), extra)
        else:
            self.world.save(path)

    @classmethod
    def load(cls, path: str | os.PathLike, data: TrajectoryDataset | None = None,
             transition: Transition | None = None, device: str = "auto", tensorboard_log: str | None = None,
             verbose: int = 0, n_threads: int | None = 1) -> Any:
        """Read a saved reconstruction; never executes code from the file.

        Only the world is built; its trainer is built when :meth:`learn` first needs it.

        :param path: file written by :meth:`save` (or a checkpoint)
        :param data: the training data, needed only to continue training
        :param transition: the transition, needed to simulate (``make_env``, further training)
        """
        saved = read_file(path, method=cls.method_name)
        obj = cls.__new__(cls)
        obj._init(data, transition, saved, tensorboard_log, device, verbose, n_threads)
        obj.world = ReconstructedWorld.from_saved(saved, transition, device)
        s = obj.world.spec
        if data is not None and data.dims != (s.obs_dim, s.act_a_dim, s.act_b_dim):
            raise ValueError(f"data: expected dims {(s.obs_dim, s.act_a_dim, s.act_b_dim)} as the saved world, "
                             f"found {data.dims}")
        if data is not None:
            check_same_features(s, data)
        return obj

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.world!r}, num_timesteps={self.num_timesteps})"
