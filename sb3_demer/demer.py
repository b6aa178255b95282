"""DEMER and MAIL: the same adversarial trainer with and without the hidden confounder ``pi_h``."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

from sb3_demer.data import TrajectoryDataset
from sb3_demer.trainer import AdversarialReconstruction
from wrappers.simulated import Transition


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

    Parameters: see :class:`~sb3_demer.trainer.AdversarialReconstruction`; ``hidden_dim`` defaults to the
    dimension of ``a_A`` (paper §3).
    """

    method_name = "DEMER"

    def predict_hidden(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                       generator: th.Generator | None = None) -> np.ndarray:
        """Hidden actions of the learned ``pi_h``: ``(n, obs_dim), (n, act_a_dim)`` -> ``a_H`` ``(n, hidden_dim)``.

        ``a_H`` has no logged units: it lives in the space the joint policy learned, identified only up to an
        invertible map (compare it with a true confounder after e.g. the best affine fit).

        :param deterministic: the mean hidden action (``eps = 0``); otherwise a sample
        """
        return self.joint_model.policy.hidden_action(self._joint_input(obs, act_a), deterministic, generator)

    @property
    def pi_h(self) -> th.nn.Module:
        """The hidden confounder network (``mlp_extractor.confounder`` of the joint policy)."""
        return self.joint_model.policy.pi_h


class MAIL(AdversarialReconstruction):
    """Multi-agent adversarial imitation learning (Shi et al., AAAI 2019): DEMER without the hidden confounder.

    The joint policy is ``pi_b(o_A, a_A)``; to keep the complexity of DEMER's ``pi_b o pi_h`` (paper §5.1), its
    actor has twice the hidden layers of ``net_arch`` unless ``joint_net_arch`` says otherwise.

    Parameters: see :class:`~sb3_demer.trainer.AdversarialReconstruction` (``hidden_dim`` is fixed to 0).
    """

    method_name = "MAIL"

    def __init__(self, data: TrajectoryDataset, transition: Transition, **kwargs: Any) -> None:
        if kwargs.pop("hidden_dim", 0):
            raise ValueError("hidden_dim: MAIL has no hidden confounder; use DEMER for hidden_dim > 0")
        net_arch = kwargs.get("net_arch") or [64, 64]
        kwargs.setdefault("joint_net_arch", list(net_arch) * 2)
        super().__init__(data, transition, hidden_dim=0, **kwargs)
