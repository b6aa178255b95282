"""The paper's simpler reconstructions (§5.2): SUP (behaviour cloning) and GAIL (single-agent adversarial).

Both learn only the response policy ``pi_b(a_B | o_A, a_A)`` -- no platform agent, no hidden confounder -- and
produce the same :class:`~sb3_demer.world.ReconstructedWorld` as DEMER (``predict_action_b``, ``log_prob_b``,
``make_env``, ``save``/``load``).  When they are evaluated open-loop the platform acts from the data;
``make_env()`` hosts any new platform policy.
"""

from __future__ import annotations

from typing import Any

from sb3_demer.config import BCConfig, WorldConfig
from sb3_demer.data import TrajectoryDataset
from sb3_demer.demer import AdversarialReconstruction
from sb3_demer.recipes import takes_recipe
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
    kwargs.setdefault("joint_net_arch", list(net_arch) * 2)  # as deep as DEMER's pi_b o pi_h, like MAIL
    return kwargs


class GAIL(AdversarialReconstruction):
    """GAIL (Ho & Ermon, NeurIPS 2016) of the response policy, with the logged platform actions replayed.

    Each simulated trajectory starts from a logged episode's first observation and replays that episode's
    logged ``a_A``; the response agent ``pi_b`` acts, the transition moves the state, and the discriminator's
    ``hb`` task rewards it.  This is DEMER's trainer with one agent.

    Parameters: see :class:`~sb3_demer.demer.AdversarialReconstruction`.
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
    :param val_fraction: share of training episodes held out for early stopping
    :param patience: epochs without held-out improvement before stopping
    :param batch_size: minibatch size
    :param learning_rate: Adam learning rate
    :param net_arch: hidden layers of ``pi_b`` are twice this (as deep as DEMER's ``pi_b o pi_h``), and of the critic
    :param joint_net_arch: hidden layers of ``pi_b`` (overrides the above)
    :param activation_fn: ``"tanh"``, ``"relu"`` or ``"elu"``
    :param policy_kwargs: extra ``policy_kwargs`` of the policy
    :param act_b_margin: widen ``a_B``'s box beyond the logged range (see :class:`~sb3_demer.DEMER`)
    :param seed: seed of the split, the minibatches and the network
    :param tensorboard_log: folder of TensorBoard runs
    :param device: torch device
    :param verbose: 0 silent, 1 stdout tables
    :param n_threads: torch threads while ``learn`` runs (``None``: torch's setting)
    :param recipe: a named recipe (:data:`~sb3_demer.recipes.RECIPES`); SUP takes none of their world settings, so
        every recipe gives the same SUP (accepted so that one call builds any method)
    """

    method_name = "SUP"

    @takes_recipe
    def __init__(self, data: TrajectoryDataset, transition: Transition, val_fraction: float = 0.1,
                 patience: int = 10, batch_size: int = 256, learning_rate: float = 1e-3,
                 net_arch: list[int] | None = None, joint_net_arch: list[int] | None = None,
                 activation_fn: str = "tanh", policy_kwargs: dict[str, Any] | None = None, act_b_margin: float = 0.0,
                 seed: int | None = None, tensorboard_log: str | None = None, device: str = "auto", verbose: int = 0,
                 n_threads: int | None = 1, **kwargs: Any) -> None:
        if not isinstance(data, TrajectoryDataset):
            raise TypeError(f"data: expected a TrajectoryDataset, found {type(data).__name__}")
        if joint_net_arch is not None:
            kwargs["joint_net_arch"] = joint_net_arch
        kwargs = _response_only(dict(kwargs, net_arch=net_arch), "SUP")
        arch = tuple(kwargs.pop("net_arch") or (64, 64))
        joint = kwargs.pop("joint_net_arch")
        if kwargs:
            raise TypeError(f"SUP: unexpected argument(s) {sorted(kwargs)} (SUP trains by maximum likelihood: no "
                            "agents, simulators or discriminator)")
        self.world_config = WorldConfig(method="SUP", hidden_dim=0, net_arch=arch, joint_net_arch=joint,
                                        activation_fn=activation_fn, policy_kwargs=dict(policy_kwargs or {}),
                                        learn_platform=False, act_b_margin=act_b_margin)
        self.config = BCConfig(val_fraction=val_fraction, patience=patience, batch_size=batch_size,
                               learning_rate=learning_rate, seed=seed)
        self._init(data, transition, None, tensorboard_log, device, verbose, n_threads)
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
