"""The method registry (name -> reconstruction class), loading a saved reconstruction with the class that saved it,
and the rebuilt world of a saved file as a registered Gymnasium environment.

The registry lives here, not in the package's ``__init__``, so that the modules that look a class up by its name
(ensembles, sweeps, the experiments) import it from a module that imports none of them back.
"""

from __future__ import annotations

import os
from typing import Any

from sb3_demer.baselines import GAIL, SUP
from sb3_demer.config import METHOD_NAMES
from sb3_demer.demer import DEMER, MAIL
from sb3_demer.reconstruction import Reconstruction
from sb3_demer.serialization import saved_method

#: name -> class, in :data:`~sb3_demer.config.METHOD_NAMES` order
METHODS: dict[str, type[Reconstruction]] = {
    name: cls for name in METHOD_NAMES for cls in (DEMER, MAIL, GAIL, SUP) if cls.method_name == name}


def load_any(path: str | os.PathLike, **kwargs: Any) -> Any:
    """Load a saved reconstruction with the class that saved it; ``kwargs`` go to its ``load``."""
    method = saved_method(path)
    if method not in METHODS:
        raise ValueError(f"{os.fspath(path)}: unknown method {method!r}, expected one of {sorted(METHODS)}")
    return METHODS[method].load(path, **kwargs)


def make_reconstructed_env(path: str | os.PathLike, transition: Any, reward_fn: Any,
                           deterministic_response: bool = False) -> Any:
    """Entry point of ``gymnasium.make("sb3_demer/Reconstructed-v0", path=..., transition=..., reward_fn=...)``: the
    saved world's :class:`~sb3_demer.reconstructed_env.ReconstructedEnv`."""
    model = load_any(path, transition=transition)
    return model.make_env(reward_fn=reward_fn, deterministic_response=deterministic_response)
