"""The confounded recommender end to end: does a policy trained in a rebuilt world beat the logged one?

``python train.py recommender`` (``--preset quick``, the default; ``--confounding C`` sets how often the logged
policy read the users' hidden interest):

1. the true world (:mod:`sb3_demer.worlds.recommender`) writes training and test logs of the logged policy
   (``data/train.parquet``, ``data/test.parquet``: continuous topic scores, boolean clicks, so ``a_B`` is
   ``MultiBinary(5)``);
2. each method rebuilds the world from the training logs (by default SUP, DEMER, DEMER with a hidden memory and the
   deconfounding DEMER whose hidden state is kept for the episode, ``DEMER-ep`` (``DEMER-dc``: not kept), all fitted
   by maximum likelihood, ``trainer="likelihood"``); their held-out log-likelihood of the test logs' clicks;
3. a platform policy is trained in each rebuilt world with the same SB3 algorithm and budget, and an **oracle** in
   the true world;
4. every policy is evaluated in the true world on fresh users (clicks per session, 95% interval) and in its own
   world (what the world promises), beside the references: the logged policy (which reads the hidden interest),
   uniformly random scores and a heuristic reading the observation only.

Writes ``logs/<run>/``: ``metrics.json``, ``report.md``, TensorBoard runs (``tb/``), models and policies.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_demer.action_trace import FEATURES, ActionTrace
from sb3_demer.certificate import against_truth, interval, verdict_cell, verdict_summary
from sb3_demer.config import LINEAR_EFFECTS, MethodOptions
from sb3_demer.data import TrajectoryDataset
from sb3_demer.evaluation.metrics import episode_outcomes
from sb3_demer.experiments.settings import (
    RunSettings,
    WorldExperimentSettings,
    certifier as make_certifier,
    from_preset,
    job_context,
    method_class,
    recon_budget,
    train_reconstruction,
    training_kwargs,
    write_period_logs,
)
from sb3_demer.experiments.sessions import SessionsConfig
from sb3_demer.jobs import run_jobs
from sb3_demer.options import check_choices, derive, documented, option
from sb3_demer.platform import PlatformPolicy, train_platform_policy
from sb3_demer.worlds import recommender as R

ORACLE, LOGGED = "oracle", "logged"


#: how a response linear in the scores reads the action traces (``RecommenderConfig.trace_effect``)
TRACE_EFFECTS = ("mlp", "linear")


@documented
@dataclass
class RecommenderConfig(WorldExperimentSettings):
    """Settings of the recommender experiment (the shared ones: :class:`WorldExperimentSettings`)."""

    methods: tuple[str, ...] = derive(RunSettings, "methods", ("SUP", "DEMER", "DEMER-mem", "DEMER-ep"))
    # maximum marginal likelihood by default here: --trainer adversarial for Algorithm 1
    trainer: str = derive(MethodOptions, "trainer", "likelihood", cli="experiment", flag="--trainer", const=None)
    n_users: int = derive(SessionsConfig, "n_users", 1000, minimum=1)
    horizon: int = derive(WorldExperimentSettings, "horizon", 30)
    confounding: float = option(0.2, "the logged policy's probability of focusing a slate on the user's hidden "
                                     "interest, in [0, 1] (0: random logging)", cli="experiment", minimum=0)
    policy_n_envs: int = derive(WorldExperimentSettings, "policy_n_envs", 128)
    policy_warm_start: bool = derive(WorldExperimentSettings, "policy_warm_start", cli="experiment")
    eval_users: int = option(4000, "fresh users on whom every policy is evaluated in the true world")
    ll_samples: int = derive(WorldExperimentSettings, "ll_samples", 64)
    action_trace: tuple[float, ...] = option((), "decays of traces of the platform's past scores appended to the "
                                                 "observation that every world, policy and certificate reads "
                                                 "(:mod:`sb3_demer.action_trace`; empty: none)", cli="experiment",
                                             minimum=0)
    trace_features: str = option("actions", "what the action traces follow: each topic's score (actions) or the "
                                            "scores sorted, the slates' shape without their topics (sorted)",
                                 cli="experiment", choices=FEATURES)
    trace_effect: str = option("mlp", "how a response linear in the scores reads the action traces: with the rest of "
                                      "the observation (mlp) or, like the scores, linearly (linear: "
                                      "WorldConfig.linear_obs)", cli="experiment", choices=TRACE_EFFECTS)

PRESETS: dict[str, dict[str, Any]] = {
    "quick": {},
    "paper": {"n_users": 2000, "policy_timesteps": 400_000},
    "tiny": {"n_users": 40, "horizon": 6, "sup_epochs": 3, "policy_timesteps": 512, "policy_n_envs": 16,
             "eval_users": 100, "ll_samples": 4, "progress_bar": False, "workers": 1,
             "model_kwargs": {"net_arch": [16, 16]}},
}


def make_config(preset: str = "quick", **overrides: Any) -> RecommenderConfig:
    """A :class:`RecommenderConfig` from a preset name and field overrides (``None`` overrides are ignored)."""
    from sb3_demer.experiments.settings import experiment_methods

    cfg = from_preset(RecommenderConfig, PRESETS, preset, overrides, "recommender", experiment_methods())
    for name in ("n_users", "horizon", "sup_epochs", "policy_timesteps", "policy_n_envs", "eval_users", "ll_samples"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name}: expected an integer >= 1, found {getattr(cfg, name)}")
    if not 0.0 <= cfg.confounding <= 1.0:
        raise ValueError(f"confounding: expected a value in [0, 1], found {cfg.confounding}")
    check_choices(cfg, "trace_effect", "trace_features")
    if cfg.trace_effect == "linear" and not cfg.action_trace:
        raise ValueError("trace_effect: a linear effect of the action traces needs traces: expected action_trace "
                         "decays, found none")
    try:  # the decays' own checks, before anything is trained
        action_trace(cfg)
    except ValueError as err:
        raise ValueError(f"action_trace: {err}") from None
    training_kwargs(cfg)
    return cfg


# ---------------------------------------------------------------------------------------------------- data
def log_world(cfg: RecommenderConfig) -> R.RecommenderWorld:
    """The true world whose users are logged."""
    return R.RecommenderWorld(cfg.n_users, cfg.horizon, cfg.confounding, seed=cfg.data_seed)


def eval_world(cfg: RecommenderConfig) -> R.RecommenderWorld:
    """The true world of the evaluation: ``eval_users`` users drawn afresh."""
    return R.RecommenderWorld(cfg.eval_users, cfg.horizon, cfg.confounding, seed=cfg.data_seed + 1)


def read_logs(path: str, cfg: RecommenderConfig | None = None) -> TrajectoryDataset:
    """One period of logs as the reconstructions see them (the clicks, boolean columns, are ``MultiBinary``; with
    ``cfg.action_trace``, the traces of the logged scores after the observation)."""
    data = TrajectoryDataset.from_parquet(path, episode="session_id", step="step", obs=list(R.OBS_NAMES),
                                          act_a=list(R.ACT_A_NAMES), act_b=list(R.ACT_B_NAMES))
    trace = action_trace(cfg)
    return data if trace is None else trace.dataset(data)


def action_trace(cfg: RecommenderConfig | None) -> ActionTrace | None:
    """The run's traces of the platform's past scores (``None``: the observation as logged)."""
    return ActionTrace(cfg.action_trace, cfg.trace_features) if cfg is not None and cfg.action_trace else None


def world_extra(cfg: RecommenderConfig, method: str) -> dict[str, Any]:
    """Constructor arguments the run's traces add to ``method``: with ``trace_effect="linear"``, a response linear in
    the scores reads the traces linearly too (``linear_obs``)."""
    from sb3_demer.experiments.settings import VARIANTS

    trace = action_trace(cfg)
    linear = method in VARIANTS and VARIANTS[method].kwargs.get("action_effect") in LINEAR_EFFECTS \
        and VARIANTS[method].method != "SUP"
    if trace is None or cfg.trace_effect != "linear" or not linear:
        return {}
    return {"linear_obs": trace.width(R.N_TOPICS)}


def transition_of(cfg: RecommenderConfig) -> Any:
    """The known transition of the observation every world and policy reads."""
    base, trace = R.RecommenderTransition(cfg.horizon), action_trace(cfg)
    return base if trace is None else trace.transition(base)


def in_truth(cfg: RecommenderConfig, policy: Any) -> Any:
    """``policy`` as it acts on the true world's observation for one rollout (with traces it keeps its own)."""
    trace = action_trace(cfg)
    return policy if trace is None else trace.policy(policy, R.N_TOPICS, -1.0, 1.0)


def _path(run_dir: str, kind: str, name: str) -> str:
    return os.path.join(run_dir, kind, f"{name.lower()}.zip")


# ---------------------------------------------------------------------------------------------------- jobs
def _job(cfg: RecommenderConfig, kind: str, name: str, run_dir: str, queue: Any = None, job: int = 0
         ) -> dict[str, Any]:
    """One training job (in a worker process when ``workers > 1``): ``"recon"`` (method ``name`` from the training
    logs) or ``"policy"`` (a platform policy in ``name``'s rebuilt world, or the oracle in the true world)."""
    from sb3_demer.reconstructed_env import ReconstructedVecEnv

    callback, show_bar, tb = job_context(cfg, run_dir, queue, job)
    t0 = time.perf_counter()
    train = read_logs(os.path.join(run_dir, "data", "train.parquet"), cfg)
    transition = transition_of(cfg)
    if kind == "recon":
        return train_reconstruction(cfg, name, train, transition, _path(run_dir, "models", name), seed=cfg.seed,
                                    tensorboard_log=tb, tb_log_name=name, callback=callback, progress_bar=show_bar,
                                    extra=world_extra(cfg, name))
    if name == ORACLE:
        response = R.TrueRecommenderResponse(log_world(cfg), train.spec(), seed=cfg.seed + 1)
        venv = ReconstructedVecEnv(response, transition, R.platform_reward, cfg.policy_n_envs, seed=cfg.seed)
    else:
        model = method_class(name).load(_path(run_dir, "models", name), transition=transition)
        venv = model.make_vec_env(cfg.policy_n_envs, R.platform_reward, seed=cfg.seed)
    obs, act_a, _ = train.flat()
    policy = train_platform_policy(venv, cfg.policy_algo, cfg.policy_timesteps, seed=cfg.seed, tensorboard_log=tb,
                                   tb_log_name=f"policy_{name}", callback=callback, progress_bar=show_bar,
                                   warm_start=(obs, act_a) if cfg.policy_warm_start else None)
    policy.save(_path(run_dir, "policies", name))
    return {"train_seconds": time.perf_counter() - t0, "num_timesteps": int(policy.model.num_timesteps),
            "budget": cfg.policy_timesteps}


# ---------------------------------------------------------------------------------------------------- evaluation
def certificates(cfg: RecommenderConfig, acting: dict[str, Any], worlds: dict[str, Any], train: TrajectoryDataset,
                 test: TrajectoryDataset, true: dict[str, dict[str, float]]) -> dict[str, Any]:
    """Every acting policy's certificate from the held-out logs and every rebuilt world (the confounding test on all
    the logs), beside the truth (:func:`~sb3_demer.certificate.against_truth`)."""
    certifier = make_certifier(train, test, list(worlds.values()), R.platform_reward, transition_of(cfg), cfg.seed)
    return against_truth(certifier, acting, {p: t["mean"] for p, t in true.items()}, true[LOGGED]["mean"])


def evaluate(cfg: RecommenderConfig, policies: dict[str, Any], worlds: dict[str, Any], train: TrajectoryDataset,
             test: TrajectoryDataset) -> dict[str, Any]:
    """Every policy's clicks per session in the true world (fresh users) and in every rebuilt world, the references,
    each policy's share of the oracle's gain over the logged policy, and its deployment certificate."""
    truth = eval_world(cfg)
    acting = {**policies, **R.reference_policies(cfg.seed)}
    true = {p: interval(truth.rollout(in_truth(cfg, pol), "test", cfg.seed)["returns"]) for p, pol in acting.items()}
    true[LOGGED] = interval(truth.rollout(None, "test", cfg.seed)["returns"])
    init_obs, lengths = train.obs[:, 0], train.lengths
    promised = {w: {p: float(episode_outcomes(model, pol, R.platform_reward, init_obs, lengths, model.transition,
                                              seed=cfg.seed)["returns"].mean()) for p, pol in acting.items()}
                for w, model in worlds.items()}
    gain = true[ORACLE]["mean"] - true[LOGGED]["mean"]
    return {"true": true, "promised": promised, "logged_in_logs": float(train.act_b.sum(axis=(1, 2)).mean()),
            "oracle_share": {p: (true[p]["mean"] - true[LOGGED]["mean"]) / gain if gain > 0 else None
                             for p in acting if p != ORACLE},
            "certificates": certificates(cfg, acting, worlds, train, test, true)}


def held_out_log_likelihood(models: dict[str, Any], test: TrajectoryDataset, n_samples: int, seed: int,
                            steps: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per subset of the test steps (``steps``: a name and an ``(n_episodes, horizon)`` flag each), the mean
    log-likelihood per step of the logged clicks under each world (the episodes' for a hidden memory)."""
    out: dict[str, dict[str, float]] = {subset: {} for subset in steps}
    for name, model in models.items():
        if model.hidden_memory:
            ll = model.sequence_log_prob_b(test, n_samples=n_samples, seed=seed)
        else:
            ll = np.full(test.mask.shape, np.nan)
            ll[test.mask] = model.log_prob_b(*test.flat(), n_samples=n_samples, seed=seed)
        for subset, where in steps.items():
            out[subset][name] = float(ll[where & test.mask].mean())
    return out


def unaimed_steps(train: TrajectoryDataset, test: TrajectoryDataset, seed: int) -> np.ndarray:
    """The test steps whose platform action was not aimed at the hidden state (the aimed actions' detector fitted on
    the training logs, :func:`~sb3_demer.aimed.find_aimed_actions`): the logs' natural experiment, where the clicks
    given the action are its effect.  A world that credits an aimed action's clicks to the action itself may be the
    more likely on all the steps and the less likely on these (docs/deconfounding.md)."""
    from sb3_demer.aimed import find_aimed_actions

    return test.mask & ~find_aimed_actions(train, seed=seed).aimed(test)


def report_markdown(metrics: dict[str, Any]) -> str:
    """The run's report: held-out fidelity, then every policy in the true world beside its world's promise."""
    ev, cfg = metrics["evaluation"], metrics["config"]
    lines = [f"# Confounded recommender (confounding {cfg['confounding']:g}): {metrics['data']['train']}", "",
             "Held-out log-likelihood of the logged clicks per step: "
             + ", ".join(f"{m} {v:.4f}" for m, v in metrics["log_likelihood"].items())
             + "; on the steps whose action was not aimed (the logs' natural experiment): "
             + ", ".join(f"{m} {v:.4f}" for m, v in metrics.get("log_likelihood_unaimed", {}).items()), "",
             f"Clicks per {cfg['horizon']}-slate session. The logged policy read the users' hidden interest "
             f"({ev['logged_in_logs']:.2f} in the training logs).", "",
             "| policy | true clicks [95% CI] | share of the oracle's gain | its own world's promise | certificate |",
             "|---|---|---|---|---|"]
    certs = ev.get("certificates", {})
    for p, t in ev["true"].items():
        share = ev["oracle_share"].get(p)
        own = ev["promised"].get(p, {}).get(p)
        lines.append(f"| {p} | {t['mean']:.2f} [{t['ci_low']:.2f}, {t['ci_high']:.2f}] | "
                     f"{'—' if share is None else f'{100 * share:.0f}%'} | {'—' if own is None else f'{own:.2f}'} | "
                     f"{verdict_cell(certs.get(p))} |")
    if certs:
        lines += ["", verdict_summary(certs)]
    lines += ["", "Every policy in every rebuilt world (rows: worlds):", "",
              "| world | " + " | ".join(ev["true"]) + " |", "|---|" + "---|" * len(ev["true"])]
    for w, row in ev["promised"].items():
        lines.append(f"| {w} | " + " | ".join(f"{row[p]:.2f}" if p in row else "—" for p in ev["true"]) + " |")
    return "\n".join(lines) + "\n"


def run_recommender(cfg: RecommenderConfig) -> str:
    """Run the experiment; returns the run folder."""
    run_name = cfg.run_name or f"recommender__{cfg.preset}__{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = os.path.join(cfg.out_dir, run_name)
    os.makedirs(run_dir, exist_ok=True)
    t_start = time.perf_counter()
    paths = write_period_logs(log_world(cfg), run_dir, cfg.data_seed)
    train, test = read_logs(paths["train"], cfg), read_logs(paths["test"], cfg)
    phase1 = sorted([("recon", m) for m in cfg.methods], key=lambda j: -recon_budget(cfg, j[1], train.n_steps))
    phases = [(phase1 + [("policy", ORACLE)], "recommender: worlds"),
              ([("policy", m) for m in cfg.methods], "recommender: policies")]
    timings: dict[str, Any] = {}
    for phase, desc in phases:
        totals = [recon_budget(cfg, n, train.n_steps) if k == "recon" else cfg.policy_timesteps for k, n in phase]
        outs = run_jobs(_job, [(cfg, k, n, run_dir) for k, n in phase], totals, cfg.workers, cfg.progress_bar, desc,
                        cfg.engine, cfg.address)
        timings.update({f"{k}:{n}": out for (k, n), out in zip(phase, outs, strict=True)})
    transition = transition_of(cfg)
    models = {m: method_class(m).load(_path(run_dir, "models", m), transition=transition) for m in cfg.methods}
    policies = {p: PlatformPolicy.load(_path(run_dir, "policies", p)) for p in [*cfg.methods, ORACLE]}
    metrics = {"config": dataclasses.asdict(cfg), "data": {"train": repr(train), "test": repr(test)},
               **held_out_log_likelihood(models, test, cfg.ll_samples, cfg.seed,
                                         {"log_likelihood": test.mask,
                                          "log_likelihood_unaimed": unaimed_steps(train, test, cfg.seed)}),
               "evaluation": evaluate(cfg, policies, models, train, test), "timings": timings,
               "wall_seconds": time.perf_counter() - t_start}
    with open(os.path.join(run_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2, default=float)
    with open(os.path.join(run_dir, "report.md"), "w") as f:
        f.write(report_markdown(metrics))
    return run_dir
