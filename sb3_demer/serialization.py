"""Loading a saved world without knowing which method wrote it."""

from __future__ import annotations

import json
import os
import zipfile
from typing import Any


def saved_method(path: str | os.PathLike) -> str:
    """The ``method`` recorded in a saved file (``"DEMER"``, ``"MAIL"``, ...)."""
    try:
        with zipfile.ZipFile(os.fspath(path)) as zf:
            return str(json.loads(zf.read("meta.json"))["method"])
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, FileNotFoundError) as err:
        raise ValueError(f"{os.fspath(path)}: not a readable sb3_demer file ({err})") from err


def load_any(path: str | os.PathLike, **kwargs: Any) -> Any:
    """Load a saved reconstruction with the class that saved it; ``kwargs`` go to its ``load``."""
    from sb3_demer import METHODS

    method = saved_method(path)
    if method not in METHODS:
        raise ValueError(f"{os.fspath(path)}: unknown method {method!r}, expected one of {sorted(METHODS)}")
    return METHODS[method].load(path, **kwargs)
