"""What every experiment's settings share, and building them from a named preset plus overrides."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

C = TypeVar("C", bound="RunSettings")


@dataclass
class RunSettings:
    """Where an experiment writes, how it shows progress and how it uses the cores."""

    out_dir: str = "logs"
    """folder that receives the run folder"""
    run_name: str | None = None
    """run folder name (default ``<experiment>__<preset>__<time>``)"""
    progress_bar: bool = True
    """show a progress bar"""
    workers: int = 2
    """training jobs run at once in separate processes (1: in this process)"""
    torch_threads: int = 1
    """torch threads per job (0: torch's default); one per process avoids thread oversubscription"""
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    """extra keyword arguments of the reconstruction constructors"""
    likelihood_lr: float = 0.0
    """adversarial methods: weight (Adam step size) of the likelihood term (0: the paper's plain algorithm)"""
    likelihood_steps: int = 1
    """adversarial methods: steps of the likelihood term after each policy update"""
    val_fraction: float = 0.0
    """adversarial methods: share of training episodes held out to keep the best iterate (0: the last iterate)"""
    bc_warmstart_epochs: int = 0
    """adversarial methods: epochs of the marginal-likelihood warm start (0: none)"""
    adversarial_updates: bool = True
    """adversarial methods: ``False`` trains by the likelihood term alone (an ablation)"""


def grounding_kwargs(cfg: RunSettings) -> dict[str, Any]:
    """The likelihood-grounding settings of an experiment as constructor arguments (only the ones that are on)."""
    on = {"likelihood_lr": cfg.likelihood_lr, "likelihood_steps": cfg.likelihood_steps,
          "val_fraction": cfg.val_fraction, "bc_warmstart_epochs": cfg.bc_warmstart_epochs,
          "adversarial_updates": cfg.adversarial_updates}
    defaults = {f.name: f.default for f in dataclasses.fields(RunSettings)}
    return {k: v for k, v in on.items() if v != defaults[k]}


#: constructor arguments only the adversarial methods take (SUP trains by maximum likelihood)
ADVERSARIAL_ONLY = ("algo", "n_envs", "n_generator_steps", "disc_kwargs", "disc_net_arch", "agent_kwargs",
                    "bc_warmstart_epochs", "likelihood_lr", "likelihood_steps", "likelihood_batch_size",
                    "likelihood_samples", "val_fraction", "select_every", "adversarial_updates")


def method_kwargs(method: str, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """An experiment's shared constructor arguments, less those ``METHODS[method]`` does not take."""
    from sb3_demer import METHODS
    from sb3_demer.demer import AdversarialReconstruction

    if issubclass(METHODS[method], AdversarialReconstruction):
        return dict(kwargs)
    return {k: v for k, v in kwargs.items() if k not in ADVERSARIAL_ONLY}


def from_preset(cls: type[C], presets: Mapping[str, Mapping[str, Any]], preset: str, overrides: Mapping[str, Any],
                experiment: str, methods: Iterable[str]) -> C:
    """``cls(preset=preset, **presets[preset], **overrides)``, refusing unknown presets, fields and methods.

    ``None`` overrides are ignored (an unset command-line flag).
    """
    if preset not in presets:
        raise ValueError(f"preset: expected one of {sorted(presets)}, found {preset!r}")
    values = {**presets[preset], **{k: v for k, v in overrides.items() if v is not None}}
    unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"unknown {experiment} setting(s) {sorted(unknown)}")
    cfg = cls(preset=preset, **values)  # type: ignore[call-arg]
    allowed = sorted(methods)
    bad = [m for m in cfg.methods if m not in allowed]  # type: ignore[attr-defined]
    if bad:
        raise ValueError(f"methods: expected a subset of {allowed}, found {bad}")
    return cfg
