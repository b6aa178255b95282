"""What every experiment's settings share, and building them from a named preset plus overrides."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, TypeVar

from sb3_demer.config import (  # noqa: F401 (merge_kwargs: the experiments' constructor arguments are merged by it)
    TRAINERS,
    AdversarialConfig,
    DiscriminatorConfig,
    MethodOptions,
    WorldConfig,
    merge_kwargs,
)
from sb3_demer.options import derive, documented, option, public_name

C = TypeVar("C", bound="RunSettings")


#: the training options beyond the paper that every experiment and task of ``train.py`` takes: the fields of the
#: components' configurations with a command-line group (:func:`~sb3_demer.options.option`'s ``cli``), as
#: ``(configuration, field)``
TRAINING_FIELDS = tuple((cls, f) for cls in (AdversarialConfig, WorldConfig, DiscriminatorConfig, MethodOptions)
                        for f in dataclasses.fields(cls) if f.metadata.get("cli"))
#: their names in the experiments' settings and on the command line
TRAINING_OPTIONS = tuple(public_name(f) for _, f in TRAINING_FIELDS)

#: the training options as a dataclass of their own (their docs and defaults from the configurations)
TrainingOptions = dataclasses.make_dataclass(
    "TrainingOptions", [(public_name(f), f.type, derive(cls, f.name)) for cls, f in TRAINING_FIELDS])
TrainingOptions.__module__ = __name__
TrainingOptions.__doc__ = "The training options beyond the paper, off by default (:data:`TRAINING_FIELDS`)."

RUN = "run"


@documented
@dataclass
class RunSettings(TrainingOptions):  # type: ignore[misc,valid-type]
    """What every experiment's settings share: the reconstructions compared and their budget, the training options
    beyond the paper (:class:`TrainingOptions`), where the run is written, how it shows progress and how it uses the
    cores."""

    preset: str = option("quick", "named preset the other fields started from (see the experiment's ``PRESETS``)")
    methods: tuple[str, ...] = option(("SUP", "GAIL", "MAIL", "DEMER"), "reconstruction methods compared")
    iterations: int = option(120, "iterations of every adversarial reconstruction (K generator steps of each agent, "
                                  "then one discriminator step)", cli="reconstruction", minimum=1)
    algo: str = derive(AdversarialConfig, "algo", cli="reconstruction", choices=("TRPO", "PPO", "A2C"))
    n_envs: int = derive(AdversarialConfig, "n_envs", 100, cli="reconstruction", flag="--N")
    n_generator_steps: int = derive(AdversarialConfig, "n_generator_steps", cli="reconstruction", flag="--K")
    sup_epochs: int = option(200, "epoch budget of SUP and of the likelihood trainer (they stop earlier on their "
                                  "held-out likelihood)")
    data_seed: int = option(2019, "seed of the logged data")
    out_dir: str = option("logs", "folder that receives the run folder", cli=RUN, flag="--out")
    run_name: str | None = option(None, "run folder name (default ``<experiment>__<preset>__<time>``)", cli=RUN)
    progress_bar: bool = option(True, "show the progress bars", cli=RUN, flag="--no-progress")
    workers: int = option(2, "training jobs run at once in separate processes (1: in this process)", cli=RUN,
                          minimum=1)
    engine: str = option("process", "where the jobs run: ``\"process\"`` (worker processes of this machine) or "
                                    "``\"ray\"`` (Ray tasks; the ``[ray]`` extra)", cli=RUN, choices=("process", "ray"))
    address: str | None = option(None, "with ``engine=\"ray\"``: an existing Ray cluster (``None``: Ray starts "
                                       "in-process on this machine)", cli=RUN)
    torch_threads: int = option(1, "torch threads per job (0: torch's default); one per process avoids thread "
                                   "oversubscription")
    model_kwargs: dict[str, Any] = option(doc="extra keyword arguments of the reconstruction constructors",
                                          factory=dict)


@documented
@dataclass
class WorldExperimentSettings(RunSettings):
    """What the experiments on a ground-truth world share (driver, sessions, recommender): its logs, the
    reconstructions, and the platform policies trained in every rebuilt world with one algorithm and budget."""

    seed: int = option(0, "seed of the reconstructions, the platform policies and the evaluations", cli="experiment")
    horizon: int = option(14, "the longest episode, in steps")
    policy_algo: str = option("PPO", "SB3 algorithm of every platform policy (the same in every world)",
                              cli="experiment", choices=("PPO", "TRPO", "A2C"))
    policy_timesteps: int = option(150_000, "environment steps of every platform policy (the same in every world)",
                                   cli="experiment", minimum=1)
    policy_n_envs: int = option(256, "parallel trajectories of the platform-policy training worlds")
    policy_warm_start: bool = option(False, "start every platform policy (the oracle's too) as the logged policy: its "
                                            "actor fitted to the training logs' actions by maximum likelihood "
                                            "(``train_platform_policy(warm_start=...)``)")
    ll_samples: int = option(256, "Monte-Carlo draws of the hidden noise for DEMER's log-likelihood")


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


def certifier(train: Any, test: Any, worlds: list[Any], reward_fn: Any, transition: Any, seed: int) -> Any:
    """An experiment's certificate: every rebuilt world checked on the held-out logs, the confounding test run on all
    the logs (both periods of the same logged policy, as ``fit`` runs it: its power grows with the logs); on
    confounded logs a deconfounding world that accounts for the confounding may judge (``on_confounded="check"``)."""
    from sb3_demer.certificate import Certifier
    from sb3_demer.confounding import confounding_test
    from sb3_demer.data import concat

    test_of_all = confounding_test(concat(train, test), seed=seed)
    return Certifier(test, worlds, reward_fn, transition, confounding=test_of_all, seed=seed, on_confounded="check")


def write_period_logs(world: Any, run_dir: str, seed: int) -> dict[str, str]:
    """A ground-truth world's training- and test-period logs (``world.generate_logs(period, seed)``) written as
    long-format parquet, ``<run_dir>/data/<period>.parquet``; returns their paths."""
    os.makedirs(os.path.join(run_dir, "data"), exist_ok=True)
    paths = {}
    for period in ("train", "test"):
        paths[period] = os.path.join(run_dir, "data", f"{period}.parquet")
        world.generate_logs(period, seed=seed).to_parquet(paths[period], index=False)
    return paths


def _changed(cfg: RunSettings) -> dict[type, dict[str, Any]]:
    """The training options that differ from their defaults, by the configuration that owns them (field names)."""
    out: dict[type, dict[str, Any]] = {cls: {} for cls, _ in TRAINING_FIELDS}
    for cls, f in TRAINING_FIELDS:
        if getattr(cfg, public_name(f)) != f.default:
            out[cls][f.name] = getattr(cfg, public_name(f))
    return out


def grounding_kwargs(cfg: RunSettings) -> dict[str, Any]:
    """The adversarial trainer's settings beyond the paper that are on, as :class:`~sb3_demer.config.AdversarialConfig`
    arguments (the likelihood grounding, the replay, the starts, the std floor, the terminal end)."""
    return _changed(cfg)[AdversarialConfig]


def training_kwargs(cfg: RunSettings) -> dict[str, Any]:
    """Every training option beyond the paper that is on, as constructor arguments of the adversarial methods
    (the discriminator's under ``disc_kwargs``); the configurations refuse bad values here, before training."""
    changed = _changed(cfg)
    for cls in (AdversarialConfig, WorldConfig, DiscriminatorConfig):
        cls(**changed[cls])
    method = changed[MethodOptions]
    if method.get("trainer", TRAINERS[0]) not in TRAINERS:
        raise ValueError(f"trainer: expected one of {TRAINERS}, found {method['trainer']!r}")
    out = {**changed[AdversarialConfig], **changed[WorldConfig], **method}
    if changed[DiscriminatorConfig]:
        out["disc_kwargs"] = changed[DiscriminatorConfig]
    return out


class Variant(NamedTuple):
    """A variant an experiment compares beside the four methods: the method, its constructor arguments, its help."""

    method: str
    kwargs: dict[str, Any]
    doc: str


#: DEMER-exo's settings (below), which a further variant extends
_EXO = {"hidden_memory": True, "deconfound": True, "episode_latent": True, "platform_components": 2,
        "action_effect": "linear", "response_obs": "exogenous",
        "likelihood_kwargs": {"response_steps": "unaimed", "aimed_component": True}}

#: :data:`_EXO` with the response fitted on every logged step (the aimed ones left to the hidden state)
_EXO_ALL = {k: v for k, v in _EXO.items() if k != "likelihood_kwargs"}
#: a response linear in the recommender's slate shares, the platform's known map from its scores to the slate
_SHARES = {"action_effect": "mapped", "action_map": "sb3_demer.worlds.recommender:slate_shares"}

#: variants the experiments compare beside the four methods, by name
VARIANTS: dict[str, Variant] = {
    "DEMER-mem": Variant("DEMER", {"hidden_memory": True},
                         "DEMER whose hidden confounder observes its previous hidden action (hidden_memory)"),
    "DEMER-dc": Variant("DEMER", {"hidden_memory": True, "deconfound": True},
                        "the deconfounding DEMER (a persistent hidden state the logged platform policy reads too; "
                        "with the likelihood trainer)"),
    "DEMER-ep": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "episode_latent": True},
                        "the same, its hidden state kept for the whole episode (episode_latent)"),
    "DEMER-mix": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "episode_latent": True,
                                   "platform_components": 2},
                         "the same, its model of the logged policy a mixture of two Gaussians (platform_components)"),
    "DEMER-types": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "hidden_types": 8,
                                     "episode_latent": True},
                           "the deconfounding DEMER whose kept hidden state is one of 8 types, its likelihood summed "
                           "over them exactly (hidden_types)"),
    "SUP-unaimed": Variant("SUP", {"response_steps": "unaimed", "action_effect": "linear"},
                           "SUP fitted on the logged steps whose action was not aimed at the hidden state "
                           "(response_steps), its response linear in the action (action_effect)"),
    "DEMER-unaimed": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "episode_latent": True,
                                       "likelihood_kwargs": {"response_steps": "unaimed"}, "action_effect": "linear"},
                             "DEMER-ep, its response fitted on the unaimed steps and linear in the action"),
    "DEMER-unaimed-mix": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "episode_latent": True,
                                           "platform_components": 2, "action_effect": "linear",
                                           "likelihood_kwargs": {"response_steps": "unaimed",
                                                                 "aimed_component": True}},
                                 "DEMER-unaimed, its model of the logged policy a mixture of an exploring and an "
                                 "aiming Gaussian, each logged step's component named by the detector "
                                 "(aimed_component)"),
    "DEMER-exo": Variant("DEMER", _EXO,
                         "DEMER-unaimed-mix whose hidden agent and response do not read the responses' history in "
                         "the observation (response_obs)"),
    "DEMER-exo-post": Variant("DEMER", {**_EXO, "start_latents": "posterior"},
                              "DEMER-exo whose simulated users start from the logged users' posterior hidden states "
                              "(start_latents)"),
    "DEMER-exo-all": Variant("DEMER", {**_EXO_ALL, "start_latents": "posterior"},
                             "DEMER-exo-post, its response fitted on every logged step: the aimed ones are explained "
                             "by the hidden state that the logged policy's model reads (its mixture's components "
                             "unnamed)"),
    "DEMER-exo-switch": Variant("DEMER", {**_EXO, "start_latents": "posterior", "latent_switch": "auto"},
                                "DEMER-exo-post whose users' kept hidden state may switch to another user's, at a "
                                "rate per step estimated from the training episodes by Monte-Carlo EM (latent_switch: "
                                "the users' interest moves within a session)"),
    "DEMER-add-post": Variant("DEMER", {**_EXO, "action_effect": "additive", "start_latents": "posterior"},
                              "DEMER-exo-post whose response is additive in the scores, one piecewise-linear function "
                              "per score (action_effect), where DEMER-exo-post's is linear in them"),
    "DEMER-add-switch": Variant("DEMER", {**_EXO, "action_effect": "additive", "start_latents": "posterior",
                                          "latent_switch": "auto"},
                                "DEMER-exo-switch whose response is additive in the scores (action_effect)"),
    "DEMER-fac-post": Variant("DEMER", {**_EXO, "action_effect": "factored", "start_latents": "posterior"},
                              "DEMER-exo-post whose response is linear in the scores and in learned features of them "
                              "that every user shares (action_effect), where DEMER-exo-post's is linear in the "
                              "scores alone"),
    "DEMER-fac-switch": Variant("DEMER", {**_EXO, "action_effect": "factored", "start_latents": "posterior",
                                          "latent_switch": "auto"},
                                "DEMER-exo-switch whose response is factored (action_effect)"),
    "DEMER-map-post": Variant("DEMER", {**_EXO, **_SHARES, "start_latents": "posterior"},
                              "DEMER-exo-post whose response is linear in the slate's shares, the platform's known "
                              "map from its scores to the slate (action_effect, action_map)"),
    "DEMER-map-switch": Variant("DEMER", {**_EXO, **_SHARES, "start_latents": "posterior", "latent_switch": "auto"},
                                "DEMER-exo-switch whose response is linear in the slate's shares (action_map)"),
    "DEMER-map-all": Variant("DEMER", {**_EXO_ALL, **_SHARES, "start_latents": "posterior"},
                             "DEMER-exo-all whose response is linear in the slate's shares (action_map): with the "
                             "effect's form known, the unaimed steps pin it, which is meant to leave the aimed steps' "
                             "excess clicks to the hidden state"),
    "DEMER-map-pin": Variant("DEMER", {**_EXO, **_SHARES, "start_latents": "posterior",
                                       "likelihood_kwargs": {"response_steps": "pinned", "aimed_component": True}},
                             "DEMER-map-post whose response reads every logged step, the aimed ones as evidence about "
                             "the hidden state alone (response_steps='pinned'): the unaimed steps pin the slate's "
                             "effect, the aimed steps' clicks say who the user is"),
    "DEMER-map-dev": Variant("DEMER", {**_EXO, **_SHARES, "start_latents": "posterior",
                                       "likelihood_kwargs": {"response_steps": "deviation", "aimed_component": True}},
                             "DEMER-map-pin whose aimed steps teach the response too, relative to new users' mean "
                             "response there (response_steps='deviation'): a change that moves every user alike "
                             "learns nothing from them, so they are meant to teach how users differ"),
    "DEMER-map-ctr": Variant("DEMER", {**_EXO, **_SHARES, "start_latents": "posterior", "hidden_effect": "centred",
                                       "likelihood_kwargs": {"response_steps": "pinned", "aimed_component": True}},
                             "DEMER-map-pin whose response reads the hidden state through a centred part "
                             "(hidden_effect='centred'), which the aimed steps teach too: the unaimed steps fix the "
                             "slate's average effect, the aimed steps how strongly users differ from it"),
    "DEMER-map-ctr-post": Variant("DEMER", {**_EXO, **_SHARES, "start_latents": "posterior",
                                            "hidden_effect": "centred"},
                                  "DEMER-map-post whose response reads the hidden state through a centred part "
                                  "(hidden_effect='centred'), fitted on the unaimed steps alone: DEMER-map-ctr's form "
                                  "without the aimed steps' teaching"),
    "DEMER-hmm-exo": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "hidden_types": 8,
                                       "platform_components": 2, "action_effect": "linear",
                                       "response_obs": "exogenous",
                                       "likelihood_kwargs": {"response_steps": "unaimed", "aimed_component": True}},
                             "DEMER-exo whose hidden state is a chain of 8 types that may change from step to step "
                             "(the users' interest moves within a session), its likelihood exact by the forward "
                             "algorithm"),
    "DEMER-map-hmm": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "hidden_types": 8,
                                       "platform_components": 2, **_SHARES, "response_obs": "exogenous",
                                       "likelihood_kwargs": {"response_steps": "pinned", "aimed_component": True}},
                             "DEMER-map-pin whose hidden state is a chain of 8 types that may change from step to "
                             "step, its likelihood exact by the forward algorithm: a user's interest is one of a few "
                             "and moves within a session, where DEMER-map-pin keeps one Gaussian state per session"),
    "DEMER-map-hmm-own": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "hidden_types": 8,
                                           "hidden_transition": "exogenous", "platform_components": 2, **_SHARES,
                                           "response_obs": "exogenous",
                                           "likelihood_kwargs": {"response_steps": "pinned",
                                                                 "aimed_component": True}},
                                 "DEMER-map-hmm whose chain of types evolves by itself (hidden_transition): the next "
                                 "type reads the previous one alone, not the platform's past actions' traces, so a "
                                 "policy cannot steer the users' types"),
    "DEMER-types-unaimed": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "hidden_types": 8,
                                             "episode_latent": True, "action_effect": "linear",
                                             "likelihood_kwargs": {"response_steps": "unaimed"}},
                                   "DEMER-types, its response fitted on the unaimed steps and linear in the action"),
    "DEMER-hmm": Variant("DEMER", {"hidden_memory": True, "deconfound": True, "hidden_types": 8},
                         "the same, its type a chain that may change from step to step (a hidden Markov model, its "
                         "likelihood exact by the forward algorithm)"),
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
    from sb3_demer.demer import OPTIONS

    own = VARIANTS[method][1] if method in VARIANTS else {}
    takes = method_class(method).options.fields
    # drop the adversarial methods' options a method does not take (SUP trains by maximum likelihood); any other
    # name goes through, for the constructor to refuse
    return {k: v for k, v in merge_kwargs(kwargs, own).items() if k in takes or k not in OPTIONS.fields}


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
