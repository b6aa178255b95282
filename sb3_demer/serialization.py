"""The saved-file format: one zip of JSON metadata, ``.npz`` arrays and torch state dicts; nothing executable.

Layout (format 2)::

    meta.json            format_version, method, world config, training config and counters
    spec.npz             the data statistics the world keeps (start states, lengths, normalisers, ranges)
    latents.npz          the logged users' posterior draws (``start_latents="posterior"`` only)
    joint.pt, policy_a.pt                           the world's networks (pi_hb; pi_a where learned)
    joint_optimizer.pt, policy_a_optimizer.pt,
    disc_discriminator.pt, disc_optimizer.pt         what further training needs (not read to predict)
    train_state.{json,npz,pt}                        a checkpoint's mid-training state (checkpoints only)

Arrays are read with ``allow_pickle=False`` and tensors with ``torch.load(weights_only=True)``: loading never runs
code from the file.  Files are written to ``<path>.tmp`` and renamed, so an interrupted write never leaves a
corrupt file.  Format 1 files (sb3-demer before the world/trainer split) load: :func:`migrate` maps their flat
``config`` onto the typed configurations.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import time
import zipfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th

FORMAT_VERSION = 2
#: format versions this version reads
READABLE_VERSIONS = (1, 2)
#: keys of a format-1 ``config`` that describe the world's networks; the others configured training
_V1_WORLD_KEYS = ("hidden_dim", "net_arch", "joint_net_arch", "activation_fn", "policy_kwargs", "learn_platform",
                  "act_b_margin")
_V1_TRAINER_KEYS = ("algo", "n_envs", "n_generator_steps", "agent_kwargs", "bc_warmstart_epochs", "seed")


@dataclass
class SavedFile:
    """The parsed content of a saved file: ``meta`` (JSON), ``arrays`` (per ``.npz``) and ``tensors`` (per ``.pt``)."""

    path: str
    meta: dict[str, Any]
    arrays: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    tensors: dict[str, Any] = field(default_factory=dict)
    train_json: dict[str, Any] | None = None

    @property
    def is_checkpoint(self) -> bool:
        return self.train_json is not None


def write_file(path: str | os.PathLike, meta: dict[str, Any], arrays: dict[str, dict[str, np.ndarray]],
               tensors: dict[str, Any], train_json: dict[str, Any] | None = None) -> None:
    """Write one zip atomically (``<path>.tmp``, then renamed); parent folders are created, as SB3's save does."""
    path = os.fspath(path)
    meta = {"format_version": FORMAT_VERSION, **meta, "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S")}
    tmp = f"{path}.tmp"
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        # Values JSON cannot hold (a schedule function, say) are kept as their repr, for information only.
        zf.writestr("meta.json", json.dumps(meta, indent=2, default=repr))
        if train_json is not None:
            zf.writestr("train_state.json", json.dumps(train_json))
        for name, group in arrays.items():
            buf = io.BytesIO()
            np.savez(buf, **group)
            zf.writestr(f"{name}.npz", buf.getvalue())
        for name, state in tensors.items():
            buf = io.BytesIO()
            th.save(state, buf)
            zf.writestr(f"{name}.pt", buf.getvalue())
    os.replace(tmp, path)


def read_file(path: str | os.PathLike, method: str | None = None, required: tuple[str, ...] = ("joint",)) -> SavedFile:
    """Parse a saved file without building anything; refuse unsafe, incomplete or foreign files.

    :param method: the method the caller expects (``None``: any)
    :param required: the weights a complete file of that kind holds besides ``spec.npz`` (a world: ``joint``)
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"path: no such file {path!r}")
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            meta = migrate(json.loads(zf.read("meta.json")), path)
            if method is not None and meta.get("method") != method:
                raise ValueError(f"{path}: holds a {meta.get('method')} model, not {method}; "
                                 f"use {meta.get('method')}.load (or sb3_demer.load_any)")
            arrays = {}
            for name in (n for n in names if n.endswith(".npz")):
                with np.load(io.BytesIO(zf.read(name)), allow_pickle=False) as f:
                    arrays[name[:-4]] = {k: f[k] for k in f.files}
            # weights_only: tensors and plain containers only, no code objects (see SB3's own loading)
            tensors = {n[:-3]: th.load(io.BytesIO(zf.read(n)), map_location="cpu", weights_only=True)
                       for n in names if n.endswith(".pt")}
            train_json = json.loads(zf.read("train_state.json")) if "train_state.json" in names else None
    except (zipfile.BadZipFile, KeyError, EOFError, json.JSONDecodeError, RuntimeError, OSError,
            pickle.UnpicklingError) as err:
        raise ValueError(f"{path}: not a complete, safe sb3_demer file ({type(err).__name__}: {err})") from err
    missing = [f"{n}.pt" for n in required if n not in tensors] + ([] if "spec" in arrays else ["spec.npz"])
    if missing:
        raise ValueError(f"{path}: not a complete, safe sb3_demer file (no {' or '.join(missing)})")
    return SavedFile(path, meta, arrays, tensors, train_json)


def migrate(meta: dict[str, Any], path: str = "") -> dict[str, Any]:
    """``meta.json`` of any readable format in the current layout (``world``, ``training``, ``num_timesteps``)."""
    version = meta.get("format_version")
    if version not in READABLE_VERSIONS:
        raise ValueError(f"{path}: expected format_version in {list(READABLE_VERSIONS)}, found {version!r}; "
                         f"load it with the sb3_demer version that wrote it and save it again")
    if version == 2:
        return meta
    config = dict(meta["config"])
    method = meta["method"]
    world = {"method": method, **{k: config[k] for k in _V1_WORLD_KEYS if k in config}}
    if method == "SUP":
        training = {"kind": "bc", "config": {**config.get("sup", {}), "seed": config.get("seed")},
                    "num_timesteps": int(sum(meta.get("num_timesteps", {}).values()))}
    else:
        disc = {"net_arch": config.get("disc_net_arch"), **config.get("disc_kwargs", {})}
        disc.pop("n_generator_steps", None)
        training = {"kind": "adversarial", "config": {k: config[k] for k in _V1_TRAINER_KEYS if k in config},
                    "disc": disc, "num_timesteps": meta.get("num_timesteps", {})}
    return {"format_version": 1, "method": method, "world": world, "training": training,
            "num_timesteps": int(sum(meta.get("num_timesteps", {}).values()))}


def saved_method(path: str | os.PathLike) -> str:
    """The ``method`` recorded in a saved file (``"DEMER"``, ``"MAIL"``, ...)."""
    try:
        with zipfile.ZipFile(os.fspath(path)) as zf:
            return str(json.loads(zf.read("meta.json"))["method"])
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, FileNotFoundError) as err:
        raise ValueError(f"{os.fspath(path)}: not a readable sb3_demer file ({err})") from err
