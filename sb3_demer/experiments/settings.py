"""What every experiment's settings share, and building them from a named preset plus overrides."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

from sb3_demer.config import merge_kwargs  # noqa: F401 (the experiments' constructor arguments are merged by it)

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
    engine: str = "process"
    """where the jobs run: ``"process"`` (worker processes of this machine) or ``"ray"`` (Ray tasks; the extra)"""
    address: str | None = None
    """with ``engine="ray"``: an existing Ray cluster (``None``: Ray starts in-process on this machine)"""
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
    """adversarial methods: ``False`` trains by the likelihood term alone inside Algorithm 1 (an ablation)"""
    trainer: str = "adversarial"
    """adversarial methods: ``"likelihood"`` fits their networks by maximum marginal likelihood of the logs alone,
    no simulation (their budget is then ``sup_epochs`` epochs, with SUP's early stop)"""
    platform_min_std: float = 0.0
    """adversarial methods: floor on ``pi_a``'s standard deviation, normalised units (0: none)"""
    replay_fraction: float = 0.0
    """adversarial methods: share of the response agent's trajectories replaying the logged programs (0: none)"""
    random_starts: bool = False
    """adversarial methods: simulations start at random logged steps, not only the episodes' first ones"""
    terminal_at_end: bool = False
    """adversarial methods: the episodes' last step is terminal (no value bootstrap)"""
    act_a_margin: float = 0.0
    """DEMER and MAIL: widen ``pi_a``'s training box by this fraction of the logged range on each side"""
    gradient_penalty: float = 0.0
    """adversarial methods: weight of the discriminator's gradient penalty (0: none)"""
    disc_all_rollouts: bool = False
    """adversarial methods: the discriminator's generated samples from all K rollouts, not only the last"""


@dataclass
class WorldExperimentSettings(RunSettings):
    """What the experiments on a ground-truth world share (driver, sessions): its logs, the reconstructions, and the
    platform policies trained in every rebuilt world with one algorithm and budget."""

    preset: str = "quick"
    """named preset the other fields started from (see the experiment's ``PRESETS``)"""
    methods: tuple[str, ...] = ("SUP", "GAIL", "MAIL", "DEMER")
    """reconstruction methods compared"""
    seed: int = 0
    """seed of the reconstructions, the platform policies and the evaluations"""
    data_seed: int = 2019
    """seed of the true world's population and of the logs"""
    horizon: int = 14
    """the longest episode, in steps"""
    iterations: int = 120
    """reconstruction iterations (K generator steps of each agent + one discriminator step)"""
    algo: str = "TRPO"
    """SB3 algorithm of the reconstructions' agents"""
    n_envs: int = 100
    """N, simulated trajectories per generator step"""
    n_generator_steps: int = 3
    """K, generator steps per discriminator step"""
    sup_epochs: int = 200
    """SUP's epoch budget (it stops earlier on its held-out likelihood)"""
    policy_algo: str = "PPO"
    """SB3 algorithm of every platform policy (the same in every world)"""
    policy_timesteps: int = 150_000
    """environment steps of every platform policy (the same in every world)"""
    policy_n_envs: int = 256
    """parallel trajectories of the platform-policy training worlds"""
    ll_samples: int = 256
    """Monte-Carlo draws of the hidden noise for DEMER's log-likelihood"""


def counts_logged_samples(cfg: RunSettings, method: str) -> bool:
    """Whether ``method``'s budget counts logged samples (SUP, and every method with ``trainer="likelihood"``) rather
    than simulated steps."""
    return method == "SUP" or cfg.trainer == "likelihood"


def recon_budget(cfg: WorldExperimentSettings, method: str, n_steps: int) -> int:
    """Steps of one reconstruction: SUP and the likelihood trainer count logged samples (``sup_epochs`` epochs of
    ``n_steps``), the others simulated steps of both agents (``iterations`` iterations of episodes of ``horizon``
    steps)."""
    if counts_logged_samples(cfg, method):
        return cfg.sup_epochs * n_steps
    return cfg.iterations * method_class(method).iteration_steps(cfg.n_generator_steps, cfg.n_envs, cfg.horizon)


def job_context(cfg: RunSettings, run_dir: str, queue: Any, job: int) -> tuple[Any, bool, str]:
    """What every training job of an experiment sets up first (in its worker process when ``workers > 1``): its torch
    threads; ``(callback, progress_bar, tensorboard folder)``: the progress reporter to the parent (``None`` when
    the job runs in this process) and whether the job shows its own bar."""
    import torch as th

    from sb3_demer.jobs import ProgressReporter

    if cfg.torch_threads:
        th.set_num_threads(cfg.torch_threads)
    callback = ProgressReporter(queue, job) if queue is not None else None
    return callback, cfg.progress_bar and queue is None, os.path.join(run_dir, "tb")


def train_reconstruction(cfg: WorldExperimentSettings, method: str, data: Any, transition: Any, path: str, *,
                         seed: int, tensorboard_log: str, tb_log_name: str, callback: Any = None,
                         progress_bar: bool = False, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One reconstruction job of an experiment: ``method`` (or a variant) built with the experiment's shared
    constructor arguments (its algorithm, ``N``, ``K``, the training options that are on, ``extra``, then
    ``model_kwargs``), trained for :func:`recon_budget` and saved to ``path``; returns its timing row."""
    import time

    t0 = time.perf_counter()
    shared = merge_kwargs({"algo": cfg.algo, "n_envs": cfg.n_envs, "n_generator_steps": cfg.n_generator_steps},
                          training_kwargs(cfg), dict(extra or {}), cfg.model_kwargs)
    model = method_class(method)(data, transition, seed=seed, tensorboard_log=tensorboard_log,
                                 **method_kwargs(method, shared))
    budget = recon_budget(cfg, method, data.n_steps)
    model.learn(budget, callback=callback, tb_log_name=tb_log_name, progress_bar=progress_bar)
    model.save(path)
    return {"train_seconds": time.perf_counter() - t0, "num_timesteps": int(model.num_timesteps), "budget": budget}


def write_period_logs(world: Any, run_dir: str, seed: int) -> dict[str, str]:
    """A ground-truth world's training- and test-period logs (``world.generate_logs(period, seed)``) written as
    long-format parquet, ``<run_dir>/data/<period>.parquet``; returns their paths."""
    os.makedirs(os.path.join(run_dir, "data"), exist_ok=True)
    paths = {}
    for period in ("train", "test"):
        paths[period] = os.path.join(run_dir, "data", f"{period}.parquet")
        world.generate_logs(period, seed=seed).to_parquet(paths[period], index=False)
    return paths


#: settings of :class:`~sb3_demer.config.AdversarialConfig` an experiment passes on when they are not the default
GROUNDING_FIELDS = ("likelihood_lr", "likelihood_steps", "val_fraction", "bc_warmstart_epochs", "adversarial_updates",
                    "platform_min_std", "replay_fraction", "random_starts", "terminal_at_end")
#: every training option beyond the paper an experiment takes: those, the world's and the discriminator's
TRAINING_OPTIONS = (*GROUNDING_FIELDS, "act_a_margin", "gradient_penalty", "disc_all_rollouts", "trainer")
#: the discriminator's options, experiment field -> :class:`~sb3_demer.config.DiscriminatorConfig` field
_DISC_OPTIONS = {"gradient_penalty": "gradient_penalty", "disc_all_rollouts": "all_rollouts"}


def _changed(cfg: RunSettings, names: Iterable[str]) -> dict[str, Any]:
    defaults = {f.name: f.default for f in dataclasses.fields(RunSettings)}
    return {k: getattr(cfg, k) for k in names if getattr(cfg, k) != defaults[k]}


def grounding_kwargs(cfg: RunSettings) -> dict[str, Any]:
    """The trainer's settings beyond the paper that are on, as :class:`~sb3_demer.config.AdversarialConfig`
    arguments (the likelihood grounding, the replay, the starts, the std floor, the terminal end)."""
    return _changed(cfg, GROUNDING_FIELDS)


def training_kwargs(cfg: RunSettings) -> dict[str, Any]:
    """Every training option beyond the paper that is on, as constructor arguments of the adversarial methods
    (the discriminator's under ``disc_kwargs``); the configurations refuse bad values here, before training."""
    from sb3_demer.config import AdversarialConfig, DiscriminatorConfig, WorldConfig

    out = grounding_kwargs(cfg)
    AdversarialConfig(**out)
    out.update(_changed(cfg, ("act_a_margin", "trainer")))
    WorldConfig(act_a_margin=cfg.act_a_margin)
    from sb3_demer.config import TRAINERS

    if cfg.trainer not in TRAINERS:
        raise ValueError(f"trainer: expected one of {TRAINERS}, found {cfg.trainer!r}")
    disc = {_DISC_OPTIONS[k]: v for k, v in _changed(cfg, _DISC_OPTIONS).items()}
    DiscriminatorConfig(**disc)
    if disc:
        out["disc_kwargs"] = disc
    return out


#: constructor arguments only the adversarial methods take (SUP trains by maximum likelihood)
ADVERSARIAL_ONLY = ("algo", "n_envs", "n_generator_steps", "disc_kwargs", "disc_net_arch", "agent_kwargs",
                    "bc_warmstart_epochs", "likelihood_lr", "likelihood_steps", "likelihood_batch_size",
                    "likelihood_samples", "val_fraction", "select_every", "adversarial_updates", "platform_min_std",
                    "replay_fraction", "random_starts", "terminal_at_end", "act_a_margin", "trainer",
                    "likelihood_kwargs")


#: variants the experiments compare beside the four methods: name -> (method, its constructor arguments)
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "DEMER-mem": ("DEMER", {"hidden_memory": True}),
    "DEMER-dc": ("DEMER", {"hidden_memory": True, "deconfound": True}),  # the deconfounding world (likelihood trainer)
}


def experiment_methods() -> tuple[str, ...]:
    """The names an experiment's ``methods`` may hold: the four methods, then the :data:`VARIANTS`."""
    from sb3_demer.config import METHOD_NAMES

    return (*METHOD_NAMES, *VARIANTS)


def method_class(name: str) -> Any:
    """The reconstruction class behind a method or variant name (``"DEMER-mem"`` -> :class:`~sb3_demer.DEMER`)."""
    from sb3_demer.methods import METHODS

    return METHODS[VARIANTS[name][0] if name in VARIANTS else name]


def method_kwargs(method: str, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """An experiment's shared constructor arguments for a method or variant: less those its class does not take,
    plus the variant's own."""
    from sb3_demer.demer import AdversarialReconstruction

    own = VARIANTS[method][1] if method in VARIANTS else {}
    if issubclass(method_class(method), AdversarialReconstruction):
        return {**kwargs, **own}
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
    from sb3_demer.jobs import ENGINES

    if cfg.engine not in ENGINES:
        raise ValueError(f"engine: expected one of {ENGINES}, found {cfg.engine!r}")
    if cfg.engine == "ray":
        from sb3_demer.jobs import require_ray

        require_ray()  # a clear message naming the extra, before any training
    elif cfg.address is not None:
        raise ValueError(f"address: a Ray cluster needs engine 'ray', found engine {cfg.engine!r}")
    allowed = sorted(methods)
    bad = [m for m in cfg.methods if m not in allowed]  # type: ignore[attr-defined]
    if bad:
        raise ValueError(f"methods: expected a subset of {allowed}, found {bad}")
    return cfg
