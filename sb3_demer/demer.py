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
    WorldConfig,
    iteration_steps,
    resolve_algo,
)
from sb3_demer.data import TrajectoryDataset
from sb3_demer.recipes import takes_recipe
from sb3_demer.reconstruction import Reconstruction
from sb3_demer.serialization import SavedFile
from sb3_demer.training import AdversarialTrainer, LikelihoodTrainer
from wrappers.common import Transition


class AdversarialReconstruction(Reconstruction):
    """Base of :class:`DEMER`, :class:`MAIL` and :class:`~sb3_demer.GAIL`: a world trained by
    :class:`~sb3_demer.training.AdversarialTrainer`.

    :param data: logged episodes (``o_A``, ``a_A``, ``a_B``)
    :param transition: the predefined transition ``transition(obs, act_a, act_b) -> next_obs``, batched numpy
        arrays in raw units (``(n, obs_dim)``, ``(n, act_a_dim)``, ``(n, act_b_dim)`` -> ``(n, obs_dim)``)
    :param algo: ``"TRPO"`` (paper), ``"PPO"``, ``"A2C"`` or any SB3 ``OnPolicyAlgorithm`` class; trains every agent
    :param hidden_dim: dimension of the hidden action ``a_H`` (``None``: the dimension of ``a_A``, paper §3;
        ``0``: no confounder)
    :param n_envs: ``N``, trajectories simulated per generator step and agent
    :param n_generator_steps: ``K``, generator steps per discriminator step
    :param net_arch: hidden layers of ``pi_a``, ``pi_h``, ``pi_b`` and of the critics (paper: ``[64, 64]``)
    :param joint_net_arch: hidden layers of ``pi_b``; ``None`` uses ``net_arch`` (MAIL doubles it)
    :param disc_net_arch: hidden layers of the discriminator (paper: as the policies)
    :param activation_fn: activation of all networks (paper: ``"tanh"``)
    :param disc_kwargs: settings of :class:`~sb3_demer.config.DiscriminatorConfig` (``n_updates``, ``batch_size``,
        ``learning_rate``, ``max_logit``, ``reward_form``, ``gradient_penalty``, ``all_rollouts``)
    :param agent_kwargs: passed to the SB3 algorithm of every agent (over :data:`~sb3_demer.config.ALGO_DEFAULTS`)
    :param policy_kwargs: extra ``policy_kwargs`` of the policies (e.g. ``log_std_init``)
    :param bc_warmstart_epochs: epochs of behaviour cloning of the agents before adversarial training (0: off)
    :param learn_platform: learn ``pi_a`` (``False``: replay the logged ``a_A``, as GAIL does)
    :param act_b_margin: widen ``a_B``'s action box beyond the logged range by this fraction of the range on each
        side (``0``: the logged range).  A response often logged exactly at the edge of its range (a saturated
        rule) otherwise sits where the joint policy's samples are clipped; on the toy world ``0.1`` cut DEMER's
        response error (docs/toy.md).  Keep ``0`` where the range is physical (counts, hours)
    :param tensorboard_log: folder of TensorBoard runs (``None``: no TensorBoard)
    :param seed: seed of everything (agents, simulators, discriminator)
    :param device: torch device (``"auto"``: cuda if available)
    :param verbose: 0 silent, 1 SB3's stdout tables
    :param n_threads: torch threads while ``learn`` runs (default 1, safe when other work shares the cores;
        ``None`` leaves torch's setting; see docs/design.md)
    :param likelihood_lr: beyond the paper, off by default: the weight (Adam step size) of a likelihood term that
        grounds every agent in the logs, ``likelihood_steps`` steps on the logged data's negative marginal
        log-likelihood after each policy update (:mod:`sb3_demer.training.likelihood`)
    :param likelihood_steps: steps of the likelihood term per update
    :param likelihood_batch_size: logged samples per step of the likelihood term
    :param likelihood_samples: hidden-noise draws in the marginal likelihood (warm start, term, selection)
    :param val_fraction: beyond the paper: hold out this share of the training episodes and end ``learn`` on the
        iterate whose marginal likelihood on them was best (measured every ``select_every`` iterations)
    :param select_every: iterations between those measurements
    :param adversarial_updates: ``False`` (with ``likelihood_lr > 0``) trains by the likelihood term alone, the
        ablation of the adversarial objective
    :param platform_min_std: beyond the paper: a floor on ``pi_a``'s standard deviation (normalised units) so that
        the response agent keeps training on programs as varied as the logged ones (``0``: none)
    :param replay_fraction: beyond the paper: share of the response agent's trajectories that replay the logged
        programs instead of ``pi_a``'s (``0``: none)
    :param random_starts: beyond the paper: simulated trajectories start at random logged steps, not only at the
        episodes' first ones
    :param terminal_at_end: the last logged step ends an episode for good (no value bootstrap); by default it is a
        time limit
    :param act_a_margin: widen ``pi_a``'s action box while it trains by this fraction of the logged range on each
        side (a program often logged exactly at an edge, such as a clipped target, sits where its samples are
        clipped); its predictions stay within the logged range
    :param hidden_memory: beyond the paper: ``pi_h`` also observes its own previous hidden action (``a_H`` at
        ``t - 1``, zero at an episode's first step), so the rebuilt world carries a latent state through time (a
        promotion that lasts days, boredom that builds up).  The simulators keep it per trajectory; the likelihood
        term, the warm start and model selection then use the episodes' likelihood (a particle filter with
        ``likelihood_samples`` particles); predictions keep it per row (:meth:`start_episodes`).  A trajectory that
        starts at a later logged step (``random_starts``) starts from an empty memory too.  DEMER only
    :param trainer: ``"adversarial"`` (the paper's Algorithm 1, :class:`~sb3_demer.training.AdversarialTrainer`) or,
        beyond the paper, ``"likelihood"``: the same networks fitted by maximum marginal likelihood of the logs alone,
        with a held-out early stop and no simulation, critic or discriminator
        (:class:`~sb3_demer.training.LikelihoodTrainer`; ``learn``'s ``total_timesteps`` then counts logged samples
        processed, at most).  It takes ``val_fraction`` (``0``: 0.1), ``likelihood_batch_size``,
        ``likelihood_samples``, ``seed`` and ``likelihood_kwargs``; the adversarial trainer's other options do not
        apply to it
    :param likelihood_kwargs: settings of :class:`~sb3_demer.config.LikelihoodConfig` for ``trainer="likelihood"``
        (``patience``, ``learning_rate``, ...), over those taken from the arguments above
    :param deconfound: beyond the paper, for logs whose platform policy read what the logs don't: the hidden state
        confounds both sides (``WorldConfig.deconfound``): ``pi_h(o_A, m)`` acts before the platform, the model of
        the logged platform policy reads it, ``pi_a(a_A | o_A, a_H)``, and the response does.  Needs
        ``hidden_memory=True`` and ``trainer="likelihood"``; DEMER only (docs/deconfounding.md)
    :param recipe: a named recipe (:data:`~sb3_demer.recipes.RECIPES`: ``"paper"``, ``"grounded"``,
        ``"likelihood"``, ``"recommended"``) whose world settings replace these defaults; the arguments given here
        win over it.  The defaults are the ``paper`` recipe
    """

    #: whether the method learns a platform policy (two agents) or replays the logged one (one agent)
    learns_platform_policy: ClassVar[bool] = True
    #: whether a recipe's world settings apply to it (:meth:`sb3_demer.recipes.Recipe.world_kwargs`)
    takes_recipe_world: ClassVar[bool] = True
    #: the likelihood trainer's settings (``trainer="likelihood"``), else ``None``
    likelihood_config: LikelihoodConfig | None = None

    @takes_recipe
    def __init__(
        self,
        data: TrajectoryDataset,
        transition: Transition,
        algo: str | type = "TRPO",
        hidden_dim: int | None = None,
        n_envs: int = 200,
        n_generator_steps: int = 3,
        net_arch: list[int] | None = None,
        joint_net_arch: list[int] | None = None,
        disc_net_arch: list[int] | None = None,
        activation_fn: str = "tanh",
        disc_kwargs: dict[str, Any] | None = None,
        agent_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        bc_warmstart_epochs: int = 0,
        learn_platform: bool = True,
        act_b_margin: float = 0.0,
        tensorboard_log: str | None = None,
        seed: int | None = None,
        device: str = "auto",
        verbose: int = 0,
        n_threads: int | None = 1,
        likelihood_lr: float = 0.0,
        likelihood_steps: int = 1,
        likelihood_batch_size: int = 512,
        likelihood_samples: int = 16,
        val_fraction: float = 0.0,
        select_every: int = 5,
        adversarial_updates: bool = True,
        platform_min_std: float = 0.0,
        replay_fraction: float = 0.0,
        random_starts: bool = False,
        terminal_at_end: bool = False,
        act_a_margin: float = 0.0,
        hidden_memory: bool = False,
        trainer: str = "adversarial",
        likelihood_kwargs: dict[str, Any] | None = None,
        deconfound: bool = False,
    ) -> None:
        if not isinstance(data, TrajectoryDataset):
            raise TypeError(f"data: expected a TrajectoryDataset, found {type(data).__name__}")
        if trainer not in TRAINERS:
            raise ValueError(f"trainer: expected one of {TRAINERS}, found {trainer!r}")
        if likelihood_kwargs and trainer != "likelihood":
            raise ValueError(f"likelihood_kwargs: settings of the likelihood trainer, found them with trainer "
                             f"{trainer!r} (use trainer='likelihood')")
        if deconfound and trainer != "likelihood":
            raise ValueError(f"deconfound: a deconfounding world is fitted to whole logged episodes by the likelihood "
                             f"trainer, found trainer {trainer!r} (use trainer='likelihood')")
        self._algo = algo
        self.world_config = WorldConfig(
            method=self.method_name, hidden_dim=data.dims[1] if hidden_dim is None else hidden_dim,
            net_arch=(64, 64) if net_arch is None else tuple(net_arch), joint_net_arch=joint_net_arch, activation_fn=activation_fn,
            policy_kwargs=dict(policy_kwargs or {}), learn_platform=learn_platform, act_b_margin=act_b_margin,
            act_a_margin=act_a_margin, hidden_memory=hidden_memory, deconfound=deconfound)
        self.config = AdversarialConfig(
            algo=resolve_algo(algo)[0], n_envs=n_envs, n_generator_steps=n_generator_steps,
            agent_kwargs=dict(agent_kwargs or {}), bc_warmstart_epochs=bc_warmstart_epochs, seed=seed,
            likelihood_lr=likelihood_lr, likelihood_steps=likelihood_steps, likelihood_batch_size=likelihood_batch_size,
            likelihood_samples=likelihood_samples, val_fraction=val_fraction, select_every=select_every,
            adversarial_updates=adversarial_updates, platform_min_std=platform_min_std,
            replay_fraction=replay_fraction, random_starts=random_starts, terminal_at_end=terminal_at_end)
        self.disc_config = DiscriminatorConfig.from_dict({"net_arch": disc_net_arch, **(disc_kwargs or {})})
        self.likelihood_config = None if trainer != "likelihood" else LikelihoodConfig.from_dict({
            "val_fraction": val_fraction or LikelihoodConfig.val_fraction, "batch_size": likelihood_batch_size,
            "n_samples": likelihood_samples, "seed": seed, **(likelihood_kwargs or {})})
        self._init(data, transition, None, tensorboard_log, device, verbose, n_threads)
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

    Parameters: see :class:`AdversarialReconstruction`; ``hidden_dim`` defaults to the dimension of ``a_A``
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
        net_arch = kwargs.get("net_arch") or [64, 64]
        kwargs.setdefault("joint_net_arch", list(net_arch) * 2)
        super().__init__(data, transition, hidden_dim=0, **kwargs)
