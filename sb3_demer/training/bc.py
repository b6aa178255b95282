"""Behaviour cloning: maximum likelihood of the logged responses, the whole of SUP.

:class:`BehaviourCloningTrainer` fits a world's response policy ``pi_b(a_B | o_A, a_A)`` (no platform agent, no
hidden confounder) by minibatch Adam on the negative log-likelihood, holds out part of the training episodes and
keeps the parameters with the best held-out likelihood (early stopping with ``patience``).  It is the likelihood
trainer (:class:`~sb3_demer.training.likelihood_trainer.LikelihoodTrainer`) with one network and no hidden action,
under SUP's names: ``training.kind = "bc"`` and :class:`~sb3_demer.config.BCConfig` in its saved files, ``sup/`` in
TensorBoard.  It builds no SB3 algorithm, simulator or discriminator; it logs to TensorBoard, takes SB3 callbacks,
writes resumable checkpoints and continues from them bit for bit.
"""

from __future__ import annotations

from typing import Any, ClassVar

from sb3_demer.config import BCConfig, WorldConfig
from sb3_demer.data import TrajectoryDataset
from sb3_demer.serialization import SavedFile
from sb3_demer.training.likelihood_trainer import LikelihoodTrainer
from wrappers.common import Transition


class BehaviourCloningTrainer(LikelihoodTrainer):
    """Fits a world's response policy by maximum likelihood with a held-out early stop (SUP).

    :param data: logged episodes
    :param transition: the predefined transition (checked here; used when the world is simulated)
    :param world_config: the networks (``hidden_dim = 0``, no platform policy)
    :param config: split, patience, minibatches, learning rate, seed
    :param init: a saved file to continue from (its weights, optimiser and counters)
    :param kwargs: ``tensorboard_log``, ``device``, ``verbose``, ``n_threads`` (see
        :class:`~sb3_demer.training.base.TrainerBase`)
    """

    kind: ClassVar[str] = "bc"
    config_class: ClassVar[type] = BCConfig
    log_prefix: ClassVar[str] = "sup"

    def __init__(self, data: TrajectoryDataset, transition: Transition, world_config: WorldConfig, config: BCConfig,
                 init: SavedFile | None = None, **kwargs: Any) -> None:
        if world_config.hidden_dim or world_config.learn_platform:
            raise ValueError("world_config: behaviour cloning fits a response without a hidden confounder or a "
                             f"platform policy, found hidden_dim={world_config.hidden_dim}, "
                             f"learn_platform={world_config.learn_platform}")
        super().__init__(data, transition, world_config, config, init, **kwargs)

    def _optimizer_name(self, name: str) -> str:
        return "bc_optimizer"
