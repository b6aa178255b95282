"""What "a world" offers, as ``typing.Protocol`` classes: a :class:`~sb3_demer.world.ReconstructedWorld`, the method
facades (:class:`~sb3_demer.DEMER`, :class:`~sb3_demer.MAIL`, :class:`~sb3_demer.GAIL`, :class:`~sb3_demer.SUP`)
and an :class:`~sb3_demer.ensemble.Ensemble` all are a :class:`World`.  Consumers (the certificate, the uncertainty
scores, the metrics, ``fit``) type their arguments with these and test an optional capability with ``isinstance``
(the protocols are runtime-checkable) instead of probing attribute names.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class World(Protocol):
    """A rebuilt world: its logs' statistics, the response model, its likelihood, and a batched simulator."""

    @property
    def spec(self) -> Any:
        """The :class:`~sb3_demer.data.DataSpec` of the logs it was rebuilt from."""

    @property
    def learns_platform(self) -> bool:
        """Whether it has a learned model of the logged platform policy (:class:`PlatformModel`)."""

    def predict_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                         generator: Any = None) -> np.ndarray:
        """Responses ``(n, act_b_dim)`` to platform actions ``act_a`` at observations ``obs`` (raw units)."""

    def log_prob_b(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray, n_samples: int = 64,
                   seed: int = 0) -> np.ndarray:
        """``log p(a_B | o_A, a_A)`` per row."""

    def make_vec_env(self, n_envs: int, reward_fn: Any, transition: Any = None, deterministic_response: bool = False,
                     seed: int | None = None, penalty: Any = None, penalty_coef: float = 1.0,
                     halt_threshold: float | None = None, halt_penalty: float = 0.0) -> Any:
        """The world as a batched SB3 ``VecEnv`` for a platform policy, its reward optionally penalised."""


@runtime_checkable
class PlatformModel(World, Protocol):
    """A world with a learned model ``pi_a`` of the logged platform policy (DEMER, MAIL)."""

    def predict_action_a(self, obs: np.ndarray, deterministic: bool = True, generator: Any = None) -> np.ndarray:
        """Platform actions of ``pi_a``."""

    def log_prob_a(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        """``log pi_a(a_A | o_A)`` per row."""


@runtime_checkable
class MemberWorlds(World, Protocol):
    """Several worlds answering together (an :class:`~sb3_demer.ensemble.Ensemble`)."""

    members: list[Any]

    def member_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                        generator: Any = None) -> np.ndarray:
        """Every member's responses ``(E, n, act_b_dim)``."""


@runtime_checkable
class DiscriminatorHolder(Protocol):
    """A reconstruction that keeps its discriminator (DEMER, MAIL, GAIL; an ensemble of them)."""

    def discriminator_score(self) -> Any:
        """The discriminator as an uncertainty score ``(obs, act_a) -> (n,)``."""


__all__ = ["DiscriminatorHolder", "MemberWorlds", "PlatformModel", "World"]
