"""sb3-demer: rebuild an RL environment with hidden confounders from logged data, on Stable-Baselines3.

Implements DEMER (Shang et al., KDD 2019) and the baselines MAIL, GAIL and SUP.  Each produces a
:class:`ReconstructedWorld`; see ``docs/design.md`` for a map of the modules.
"""

import gymnasium as gym

from sb3_demer.baselines import GAIL, SUP
from sb3_demer.config import (
    AdversarialConfig,
    BCConfig,
    DiscriminatorConfig,
    LikelihoodConfig,
    WorldConfig,
)
from sb3_demer.data import DataSpec, Normalizer, TrajectoryDataset
from sb3_demer.demer import DEMER, MAIL
from sb3_demer.discriminator import CompatibleDiscriminator, DiscriminatorCallback
from sb3_demer.ensemble import Ensemble
from sb3_demer.fields import CategoricalCoding
from sb3_demer.policies import ConfounderPolicy
from sb3_demer.reconstructed_env import ReconstructedEnv, ReconstructedVecEnv
from sb3_demer.reconstruction import Reconstruction
from sb3_demer.methods import METHODS, load_any
from sb3_demer.world import ReconstructedWorld

__version__ = "0.2.0"

if "sb3_demer/Reconstructed-v0" not in gym.registry:
    gym.register(id="sb3_demer/Reconstructed-v0", entry_point="sb3_demer.methods:make_reconstructed_env")

__all__ = [
    "DEMER",
    "GAIL",
    "MAIL",
    "METHODS",
    "SUP",
    "AdversarialConfig",
    "BCConfig",
    "CategoricalCoding",
    "CompatibleDiscriminator",
    "ConfounderPolicy",
    "DataSpec",
    "DiscriminatorCallback",
    "DiscriminatorConfig",
    "Ensemble",
    "LikelihoodConfig",
    "Normalizer",
    "ReconstructedEnv",
    "ReconstructedVecEnv",
    "ReconstructedWorld",
    "Reconstruction",
    "TrajectoryDataset",
    "WorldConfig",
    "load_any",
]
