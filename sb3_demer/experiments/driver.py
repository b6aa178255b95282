"""Driver program recommendation (paper §4, §5.2) in the ground-truth ride-hailing world, end to end.

``python train.py driver`` (``--preset quick``, the default, or ``--preset paper``):

1. the true world (:mod:`sb3_demer.worlds.driver`) writes a training period and a later, drifted test period of
   logs under the logged policy (``data/train.parquet``, ``data/test.parquet``), read back with
   :meth:`TrajectoryDataset.from_parquet`;
2. SUP, GAIL, MAIL and DEMER reconstruct the world from the training logs; MAIL and DEMER also from the test logs
   (EvalEnv-MAIL and EvalEnv-DEMER, the paper's semi-online evaluators); fidelity of the training reconstructions
   on the test logs: log-likelihood, trend Pearson of FOs and TDIs, distribution errors;
3. a platform policy is trained in each training reconstruction with the same SB3 algorithm and budget, and an
   **oracle** in the true world (test-period dynamics, the world the policies are deployed in);
4. every policy (and the logged one) is evaluated in every reconstruction and in the true world; the true world
   A/B-tests each against the logged policy per city (:mod:`sb3_demer.evaluation.ab_test`); each simulator-trained
   policy's share of the oracle's gain, and how well each simulator ranks the policies (Spearman).

Writes ``logs/<run>/``: ``metrics.json``, ``report.md``, figures, TensorBoard runs (``tb/``), models
(``models/``) and platform policies (``policies/``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_demer.certificate import against_truth, verdict_table
from sb3_demer.config import AdversarialConfig
from sb3_demer.data import TrajectoryDataset
from sb3_demer.ensemble import MEMORY_REFUSED, Ensemble, bootstrap_episodes
from sb3_demer.evaluation.ab_test import ab_test, driver_totals
from sb3_demer.evaluation.counterfactual import (
    dose_response,
    return_errors,
    slope_errors,
    uncertainty_ranking,
)
from sb3_demer.evaluation.driver_report import report_markdown
from sb3_demer.evaluation.metrics import fidelity_report, policy_return, spearman
from sb3_demer.experiments.settings import (
    TRAINING_OPTIONS,
    WorldExperimentSettings,
    certifier as make_certifier,
    experiment_methods,
    from_preset,
    grounding_kwargs,
    job_context,
    method_class,
    recon_budget,
    train_reconstruction,
    training_kwargs,
    write_period_logs,
)
from sb3_demer.jobs import run_jobs
from sb3_demer.options import derive, documented, option
from sb3_demer.platform import PlatformPolicy, train_platform_policy
from sb3_demer.uncertainty import PENALTIES, BehaviourSupport, select_penalty_coef
from sb3_demer.worlds import driver as W

#: reconstructions from the test-period logs that serve as evaluators (paper: EvalEnv-MAIL, EvalEnv-DEMER)
EVAL_METHODS = ("MAIL", "DEMER")
ORACLE, LOGGED, TRUTH = "oracle", "logged", "true world"
#: the program dimensions by index, for the dose-response tables
DIM_NAMES = {"0": "target", "1": "bonus"}
#: the uncertainties a penalised driver policy may use: the library's and the behaviour model of the training logs
DRIVER_PENALTIES = (*PENALTIES, "behaviour")
#: the help group of the pessimism settings
PESSIMISM = "pessimism (ensembles and penalised policies; off by default)"


@documented
@dataclass
class DriverConfig(WorldExperimentSettings):
    """Settings of the driver experiment (the shared ones: :class:`WorldExperimentSettings`)."""

    hidden: str = option("daily", "the true world's hidden pressure: ``\"daily\"`` (drawn afresh every day, the default "
                                  "world) or ``\"persistent\"`` (a per-driver state carried from day to day: multi-day "
                                  "promotions, a lagged reaction; :class:`~sb3_demer.worlds.driver.DriverWorld`)",
                         cli="experiment", choices=W.HIDDEN_PROCESSES)
    scale: float = option(0.2, "logged drivers per city x ``scale`` (cities of 3000/2000/1000 drivers at 1.0)")
    policy_space: str = option("residual", "``\"residual\"``: every platform policy (oracle included) adjusts the "
                                           "logged heuristic's program by at most ``residual_scale``, staying where the "
                                           "logs were recorded; ``\"free\"``: it acts anywhere in the logged action box",
                               cli="experiment", choices=("free", "residual"))
    residual_scale: tuple[float, float] = option((2 * W.LOGGED_NOISE[0], 2 * W.LOGGED_NOISE[1]),
                                                 "largest adjustment of ``(target, bonus)`` of a residual policy: twice "
                                                 "the logged exploration noise")
    ab_scale: float = option(5.0, "drivers of the A/B test and the true-world evaluation, as a multiple of the default "
                                  "city sizes (5: 30,000 drivers, so that per-city 95% intervals are about +-2%)")
    dose_states: int = option(4000, "test-log states of the dose-response curves (each reconstruction and the truth, "
                                    "20 samples per state)")
    policy_warm_start: bool = derive(WorldExperimentSettings, "policy_warm_start", cli="experiment")
    worlds_from: str | None = option(None, "a finished run folder whose logs and reconstructions (same world settings) "
                                           "this run reuses: only the platform policies are trained (e.g. the other "
                                           "policy space)", cli="experiment")
    ensemble_size: int = option(0, "members of the SUP and DEMER ensembles (0: no ensembles): member 0 is the method's "
                                   "reconstruction from all training logs, members 1.. bootstrap resamples of the "
                                   "training drivers seeded ``seed + i``", cli=PESSIMISM, flag="--ensemble", minimum=0)
    ensemble_methods: tuple[str, ...] = option(("SUP", "DEMER"), "methods that get an ensemble (and penalised "
                                                                 "policies)")
    penalty_coefs: tuple[float, ...] = option((), "penalty weights tried for the penalised policies (empty: none; needs "
                                                  "an ensemble of 2 or more); the weight is chosen per method and "
                                                  "penalty by the lower-bound return over the ensemble's members, with "
                                                  "the unpenalised policy as the candidate ``0``", cli=PESSIMISM,
                                              minimum=0)
    penalties: tuple[str, ...] = option(DRIVER_PENALTIES, "uncertainties of the penalised policies: ``\"ensemble\"`` (the "
                                                   "members' disagreement, the ensemble as the world), "
                                                   "``\"discriminator\"`` (DEMER's and MAIL's discriminator score), "
                                                   "``\"support\"`` (the distance from their learned logged policy "
                                                   "``pi_a``) and ``\"behaviour\"`` (the distance from a model of the "
                                                   "logged policy fitted to the training logs, any method), the last "
                                                   "three in the single reconstruction's world", cli=PESSIMISM,
                                        choices=DRIVER_PENALTIES)

PRESETS: dict[str, dict[str, Any]] = {
    "quick": {},
    "paper": {"scale": 0.5, "iterations": 200, "n_envs": 200, "policy_timesteps": 400_000},
    "tiny": {"scale": 0.02, "iterations": 2, "n_envs": 16, "sup_epochs": 3, "policy_timesteps": 1024,
             "policy_n_envs": 16, "ab_scale": 0.05, "ll_samples": 4, "dose_states": 200, "progress_bar": False,
             "workers": 1,
             "model_kwargs": {"net_arch": [16, 16], "disc_kwargs": {"n_updates": 2, "batch_size": 64}}},
}


def make_config(preset: str = "quick", **overrides: Any) -> DriverConfig:
    """A :class:`DriverConfig` from a preset name and field overrides (``None`` overrides are ignored)."""
    cfg = from_preset(DriverConfig, PRESETS, preset, overrides, "driver", experiment_methods())
    for m in EVAL_METHODS:
        if m not in cfg.methods:
            raise ValueError(f"methods: expected {list(EVAL_METHODS)} among them (the evaluators), found "
                             f"{list(cfg.methods)}")
    if cfg.hidden not in W.HIDDEN_PROCESSES:
        raise ValueError(f"hidden: expected one of {W.HIDDEN_PROCESSES}, found {cfg.hidden!r}")
    if cfg.policy_space not in ("free", "residual"):
        raise ValueError(f"policy_space: expected 'free' or 'residual', found {cfg.policy_space!r}")
    for name in ("scale", "ab_scale"):
        if getattr(cfg, name) <= 0:
            raise ValueError(f"{name}: expected > 0, found {getattr(cfg, name)}")
    for name in ("horizon", "iterations", "sup_epochs", "policy_timesteps", "policy_n_envs", "ll_samples",
                 "dose_states"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name}: expected an integer >= 1, found {getattr(cfg, name)}")
    AdversarialConfig(n_envs=cfg.n_envs, n_generator_steps=cfg.n_generator_steps,  # the trainer's own checks
                      **grounding_kwargs(cfg))
    training_kwargs(cfg)
    if cfg.ensemble_size == 1 or cfg.ensemble_size < 0:
        raise ValueError(f"ensemble_size: expected 0 (none) or at least 2 members, found {cfg.ensemble_size}")
    bad = [m for m in cfg.ensemble_methods if m not in cfg.methods]
    if cfg.ensemble_size and bad:
        raise ValueError(f"ensemble_methods: expected a subset of methods {list(cfg.methods)}, found {bad}")
    if cfg.ensemble_size and "DEMER-mem" in cfg.ensemble_methods:
        raise ValueError("ensemble_methods: DEMER-mem cannot have an ensemble (" + MEMORY_REFUSED + ")")
    bad = [p for p in cfg.penalties if p not in DRIVER_PENALTIES]
    if bad:
        raise ValueError(f"penalties: expected a subset of {list(DRIVER_PENALTIES)}, found {bad}")
    if any(not (np.isfinite(c) and c > 0) for c in cfg.penalty_coefs):
        raise ValueError(f"penalty_coefs: expected finite values > 0, found {list(cfg.penalty_coefs)}")
    if cfg.penalty_coefs and cfg.ensemble_size < 2:
        raise ValueError("penalty_coefs: the penalty weight is chosen on the ensemble's members; set ensemble_size "
                         f">= 2, found {cfg.ensemble_size}")
    if cfg.worlds_from is not None:
        _check_reusable(cfg)
    return cfg


#: settings that decide the logs and the reconstructions (a run with ``worlds_from`` must share them)
WORLD_FIELDS = ("methods", "seed", "data_seed", "hidden", "scale", "horizon", "iterations", "algo", "n_envs",
                "n_generator_steps", "sup_epochs", "model_kwargs", *TRAINING_OPTIONS, "ensemble_size",
                "ensemble_methods")


def _check_reusable(cfg: DriverConfig) -> None:
    """Refuse ``worlds_from`` unless that run finished with the same world settings."""
    path = os.path.join(str(cfg.worlds_from), "metrics.json")
    if not os.path.exists(path):
        raise ValueError(f"worlds_from: expected a finished driver run folder (with metrics.json), found "
                         f"{cfg.worlds_from!r}")
    with open(path) as f:
        old = json.load(f)["config"]
    new = json.loads(json.dumps(dataclasses.asdict(cfg)))
    diff = [k for k in WORLD_FIELDS if old.get(k, DriverConfig.__dataclass_fields__[k].default) != new[k]]
    if diff:
        raise ValueError(f"worlds_from: {cfg.worlds_from} was run with other world settings: "
                         + ", ".join(f"{k} {old.get(k)!r} (this run {new[k]!r})" for k in diff))


# ---------------------------------------------------------------------------------------------------- data
def log_world(cfg: DriverConfig) -> W.DriverWorld:
    """The true world whose drivers are logged."""
    return W.DriverWorld(scale=cfg.scale, horizon=cfg.horizon, seed=cfg.data_seed, hidden=cfg.hidden)


def ab_world(cfg: DriverConfig) -> W.DriverWorld:
    """The true world of the A/B test: the same cities, a full-size population drawn afresh."""
    return W.DriverWorld(scale=cfg.ab_scale, horizon=cfg.horizon, seed=cfg.data_seed + 1, hidden=cfg.hidden)


def write_logs(cfg: DriverConfig, run_dir: str) -> dict[str, str]:
    """Write the training- and test-period logs as long-format parquet; returns their paths."""
    return write_period_logs(log_world(cfg), run_dir, cfg.data_seed)


def read_logs(path: str) -> TrajectoryDataset:
    """One period of logs, as the reconstructions see them (no hidden confounder column exists)."""
    return TrajectoryDataset.from_parquet(path, episode="driver_id", step="day", obs=list(W.OBS_NAMES),
                                          act_a=list(W.ACT_A_NAMES), act_b=list(W.ACT_B_NAMES))


def tdi_indicator(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """Drivers' income (TDIs) per step, from the program and the response."""
    return W.income(obs, act_a, act_b)


class LoggedPolicy:
    """The existing recommendation heuristic (with its exploration noise) as a seeded batched callable."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return W.logged_policy(np.asarray(obs, np.float64), self.rng).astype(np.float32)


# ---------------------------------------------------------------------------------------------------- jobs
def _model_path(run_dir: str, method: str, period: str) -> str:
    return os.path.join(run_dir, "models", f"{method.lower()}_{period}.zip")


def _policy_path(run_dir: str, name: str) -> str:
    return os.path.join(run_dir, "policies", f"{name.lower()}.zip")


def _base_policy(cfg: DriverConfig) -> Any:
    """The program a residual platform policy adjusts (``None`` for free policies)."""
    return W.logged_program if cfg.policy_space == "residual" else None


def _member_path(run_dir: str, method: str, i: int) -> str:
    return os.path.join(run_dir, "models", f"{method.lower()}_train_member{i}.zip")


#: short names of the penalties in policy names (``DEMER+ens``, ``DEMER+disc``)
PENALTY_TAGS = {"ensemble": "ens", "discriminator": "disc", "support": "support", "behaviour": "behaviour"}
#: the penalties the experiment tries: the named uncertainties and the fitted logged-policy support


def _penalised_name(method: str, penalty: str, coef: float | None = None) -> str:
    return f"{method}+{PENALTY_TAGS[penalty]}" + ("" if coef is None else f"@{coef:g}")


def _penalties_of(cfg: DriverConfig, method: str) -> list[str]:
    """The penalties that apply to ``method``'s world (the discriminator and the support need a platform task)."""
    return [p for p in cfg.penalties if p in ("ensemble", "behaviour") or method in ("DEMER", "MAIL")]


def load_ensemble(cfg: DriverConfig, run_dir: str, method: str) -> Ensemble:
    """Member 0 (the reconstruction from all training logs) and the bootstrap members."""
    cls = method_class(method)
    members = [cls.load(_model_path(run_dir, method, "train"), transition=W.driver_transition)]
    members += [cls.load(_member_path(run_dir, method, i), transition=W.driver_transition)
                for i in range(1, cfg.ensemble_size)]
    return Ensemble.from_members(members, transition=W.driver_transition)


def _support_path(run_dir: str) -> str:
    return os.path.join(run_dir, "models", "behaviour_support.zip")


def fit_behaviour_support(cfg: DriverConfig, run_dir: str) -> None:
    """Fit the logged platform policy to the training logs once per run and save it for the jobs that use it."""
    BehaviourSupport.fit(read_logs(os.path.join(run_dir, "data", "train.parquet")), seed=cfg.seed).save(
        _support_path(run_dir))


def behaviour_support(cfg: DriverConfig, run_dir: str) -> BehaviourSupport:
    """The logged platform policy fitted to the training logs (:func:`fit_behaviour_support`'s file)."""
    return BehaviourSupport.load(_support_path(run_dir))


def _job(cfg: DriverConfig, kind: str, name: str, variant: str, run_dir: str, queue: Any = None,
         job: int = 0) -> dict[str, Any]:
    """One training job; runs in a worker process when ``workers > 1``.

    ``kind``: ``"recon"`` (``name`` trained on the ``variant`` period's logs), ``"member"`` (bootstrap member
    ``variant`` of ``name``'s ensemble), ``"policy"`` (a platform policy in ``name``'s training world, or the oracle)
    or ``"penalised"`` (a policy in ``name``'s world penalised as ``variant = "<penalty>@<coef>"``).
    """
    from sb3_demer.reconstructed_env import ReconstructedVecEnv

    callback, show_bar, tb = job_context(cfg, run_dir, queue, job)
    t0 = time.perf_counter()
    if kind in ("recon", "member"):
        data = read_logs(os.path.join(run_dir, "data", f"{'train' if kind == 'member' else variant}.parquet"))
        seed, path, run = cfg.seed, _model_path(run_dir, name, variant), f"{name}_{variant}"
        if kind == "member":
            i = int(variant)
            data, seed = bootstrap_episodes(data, cfg.seed + 1000 + i), cfg.seed + i
            path, run = _member_path(run_dir, name, i), f"{name}_member{i}"
        return train_reconstruction(cfg, name, data, W.driver_transition, path, seed=seed, tensorboard_log=tb,
                                    tb_log_name=run, callback=callback, progress_bar=show_bar)
    policy_name = name
    if name == ORACLE:
        test = read_logs(os.path.join(run_dir, "data", "test.parquet"))
        response = W.TrueResponse(log_world(cfg), test.spec(), "test", seed=cfg.seed + 1)
        venv = ReconstructedVecEnv(response, W.driver_transition, W.platform_reward, cfg.policy_n_envs,
                                   seed=cfg.seed)
    elif kind == "penalised":
        penalty, coef = variant.split("@")
        policy_name = _penalised_name(name, penalty, float(coef))
        world = (load_ensemble(cfg, run_dir, name) if penalty == "ensemble" else
                 method_class(name).load(_model_path(run_dir, name, "train"), transition=W.driver_transition))
        score = behaviour_support(cfg, run_dir) if penalty == "behaviour" else penalty
        venv = world.make_vec_env(cfg.policy_n_envs, W.platform_reward, seed=cfg.seed, penalty=score,
                                  penalty_coef=float(coef))
    else:
        model = method_class(name).load(_model_path(run_dir, name, "train"), transition=W.driver_transition)
        venv = model.make_vec_env(cfg.policy_n_envs, W.platform_reward, seed=cfg.seed)
    warm_start = None
    if cfg.policy_warm_start:
        obs, act_a, _ = read_logs(os.path.join(run_dir, "data", "train.parquet")).flat()
        warm_start = (obs, act_a)
    policy = train_platform_policy(venv, cfg.policy_algo, cfg.policy_timesteps, seed=cfg.seed, tensorboard_log=tb,
                                   tb_log_name=f"policy_{policy_name}", callback=callback, progress_bar=show_bar,
                                   base_policy=_base_policy(cfg), residual_scale=cfg.residual_scale,
                                   warm_start=warm_start)
    policy.save(_policy_path(run_dir, policy_name))
    return {"train_seconds": time.perf_counter() - t0, "num_timesteps": int(policy.model.num_timesteps),
            "budget": cfg.policy_timesteps}


def select_penalised(cfg: DriverConfig, run_dir: str, train: TrajectoryDataset, plain: dict[str, Any],
                     ensembles: dict[str, Ensemble]) -> tuple[dict[str, Any], dict[str, Any]]:
    """For every method and penalty, the candidate (the unpenalised policy as weight 0, then ``penalty_coefs``)
    with the highest lower-bound return over the method's ensemble members, from the training logs' start states.
    No true world is used to choose; each candidate's true return is measured afterwards, for the report.

    :return: ``({"<method>+<tag>": chosen policy}, {"<method>+<tag>": selection record})``
    """
    base = _base_policy(cfg)
    chosen, records = {}, {}
    true = ab_world(cfg)
    for m in cfg.ensemble_methods if cfg.penalty_coefs else ():
        members = ensembles[m].members
        for penalty in _penalties_of(cfg, m):
            candidates = {0.0: plain[m]}
            candidates.update({float(c): PlatformPolicy.load(_policy_path(run_dir, _penalised_name(m, penalty, c)),
                                                             base_policy=base) for c in cfg.penalty_coefs})
            best, scores = select_penalty_coef(candidates, members, W.platform_reward, train.obs[:, 0], train.lengths,
                                               W.driver_transition, seed=cfg.seed)
            for c, pol in candidates.items():
                scores[c]["true_return"] = float(driver_totals(true.rollout(pol, "test", seed=cfg.seed))["reward"].mean())
            name = _penalised_name(m, penalty)
            chosen[name] = candidates[best]
            records[name] = {"chosen_coef": best, "candidates": {f"{c:g}": v for c, v in scores.items()}}
    return chosen, records


# ---------------------------------------------------------------------------------------------------- evaluation
def evaluate_policies(cfg: DriverConfig, policies: dict[str, Any], evaluators: dict[str, Any],
                      test: TrajectoryDataset) -> dict[str, Any]:
    """Returns of every policy in every world, oracle shares, ranking agreement and A/B tests.

    Simulators are evaluated from the test logs' start states (the paper's semi-online test); the true world on
    the whole A/B population, with common random numbers across policies.
    """
    init_obs, lengths = test.obs[:, 0], test.lengths
    sim_returns: dict[str, dict[str, float]] = {}
    for ev, world in evaluators.items():
        sim_returns[ev] = {}
        for p, pol in policies.items():
            if isinstance(world, W.TrueResponse):
                world.reset(cfg.seed)  # common random numbers across policies
            sim_returns[ev][p] = policy_return(world, pol if p != LOGGED else LoggedPolicy(cfg.seed), W.platform_reward,
                                               init_obs, lengths, W.driver_transition, seed=cfg.seed)
    true = ab_world(cfg)
    true_totals = {p: driver_totals(true.rollout(pol if p != LOGGED else None, "test", seed=cfg.seed))
                   for p, pol in policies.items()}
    true_returns = {p: float(t["reward"].mean()) for p, t in true_totals.items()}
    names = list(policies)
    ranking = {ev: spearman(np.array([r[p] for p in names]), np.array([true_returns[p] for p in names]))
               for ev, r in sim_returns.items()}
    gain = true_returns[ORACLE] - true_returns[LOGGED]
    # a share of a non-positive oracle gain means nothing: it is reported as None
    share = {p: (true_returns[p] - true_returns[LOGGED]) / gain if gain > 0 else None
             for p in names if p not in (ORACLE, LOGGED)}
    ab = {p: ab_test(true, pol, None, "test", seed=cfg.seed) for p, pol in policies.items() if p != LOGGED}
    means = {p: {k: float(v.mean()) for k, v in t.items()} for p, t in true_totals.items()}
    return {"sim_returns": sim_returns, "true_returns": true_returns, "true_means": means,
            "ranking_spearman": ranking, "oracle_share": share, "ab_test": ab, "n_true_drivers": true.n_drivers,
            "return_errors": return_errors(sim_returns, true_returns)}


def counterfactual_fidelity(cfg: DriverConfig, models: dict[str, Any], test: TrajectoryDataset,
                            ensembles: dict[str, Ensemble] | None = None,
                            behaviour: BehaviourSupport | None = None) -> dict[str, Any]:
    """Dose-response of every training reconstruction (and ensemble) and the true world (test period) over the
    residual range: the logged heuristic's program at ``dose_states`` test-log states, target and bonus each shifted
    by up to ``residual_scale``, per city; with ensembles, how well each uncertainty ranks the worlds' errors there."""
    from sb3_demer.uncertainty import EnsembleDisagreement, PlatformSupport

    obs = test.flat()[0]
    rng = np.random.default_rng(cfg.seed)
    obs = obs[rng.choice(obs.shape[0], size=min(cfg.dose_states, obs.shape[0]), replace=False)]
    offsets = {d: np.linspace(-s, s, 5) for d, s in enumerate(cfg.residual_scale)}
    worlds = {**models, TRUTH: W.TrueResponse(log_world(cfg), test.spec(), "test", seed=cfg.seed)}
    cities = np.array([W.CITIES[i].name for i in W._city_index(obs)])
    base = W.logged_program(obs)
    result = dose_response(worlds, obs, base, offsets, W.platform_reward, W.clip_program, cities, seed=cfg.seed)
    result["slopes"] = slope_errors(result, TRUTH)
    scores: dict[str, Any] = {}
    for m, ens in (ensembles or {}).items():
        for penalty in _penalties_of(cfg, m):
            scores[_penalised_name(m, penalty)] = (
                (f"{m} ensemble", EnsembleDisagreement(ens, W.driver_transition)) if penalty == "ensemble" else
                (m, models[m].discriminator_score()) if penalty == "discriminator" else
                (m, PlatformSupport(models[m])) if penalty == "support" else (m, behaviour))
    result["uncertainty_ranking"] = uncertainty_ranking(result, scores, obs, base, offsets, W.clip_program, cities,
                                                        TRUTH)
    return result


def overrating(evaluation: dict[str, Any], cfg: DriverConfig) -> dict[str, dict[str, Any]]:
    """How much each simulator-trained policy's own world overrates it: simulated minus true return, relative."""
    out = {}
    for p, true_r in evaluation["true_returns"].items():
        if p in (ORACLE, LOGGED):
            continue
        m, _, tag = p.partition("+")
        world = f"{m} ensemble (train logs)" if tag == PENALTY_TAGS["ensemble"] else f"{m} (train logs)"
        sim = evaluation["sim_returns"][world][p]
        out[p] = {"world": world, "simulated": sim, "true": true_r, "relative": (sim - true_r) / abs(true_r)}
    return out


def _penalty_targets(cfg: DriverConfig, evaluation: dict[str, Any], counterfactual: dict[str, Any]) -> dict[str, Any]:
    """The pessimism targets, as measured (penalised rows only where penalised policies were trained)."""
    r, share = evaluation["true_returns"], evaluation["oracle_share"]
    over = {p: o["relative"] for p, o in evaluation["overrating"].items()}
    out: dict[str, Any] = {"overrating_within_3pct": {"target": "own world's (simulated - true) / true <= 3%",
                                                      "value": over, "met": all(v <= 0.03 for v in over.values())}}
    for p in (p for p in r if "+" in p):
        m = p.partition("+")[0]
        if cfg.policy_space == "free":
            out[f"{p}_beats_logged"] = {"target": "true return >= the logged policy's",
                                        "value": {p: r[p], LOGGED: r[LOGGED]}, "met": bool(r[p] >= r[LOGGED])}
            out[f"{p}_oracle_share"] = {"target": ">= 0.6", "value": share[p],
                                        "met": share[p] is not None and share[p] >= 0.6}
        else:
            out[f"{p}_no_worse"] = {"target": f"true return >= unpenalised {m}'s", "value": {p: r[p], m: r[m]},
                                    "met": bool(r[p] >= r[m])}
    for label, rank in counterfactual.get("uncertainty_ranking", {}).items():
        out[f"{label}_ranks_errors"] = {"target": "Spearman(uncertainty, |reward error|) >= 0.7 on the dose grid",
                                        "value": rank["spearman"], "met": bool(rank["spearman"] >= 0.7)}
    return out


def _targets(fidelity: dict[str, Any], evaluation: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets for DEMER, as measured."""
    test_ll = {m: r["log_likelihood"]["test"]["response"] for m, r in fidelity.items()}
    out: dict[str, Any] = {}
    if "DEMER" in fidelity:
        best = max(test_ll, key=test_ll.get)
        out["best_test_log_likelihood"] = {"target": "DEMER highest of the methods", "value": best,
                                           "met": best == "DEMER"}
        for k in ("fos", "tdi"):
            v = fidelity["DEMER"]["trend"][k]["pearson"]
            out[f"trend_pearson_{k}"] = {"target": ">= 0.9", "value": v, "met": bool(v >= 0.9)}
    if "DEMER" in evaluation["ab_test"]:
        cities = evaluation["ab_test"]["DEMER"]["cities"]
        lows = {c: r["fos"]["ci_low"] for c, r in cities.items()}
        out["ab_fos_up_in_every_city"] = {"target": "95% CI of ΔFOs above 0 in every city", "value": lows,
                                          "met": all(v > 0 for v in lows.values())}
        share = evaluation["oracle_share"]["DEMER"]
        out["oracle_share"] = {"target": ">= 0.8", "value": share, "met": share is not None and share >= 0.8}
        if "MAIL" in evaluation["true_returns"]:
            r = evaluation["true_returns"]
            out["beats_mail_policy"] = {"target": "true return of the DEMER policy > MAIL policy",
                                        "value": {"DEMER": r["DEMER"], "MAIL": r["MAIL"]},
                                        "met": bool(r["DEMER"] > r["MAIL"])}
    return out


# ---------------------------------------------------------------------------------------------------- run
def run_driver(cfg: DriverConfig) -> str:
    """Run the experiment; returns the run folder."""
    from sb3_demer.evaluation.driver_plots import (
        save_ab_figure,
        save_dose_response_figure,
        save_original_distribution,
        save_trend_figure,
    )

    run_name = cfg.run_name or f"driver__{cfg.preset}__{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = os.path.join(cfg.out_dir, run_name)
    os.makedirs(run_dir, exist_ok=True)
    t_start = time.perf_counter()
    if cfg.worlds_from is not None:  # the logs and reconstructions of an earlier run with the same world settings
        for folder in ("data", "models"):
            shutil.copytree(os.path.join(cfg.worlds_from, folder), os.path.join(run_dir, folder), dirs_exist_ok=True)
        paths = {p: os.path.join(run_dir, "data", f"{p}.parquet") for p in ("train", "test")}
    else:
        paths = write_logs(cfg, run_dir)
    train, test = read_logs(paths["train"]), read_logs(paths["test"])

    # Phase 1: every reconstruction (and ensemble member) and the oracle; phase 2: a platform policy in each
    # training reconstruction, and the penalised candidates.
    phase1 = [("recon", m, "train") for m in cfg.methods] + [("recon", m, "test") for m in EVAL_METHODS]
    phase1 += [("member", m, str(i)) for m in cfg.ensemble_methods for i in range(1, cfg.ensemble_size)]
    phase1 = [] if cfg.worlds_from is not None else phase1
    phase1 = sorted(phase1, key=lambda j: -recon_budget(cfg, j[1], train.n_steps)) + [("policy", ORACLE, "test")]
    phase2 = [("policy", m, "train") for m in cfg.methods]
    phase2 += [("penalised", m, f"{p}@{c:g}") for m in cfg.ensemble_methods if cfg.penalty_coefs
               for p in _penalties_of(cfg, m) for c in cfg.penalty_coefs]
    timings: dict[str, Any] = {}
    if cfg.ensemble_size and "behaviour" in cfg.penalties and not os.path.exists(_support_path(run_dir)):
        fit_behaviour_support(cfg, run_dir)  # once, for every job and the report that use it
    for phase, desc in ((phase1, "driver: worlds"), (phase2, "driver: policies")):
        totals = [recon_budget(cfg, n, train.n_steps) if k in ("recon", "member") else cfg.policy_timesteps
                  for k, n, _ in phase]
        outs = run_jobs(_job, [(cfg, *j, run_dir) for j in phase], totals, cfg.workers, cfg.progress_bar, desc,
                        cfg.engine, cfg.address)
        for (kind, name, period), out in zip(phase, outs, strict=True):
            timings[f"{kind}:{name}:{period}"] = out

    models = {m: method_class(m).load(_model_path(run_dir, m, "train"), transition=W.driver_transition)
              for m in cfg.methods}
    eval_envs = {f"EvalEnv-{m}": method_class(m).load(_model_path(run_dir, m, "test"),
                                                        transition=W.driver_transition) for m in EVAL_METHODS}
    indicators = {"fos": 0, "hours": 1, "tdi": tdi_indicator}
    fidelity = fidelity_report(models, train, test, W.driver_transition, indicators, os.path.join(run_dir, "fidelity"),
                               n_samples=cfg.ll_samples, seed=cfg.seed)
    base = _base_policy(cfg)
    policies: dict[str, Any] = {LOGGED: None, ORACLE: PlatformPolicy.load(_policy_path(run_dir, ORACLE), base_policy=base)}
    policies.update({m: PlatformPolicy.load(_policy_path(run_dir, m), base_policy=base) for m in cfg.methods})
    ensembles = {m: load_ensemble(cfg, run_dir, m) for m in cfg.ensemble_methods} if cfg.ensemble_size else {}
    penalised, selection = select_penalised(cfg, run_dir, train, policies, ensembles)
    policies.update(penalised)
    evaluators = {**eval_envs, **{f"{m} (train logs)": models[m] for m in cfg.methods},
                  **{f"{m} ensemble (train logs)": e for m, e in ensembles.items()},
                  "true world (log drivers)": W.TrueResponse(log_world(cfg), test.spec(), "test", seed=cfg.seed)}
    evaluation = evaluate_policies(cfg, policies, evaluators, test)
    evaluation["overrating"] = overrating(evaluation, cfg)
    certifier = make_certifier(train, test, list(models.values()), W.platform_reward, W.driver_transition, cfg.seed)
    evaluation["certificates"] = against_truth(certifier, {p: pol for p, pol in policies.items() if p != LOGGED},
                                               evaluation["true_returns"], evaluation["true_returns"][LOGGED])
    behaviour = behaviour_support(cfg, run_dir) if ensembles and "behaviour" in cfg.penalties else None
    counterfactual = counterfactual_fidelity(cfg, {**models, **{f"{m} ensemble": e for m, e in ensembles.items()}},
                                             test, ensembles, behaviour)
    figures = [save_original_distribution(train, test, tdi_indicator, run_dir), save_trend_figure(fidelity, run_dir),
               save_ab_figure(evaluation["ab_test"], run_dir),
               save_dose_response_figure(counterfactual, DIM_NAMES, list(W.ACT_B_NAMES), TRUTH, run_dir)]
    figures += [f"fidelity/distribution{e}_{k}.png" for k in indicators for e in ("", "_error")]
    metrics = {
        "config": dataclasses.asdict(cfg),
        "data": {"train": repr(train), "test": repr(test), "ab_drivers": evaluation["n_true_drivers"]},
        "fidelity": fidelity,
        "evaluation": evaluation,
        "counterfactual": counterfactual,
        "penalty_selection": selection,
        "targets": _targets(fidelity, evaluation),
        "penalty_targets": _penalty_targets(cfg, evaluation, counterfactual),
        "timings": timings,
        "figures": figures,
        "wall_seconds": time.perf_counter() - t_start,
    }
    with open(os.path.join(run_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2, default=float)
    with open(os.path.join(run_dir, "report.md"), "w") as f:
        f.write(report_markdown(metrics, DIM_NAMES, TRUTH) + "\n" + verdict_table(evaluation["certificates"]))
    return run_dir
