"""A trainer's mid-training state as a saved file's ``train_state.{json,npz,pt}``, and back.

A trainer's ``get_state()`` is a nested dict of JSON values, numpy arrays and torch tensors (the trainers ask each
component for its own: :meth:`Agent.get_state <sb3_demer.training.agents.Agent.get_state>`, the simulators'
``get_state``, the discriminator's).  :func:`split` files each leaf where the file format can hold it without pickle
(arrays in ``.npz``, tensors in a ``weights_only`` ``.pt``, the rest as JSON) and :func:`join` puts it back together.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

_ARRAY, _TENSOR = "__array__", "__tensor__"


def split(state: dict[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, th.Tensor]]:
    """``(json, arrays, tensors)``: arrays and tensors replaced by references to flat keys."""
    arrays: dict[str, np.ndarray] = {}
    tensors: dict[str, th.Tensor] = {}

    def walk(value: Any, path: str) -> Any:
        if isinstance(value, dict):
            return {k: walk(v, f"{path}/{k}" if path else str(k)) for k, v in value.items()}
        if isinstance(value, np.ndarray):
            arrays[path] = value
            return {_ARRAY: path}
        if isinstance(value, th.Tensor):
            tensors[path] = value
            return {_TENSOR: path}
        return value

    return walk(state, ""), arrays, tensors


def join(json_state: dict[str, Any], arrays: dict[str, np.ndarray], tensors: dict[str, th.Tensor]) -> dict[str, Any]:
    """The inverse of :func:`split`."""

    def walk(value: Any) -> Any:
        if isinstance(value, dict):
            if set(value) == {_ARRAY}:
                return arrays[value[_ARRAY]]
            if set(value) == {_TENSOR}:
                return tensors[value[_TENSOR]]
            return {k: walk(v) for k, v in value.items()}
        return value

    return walk(json_state)


def global_rng_state() -> dict[str, Any]:
    """numpy's and torch's global generators (SB3 samples actions and minibatches from them)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"numpy": {"kind": kind, "keys": keys, "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)},
            "torch": th.get_rng_state()}


def set_global_rng_state(state: dict[str, Any]) -> None:
    g = state["numpy"]
    np.random.set_state((g["kind"], np.asarray(g["keys"], np.uint32), g["pos"], g["has_gauss"], g["cached"]))
    th.set_rng_state(state["torch"])
