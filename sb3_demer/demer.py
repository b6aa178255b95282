"""DEMER and MAIL: the adversarial trainer with and without the hidden confounder ``pi_h``."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th

from sb3_demer.config import (
    TRAINERS,
    AdversarialConfig,
    DiscriminatorConfig,
    LikelihoodConfig,
    MethodOptions,
    RuntimeConfig,
    WorldConfig,
    iteration_steps,
    resolve_algo,
)
from sb3_demer.data import TrajectoryDataset
from sb3_demer.options import Options, constructor
from sb3_demer.recipes import RECIPE_DOC, takes_recipe
from sb3_demer.reconstruction import Reconstruction
from sb3_demer.serialization import SavedFile
from sb3_demer.training import AdversarialTrainer, LikelihoodTrainer
from wrappers.common import Transition


#: the keyword options of DEMER, MAIL and GAIL, from the fields of their configurations
OPTIONS = Options(WorldConfig, AdversarialConfig, MethodOptions, RuntimeConfig, exclude=("method",),
                  defaults={"hidden_dim": (None, "``None``: the dimension of ``a_A``, paper §3")})


def world_fields(options: dict[str, Any]) -> dict[str, Any]:
    """The :class:`~sb3_demer.config.WorldConfig` fields among a constructor's resolved options: ``net_arch=None`` is
    the default layers, ``policy_kwargs`` a copy (what the caller gave is not modified)."""
    world = Options.of(WorldConfig, options)
    world.update(net_arch=WorldConfig.net_arch if options["net_arch"] is None else options["net_arch"],
                 policy_kwargs=dict(options["policy_kwargs"] or {}))
    return world


class AdversarialReconstruction(Reconstruction):
    """Base of :class:`DEMER`, :class:`MAIL` and :class:`~sb3_demer.GAIL`: a world trained by
    :class:`~sb3_demer.training.AdversarialTrainer`.

    :param data: logged episodes (``o_A``, ``a_A``, ``a_B``)
    :param transition: the predefined transition ``transition(obs, act_a, act_b) -> next_obs``, batched numpy
        arrays in raw units (``(n, obs_dim)``, ``(n, act_a_dim)``, ``(n, act_b_dim)`` -> ``(n, obs_dim)``)

    The keyword options below are the fields of :class:`~sb3_demer.config.WorldConfig`,
    :class:`~sb3_demer.config.AdversarialConfig`, :class:`~sb3_demer.config.MethodOptions` and
    :class:`~sb3_demer.config.RuntimeConfig`, with their docs (declared once, in :mod:`sb3_demer.config`).
    """

    #: whether the method learns a platform policy (two agents) or replays the logged one (one agent)
    learns_platform_policy: ClassVar[bool] = True
    #: whether a recipe's world settings apply to it (:meth:`sb3_demer.recipes.Recipe.world_kwargs`)
    takes_recipe_world: ClassVar[bool] = True
    #: the likelihood trainer's settings (``trainer="likelihood"``), else ``None``
    likelihood_config: LikelihoodConfig | None = None

    @takes_recipe
    def __init__(self, data: TrajectoryDataset, transition: Transition, **options: Any) -> None:
        if not isinstance(data, TrajectoryDataset):
            raise TypeError(f"data: expected a TrajectoryDataset, found {type(data).__name__}")
        o = OPTIONS.resolve(type(self).__name__, options)
        trainer = o["trainer"]
        if trainer not in TRAINERS:
            raise ValueError(f"trainer: expected one of {TRAINERS}, found {trainer!r}")
        if o["likelihood_kwargs"] and trainer != "likelihood":
            raise ValueError(f"likelihood_kwargs: settings of the likelihood trainer, found them with trainer "
                             f"{trainer!r} (use trainer='likelihood')")
        if o["deconfound"] and trainer != "likelihood":
            raise ValueError(f"deconfound: a deconfounding world is fitted to whole logged episodes by the likelihood "
                             f"trainer, found trainer {trainer!r} (use trainer='likelihood')")
        if o["start_latents"] != "prior" and trainer != "likelihood":
            raise ValueError(f"start_latents: the posterior draws use the likelihood trainer's particle filter, found "
                             f"trainer {trainer!r} (use trainer='likelihood')")
        self._algo = o["algo"]
        world = world_fields(o)
        if o["hidden_types"] and trainer != "likelihood":
            raise ValueError(f"hidden_types: the likelihood sums over the types (pi_h's draw of one has no gradient),"
                             f" found trainer {trainer!r} (use trainer='likelihood')")
        default_dim = o["hidden_types"] or data.dims[1]  # a one-hot type, else the dimension of a_A (paper)
        world["hidden_dim"] = default_dim if o["hidden_dim"] is None else o["hidden_dim"]
        self.world_config = WorldConfig(**world, method=self.method_name)
        self.config = AdversarialConfig(**{**Options.of(AdversarialConfig, o), "algo": resolve_algo(o["algo"])[0],
                                           "agent_kwargs": dict(o["agent_kwargs"] or {})})
        self.disc_config = DiscriminatorConfig.from_dict({"net_arch": o["disc_net_arch"], **(o["disc_kwargs"] or {})})
        self.likelihood_config = None if trainer != "likelihood" else LikelihoodConfig.from_dict({
            "val_fraction": o["val_fraction"] or LikelihoodConfig.val_fraction, "batch_size": o["likelihood_batch_size"],
            "n_samples": o["likelihood_samples"], "seed": o["seed"], **(o["likelihood_kwargs"] or {})})
        self._init(data, transition, None, **Options.of(RuntimeConfig, o))
        self.world = self.trainer.world

    def _make_trainer(self, init: SavedFile | None) -> AdversarialTrainer | LikelihoodTrainer:
        if init is not None:  # a loaded world: its own settings
            training = init.meta["training"] or {}
            self.world_config = WorldConfig.from_dict(init.meta["world"])
            if training.get("kind") == LikelihoodTrainer.kind:
                self.likelihood_config = LikelihoodConfig.from_dict(training["config"])
            else:
                self.likelihood_config = None
                self.config = AdversarialConfig.from_dict(training["config"])
                self.disc_config = DiscriminatorConfig.from_dict(training["disc"])
                self._algo = training.get("algo", self.config.algo)
        if self.likelihood_config is not None:
            return LikelihoodTrainer(self.data, self.transition, self.world_config,  # type: ignore[arg-type]
                                     self.likelihood_config, init=init, **self._runtime)
        return AdversarialTrainer(self.data, self.transition, self.world_config, self.config,  # type: ignore[arg-type]
                                  self.disc_config, algo=self._algo, init=init, **self._runtime)

    @classmethod
    def iteration_steps(cls, n_generator_steps: int, n_envs: int, horizon: int) -> int:
        """Simulated steps of one iteration of this method (``K`` x agents x ``N`` x ``T``)."""
        return iteration_steps(2 if cls.learns_platform_policy else 1, n_generator_steps, n_envs, horizon)

    @property
    def steps_per_iteration(self) -> int:
        """Simulated steps of one iteration: ``K * agents * N * T`` (9,600 with the paper's settings); with
        ``trainer="likelihood"``, the logged samples of one epoch."""
        return self.trainer.steps_per_iteration

    @property
    def best_val_nll(self) -> float:
        """With ``trainer="likelihood"``: the best held-out negative log-likelihood of ``pi_hb`` of the last
        ``learn`` (its parameters are the ones kept); otherwise the best one model selection saw."""
        return self.trainer.best_val_nll

    def pretrain_bc(self, n_epochs: int, batch_size: int = 256, learning_rate: float = 1e-3) -> dict[str, float]:
        """Maximum-likelihood warm start of the agents' actors (see :meth:`AdversarialTrainer.pretrain_bc`)."""
        if self.likelihood_config is not None:
            raise ValueError("pretrain_bc: a world trained by maximum likelihood (trainer='likelihood') has no "
                             "adversarial training to warm-start; learn() fits it")
        return self.trainer.pretrain_bc(n_epochs, batch_size, learning_rate)


constructor(AdversarialReconstruction, OPTIONS, extra={"recipe": RECIPE_DOC})


class DEMER(AdversarialReconstruction):
    """Deconfounded multi-agent environment reconstruction.

    Paper: W. Shang, Y. Yu, Q. Li, Z. Qin, Y. Meng, J. Ye, "Environment Reconstruction with Hidden Confounders
    for Reinforcement Learning based Recommendation", KDD 2019.  Multi-agent GAIL (Shi et al., "Virtual-Taobao",
    AAAI 2019) with a hidden confounder policy ``pi_h`` embedded in the response policy,
    ``pi_hb = pi_b o pi_h`` (:class:`~sb3_demer.policies.ConfounderPolicy`), and one compatible discriminator
    for both agents (:mod:`sb3_demer.discriminator`).

    .. code-block:: python

        model = DEMER(data, transition=my_transition, algo="TRPO", seed=0, tensorboard_log="logs")
        model.learn(total_timesteps=2_000_000, progress_bar=True)
        a_A = model.predict_action_a(obs)               # pi_a
        a_B = model.predict_action_b(obs, a_A)          # pi_hb, hidden action at its mean
        a_H = model.predict_hidden(obs, a_A)            # pi_h
        env = model.make_env(reward_fn=my_platform_reward)

    Parameters: those of :class:`AdversarialReconstruction`; ``hidden_dim`` defaults to the dimension of ``a_A``
    (paper §3).
    """

    method_name = "DEMER"

    def predict_hidden(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                       generator: th.Generator | None = None, memory: np.ndarray | None = None) -> np.ndarray:
        """Hidden actions of the learned ``pi_h`` (see :meth:`~sb3_demer.world.ReconstructedWorld.predict_hidden`)."""
        return self.world.predict_hidden(obs, act_a, deterministic, generator, memory)

    @property
    def pi_h(self) -> th.nn.Module:
        """The hidden confounder network (``mlp_extractor.confounder`` of the joint policy)."""
        return self.world.joint_policy.pi_h


class MAIL(AdversarialReconstruction):
    """Multi-agent adversarial imitation learning (Shi et al., AAAI 2019): DEMER without the hidden confounder.

    The joint policy is ``pi_b(o_A, a_A)``; to keep the complexity of DEMER's ``pi_b o pi_h`` (paper §5.1), its
    actor has twice the hidden layers of ``net_arch`` unless ``joint_net_arch`` says otherwise.

    Parameters: see :class:`AdversarialReconstruction` (``hidden_dim`` is fixed to 0).
    """

    method_name = "MAIL"

    @takes_recipe
    def __init__(self, data: TrajectoryDataset, transition: Transition, **kwargs: Any) -> None:
        if kwargs.pop("hidden_dim", 0):
            raise ValueError("hidden_dim: MAIL has no hidden confounder; use DEMER for hidden_dim > 0")
        if kwargs.pop("hidden_memory", False):
            raise ValueError("hidden_memory: MAIL has no hidden confounder to keep a memory; use DEMER")
        if kwargs.pop("hidden_types", 0):
            raise ValueError("hidden_types: MAIL has no hidden confounder to be one of some types; use DEMER")
        net_arch = kwargs.get("net_arch") or [64, 64]
        kwargs.setdefault("joint_net_arch", list(net_arch) * 2)
        super().__init__(data, transition, hidden_dim=0, **kwargs)


constructor(DEMER, OPTIONS, extra={"recipe": RECIPE_DOC})
constructor(MAIL, OPTIONS.without("hidden_dim", "hidden_memory", "deconfound", "episode_latent",
                                   "hidden_types", "platform_components", "start_latents", "latent_switch"),
            extra={"recipe": RECIPE_DOC})
