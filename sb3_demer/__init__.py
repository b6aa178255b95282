"""sb3-demer: rebuild an RL environment with hidden confounders from logged data, on Stable-Baselines3.

Implements DEMER (Shang et al., KDD 2019) and the baselines MAIL, GAIL and SUP.  Each produces a
:class:`ReconstructedWorld`; see ``docs/design.md`` for a map of the modules.
"""

import importlib
from typing import Any

import gymnasium as gym

__version__ = "0.2.0"

#: public name -> the module that defines it; imported on first use (PEP 562), so that the modules that need only the
#: standard library (``sb3_demer.config``, ``sb3_demer.options``, ``sb3_demer.recipes``, ``sb3_demer.fit``) import
#: without torch, and ``train.py --help`` stays fast
_EXPORTS = {
    "GAIL": "baselines", "SUP": "baselines",
    "AdversarialConfig": "config", "BCConfig": "config", "DiscriminatorConfig": "config",
    "LikelihoodConfig": "config", "WorldConfig": "config",
    "DataSpec": "data", "Normalizer": "data", "TrajectoryDataset": "data",
    "DEMER": "demer", "MAIL": "demer",
    "CompatibleDiscriminator": "discriminator", "DiscriminatorCallback": "discriminator",
    "Ensemble": "ensemble",
    "CategoricalCoding": "fields",
    "ConfounderPolicy": "policies",
    "ReconstructedEnv": "reconstructed_env", "ReconstructedVecEnv": "reconstructed_env",
    "Reconstruction": "reconstruction",
    "METHODS": "methods", "load_any": "methods",
    "ReconstructedWorld": "world",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"sb3_demer.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sb3_demer' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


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
