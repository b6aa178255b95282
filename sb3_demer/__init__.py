"""sb3-demer: rebuild an RL environment with hidden confounders from logged data, on Stable-Baselines3.

Implements DEMER (Shang et al., KDD 2019) and the baselines MAIL, GAIL and SUP.
"""

import gymnasium as gym

from sb3_demer.baselines import GAIL, SUP
from sb3_demer.data import DataSpec, Normalizer, TrajectoryDataset
from sb3_demer.demer import DEMER, MAIL
from sb3_demer.discriminator import CompatibleDiscriminator, DiscriminatorCallback
from sb3_demer.policies import ConfounderPolicy
from sb3_demer.reconstructed_env import ReconstructedEnv, ReconstructedVecEnv
from sb3_demer.serialization import load_any

__version__ = "0.1.0"

METHODS = {"DEMER": DEMER, "MAIL": MAIL, "GAIL": GAIL, "SUP": SUP}

if "sb3_demer/Reconstructed-v0" not in gym.registry:
    gym.register(id="sb3_demer/Reconstructed-v0", entry_point="sb3_demer.reconstructed_env:make_reconstructed_env")

__all__ = [
    "DEMER",
    "GAIL",
    "MAIL",
    "SUP",
    "CompatibleDiscriminator",
    "ConfounderPolicy",
    "DataSpec",
    "DiscriminatorCallback",
    "Normalizer",
    "ReconstructedEnv",
    "ReconstructedVecEnv",
    "TrajectoryDataset",
    "load_any",
]
