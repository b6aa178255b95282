"""The paper's simpler reconstructions (§5.2): SUP (behaviour cloning) and GAIL (single-agent adversarial).

Both learn only the response policy ``pi_b(a_B | o_A, a_A)`` -- no platform agent, no hidden confounder -- and
produce the same :class:`~sb3_demer.world.ReconstructedWorld` as DEMER (``predict_action_b``, ``log_prob_b``,
``make_env``, ``save``/``load``).  When they are evaluated open-loop the platform acts from the data;
``make_env()`` hosts any new platform policy.
"""

from __future__ import annotations

from typing import Any

from sb3_demer.config import BCConfig, RuntimeConfig, WorldConfig
from sb3_demer.data import TrajectoryDataset
from sb3_demer.demer import OPTIONS, AdversarialReconstruction, world_fields
from sb3_demer.options import Options, constructor
from sb3_demer.recipes import RECIPE_DOC, takes_recipe
from sb3_demer.reconstruction import Reconstruction
from sb3_demer.serialization import SavedFile
from sb3_demer.training import BehaviourCloningTrainer
from wrappers.common import Transition


def _response_only(kwargs: dict[str, Any], method: str) -> dict[str, Any]:
    if kwargs.pop("hidden_dim", 0):
        raise ValueError(f"hidden_dim: {method} has no hidden confounder; use DEMER for hidden_dim > 0")
    if kwargs.pop("hidden_memory", False):
        raise ValueError(f"hidden_memory: {method} has no hidden confounder to keep a memory; use DEMER")
    if kwargs.pop("learn_platform", False) is not False:
        raise ValueError(f"learn_platform: {method} learns no platform policy")
    net_arch = kwargs.get("net_arch") or [64, 64]
    if kwargs.get("joint_net_arch") is None:
        kwargs["joint_net_arch"] = list(net_arch) * 2  # as deep as DEMER's pi_b o pi_h, like MAIL
    return kwargs


#: the keyword options of SUP: its training's, and the response's share of the world's
SUP_OPTIONS = Options(BCConfig, WorldConfig, RuntimeConfig,
                      exclude=("method", "hidden_dim", "learn_platform", "act_a_margin", "hidden_memory", "deconfound"),
                      defaults={"net_arch": (None, "SUP: ``pi_b``'s hidden layers are twice this, as deep as DEMER's "
                                                   "``pi_b o pi_h``, unless ``joint_net_arch`` says otherwise")})


class GAIL(AdversarialReconstruction):
    """GAIL (Ho & Ermon, NeurIPS 2016) of the response policy, with the logged platform actions replayed.

    Each simulated trajectory starts from a logged episode's first observation and replays that episode's
    logged ``a_A``; the response agent ``pi_b`` acts, the transition moves the state, and the discriminator's
    ``hb`` task rewards it.  This is DEMER's trainer with one agent.

    Its options are :class:`~sb3_demer.demer.AdversarialReconstruction`'s but those of a platform policy and a hidden
    confounder.
    """

    method_name = "GAIL"
    learns_platform_policy = False

    @takes_recipe
    def __init__(self, data: TrajectoryDataset, transition: Transition, **kwargs: Any) -> None:
        super().__init__(data, transition, hidden_dim=0, learn_platform=False, **_response_only(kwargs, "GAIL"))


class SUP(Reconstruction):
    """Supervised learning of the response (behaviour cloning): maximum likelihood of ``a_B`` given ``(o_A, a_A)``.

    The Gaussian response policy is the one MAIL's joint agent uses.  Training holds out ``val_fraction`` of the
    training episodes and keeps the parameters with the best held-out log-likelihood, stopping after
    ``patience`` epochs without improvement (:class:`~sb3_demer.training.BehaviourCloningTrainer`).  ``learn``'s
    ``total_timesteps`` counts logged samples (epochs x training samples), at most; callbacks' ``on_step`` is called
    once per epoch.

    :param data: logged episodes
    :param transition: the predefined transition (used when the world is simulated)

    The keyword options are the fields of :class:`~sb3_demer.config.BCConfig`, the response's of
    :class:`~sb3_demer.config.WorldConfig` and :class:`~sb3_demer.config.RuntimeConfig`.
    """

    method_name = "SUP"

    @takes_recipe
    def __init__(self, data: TrajectoryDataset, transition: Transition, **options: Any) -> None:
        if not isinstance(data, TrajectoryDataset):
            raise TypeError(f"data: expected a TrajectoryDataset, found {type(data).__name__}")
        o = SUP_OPTIONS.resolve("SUP (it trains by maximum likelihood: no agents, simulators or discriminator)",
                                _response_only(dict(options), "SUP"))
        self.world_config = WorldConfig(method="SUP", hidden_dim=0, learn_platform=False, **world_fields(o))
        self.config = BCConfig(**Options.of(BCConfig, o))
        self._init(data, transition, None, **Options.of(RuntimeConfig, o))
        self.world = self.trainer.world

    def _make_trainer(self, init: SavedFile | None) -> BehaviourCloningTrainer:
        if init is not None:
            self.world_config = WorldConfig.from_dict(init.meta["world"])
            self.config = BCConfig.from_dict(init.meta["training"]["config"])
        return BehaviourCloningTrainer(self.data, self.transition, self.world_config, self.config,  # type: ignore[arg-type]
                                       init=init, **self._runtime)

    @property
    def best_val_nll(self) -> float:
        """The best held-out negative log-likelihood of the last ``learn`` (its parameters are the ones kept)."""
        return self.trainer.best_val_nll

    @property
    def n_epochs_trained(self) -> int:
        """Epochs of the last ``learn``."""
        return self.trainer.n_epochs_trained


constructor(GAIL, OPTIONS.without("hidden_dim", "hidden_memory", "deconfound", "episode_latent", "hidden_types",
                                   "platform_components", "start_latents", "latent_switch", "learn_platform"),
            extra={"recipe": RECIPE_DOC})
constructor(SUP, SUP_OPTIONS, extra={"recipe": RECIPE_DOC})
