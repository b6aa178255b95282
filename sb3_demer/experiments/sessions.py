"""Item recommendation with discrete actions in the ground-truth session world, end to end.

``python train.py sessions`` (``--preset quick``, the default):

1. the true world (:mod:`sb3_demer.worlds.sessions`) writes a training period and a later, drifted test period of
   click logs under the logged recommender (``data/train.parquet``, ``data/test.parquet``: an integer ``item``
   column and boolean ``clicked`` / ``left`` columns, so ``a_A`` is ``Discrete(5)`` and ``a_B`` ``MultiBinary(2)``),
   read back with :meth:`TrajectoryDataset.from_parquet`; sessions end when the user leaves (variable lengths);
2. SUP, GAIL, MAIL and DEMER rebuild the world from the training logs; fidelity on the test logs: log-likelihood,
   the trend of the click and exit rates, the total-variation error of their distributions, and the distribution
   of session lengths when each rebuilt world runs the logged recommender (closed loop, exits included);
3. a platform policy is trained in each rebuilt world with the same SB3 algorithm and budget, and an **oracle** in
   the true world (test-period dynamics);
4. every policy (and the logged one) is evaluated in every rebuilt world and in the true world, and A/B-tested
   against the logged recommender on a fresh population: revenue, clicks and session length per session with 95%
   intervals; each policy's share of the oracle's gain.

Writes ``logs/<run>/``: ``metrics.json``, ``report.md``, ``ab_test.png``, ``fidelity/``, TensorBoard runs (``tb/``),
models (``models/``) and platform policies (``policies/``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_demer.certificate import against_truth, verdict_table
from sb3_demer.config import AdversarialConfig, DiscriminatorConfig
from sb3_demer.data import TrajectoryDataset
from sb3_demer.evaluation.ab_test import relative_change
from sb3_demer.evaluation.metrics import distribution_error, episode_outcomes, fidelity_report, spearman
from sb3_demer.experiments.settings import (
    RunSettings,
    WorldExperimentSettings,
    certifier as make_certifier,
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
from sb3_demer.worlds import sessions as S

ORACLE, LOGGED, TRUTH = "oracle", "logged", "true world"
#: the per-session outcomes the A/B test compares
OUTCOMES = ("revenue", "clicks", "length")


@documented
@dataclass
class SessionsConfig(WorldExperimentSettings):
    """Settings of the session experiment (the shared ones: :class:`WorldExperimentSettings`)."""

    n_users: int = option(3000, "logged users (one session per period each)", cli="experiment", flag="--users",
                          minimum=4)
    horizon: int = derive(WorldExperimentSettings, "horizon", 20)
    iterations: int = derive(RunSettings, "iterations", 60)
    policy_timesteps: int = derive(WorldExperimentSettings, "policy_timesteps", 100_000)
    policy_n_envs: int = derive(WorldExperimentSettings, "policy_n_envs", 128)
    ab_users: int = option(20_000, "users of the A/B test (a fresh population: half treatment, half control)")
    ll_samples: int = derive(WorldExperimentSettings, "ll_samples", 64)
    absorbing: bool = derive(DiscriminatorConfig, "absorbing", cli="experiment")


PRESETS: dict[str, dict[str, Any]] = {
    "quick": {},
    "tiny": {"n_users": 60, "horizon": 6, "iterations": 2, "n_envs": 16, "sup_epochs": 3, "policy_timesteps": 512,
             "policy_n_envs": 16, "ab_users": 200, "ll_samples": 4, "progress_bar": False, "workers": 1,
             "model_kwargs": {"net_arch": [16, 16], "disc_kwargs": {"n_updates": 2, "batch_size": 64}}},
}


def make_config(preset: str = "quick", **overrides: Any) -> SessionsConfig:
    """A :class:`SessionsConfig` from a preset name and field overrides (``None`` overrides are ignored)."""
    cfg = from_preset(SessionsConfig, PRESETS, preset, overrides, "sessions", ("SUP", "GAIL", "MAIL", "DEMER"))
    for name in ("n_users", "horizon", "iterations", "sup_epochs", "policy_timesteps", "policy_n_envs", "ab_users",
                 "ll_samples"):
        if getattr(cfg, name) < (4 if name in ("n_users", "ab_users") else 1):
            raise ValueError(f"{name}: expected an integer >= {4 if name in ('n_users', 'ab_users') else 1}, found "
                             f"{getattr(cfg, name)}")
    if cfg.horizon > S.HORIZON_SCALE:
        raise ValueError(f"horizon: expected at most {S.HORIZON_SCALE:g} steps (the observation's time unit), found "
                         f"{cfg.horizon}")
    AdversarialConfig(n_envs=cfg.n_envs, n_generator_steps=cfg.n_generator_steps, **grounding_kwargs(cfg))
    training_kwargs(cfg)
    return cfg


# ---------------------------------------------------------------------------------------------------- data
def log_world(cfg: SessionsConfig) -> S.SessionWorld:
    """The true world whose users are logged."""
    return S.SessionWorld(n_users=cfg.n_users, horizon=cfg.horizon, seed=cfg.data_seed)


def ab_world(cfg: SessionsConfig) -> S.SessionWorld:
    """The true world of the A/B test and the true-world evaluation: ``ab_users`` users drawn afresh."""
    return S.SessionWorld(n_users=cfg.ab_users, horizon=cfg.horizon, seed=cfg.data_seed + 1)


def write_logs(cfg: SessionsConfig, run_dir: str) -> dict[str, str]:
    """Write the training- and test-period logs as long-format parquet; returns their paths."""
    return write_period_logs(log_world(cfg), run_dir, cfg.data_seed)


def read_logs(path: str) -> TrajectoryDataset:
    """One period of logs as the reconstructions see them: the spaces are inferred from the columns' dtypes."""
    return TrajectoryDataset.from_parquet(path, episode="session_id", step="step", obs=list(S.OBS_NAMES),
                                          act_a=list(S.ACT_A_NAMES), act_b=list(S.ACT_B_NAMES))


class LoggedPolicy:
    """The existing recommender (with its exploration) as a seeded batched callable."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return S.logged_policy(np.asarray(obs, np.float64), self.rng)


def _model_path(run_dir: str, method: str) -> str:
    return os.path.join(run_dir, "models", f"{method.lower()}.zip")


def _policy_path(run_dir: str, name: str) -> str:
    return os.path.join(run_dir, "policies", f"{name.lower()}.zip")


# ---------------------------------------------------------------------------------------------------- jobs
def _job(cfg: SessionsConfig, kind: str, name: str, run_dir: str, queue: Any = None, job: int = 0) -> dict[str, Any]:
    """One training job (in a worker process when ``workers > 1``): ``"recon"`` (method ``name`` from the training
    logs) or ``"policy"`` (a platform policy in ``name``'s rebuilt world, or the oracle in the true world)."""
    from sb3_demer.reconstructed_env import ReconstructedVecEnv

    callback, show_bar, tb = job_context(cfg, run_dir, queue, job)
    t0 = time.perf_counter()
    train = read_logs(os.path.join(run_dir, "data", "train.parquet"))
    if kind == "recon":
        return train_reconstruction(cfg, name, train, S.session_transition, _model_path(run_dir, name), seed=cfg.seed,
                                    tensorboard_log=tb, tb_log_name=name, callback=callback, progress_bar=show_bar,
                                    extra={"disc_kwargs": {"absorbing": True}} if cfg.absorbing else None)
    if name == ORACLE:
        test = read_logs(os.path.join(run_dir, "data", "test.parquet"))
        response = S.TrueSessionResponse(log_world(cfg), test.spec(), "test", seed=cfg.seed + 1)
        venv = ReconstructedVecEnv(response, S.session_transition, S.platform_reward, cfg.policy_n_envs, seed=cfg.seed)
    else:
        model = method_class(name).load(_model_path(run_dir, name), transition=S.session_transition)
        venv = model.make_vec_env(cfg.policy_n_envs, S.platform_reward, seed=cfg.seed)
    policy = train_platform_policy(venv, cfg.policy_algo, cfg.policy_timesteps, seed=cfg.seed, tensorboard_log=tb,
                                   tb_log_name=f"policy_{name}", callback=callback, progress_bar=show_bar)
    policy.save(_policy_path(run_dir, name))
    return {"train_seconds": time.perf_counter() - t0, "num_timesteps": int(policy.model.num_timesteps),
            "budget": cfg.policy_timesteps}


# ---------------------------------------------------------------------------------------------------- evaluation
def session_totals(run: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-session totals of :meth:`SessionWorld.rollout`: ``revenue``, ``clicks`` and ``length``."""
    n, horizon = run["obs"].shape[:2]
    mask = (np.arange(horizon)[None, :] < run["lengths"][:, None]).reshape(-1)
    obs, a, b = (run[g].reshape(n * horizon, -1) for g in ("obs", "act_a", "act_b"))
    revenue = np.where(mask, S.platform_reward(obs, a, b), 0.0).reshape(n, horizon).sum(axis=1)
    clicks = np.where(mask, b[:, 0], 0.0).reshape(n, horizon).sum(axis=1)
    return {"revenue": revenue, "clicks": clicks, "length": run["lengths"].astype(np.float64)}


def ab_test(cfg: SessionsConfig, policies: dict[str, Any]) -> dict[str, Any]:
    """Each policy (treatment) against the logged recommender (control) on a fresh population of ``ab_users``
    users split at random, test-period dynamics: relative changes with 95% intervals, and the groups' totals."""
    world = ab_world(cfg)
    treat = np.random.default_rng((cfg.seed, 7)).random(world.n_users) < 0.5
    t_idx, c_idx = np.flatnonzero(treat), np.flatnonzero(~treat)
    control = session_totals(world.rollout(None, "test", cfg.seed + 1, users=c_idx))
    out: dict[str, Any] = {"control": {k: float(v.mean()) for k, v in control.items()}, "policies": {}}
    for name, policy in policies.items():
        totals = session_totals(world.rollout(policy, "test", cfg.seed, users=t_idx))
        out["policies"][name] = {k: relative_change(totals[k], control[k]) for k in OUTCOMES}
    return out


def evaluate(cfg: SessionsConfig, policies: dict[str, Any], worlds: dict[str, Any],
             test: TrajectoryDataset) -> dict[str, Any]:
    """Every policy's return in every rebuilt world and in the true world, the oracle shares, the ranking
    agreement, the A/B tests and the closed-loop session lengths of the logged recommender in each world."""
    init_obs, full = test.obs[:, 0], np.full(test.n_episodes, cfg.horizon)
    acting = {p: LoggedPolicy(cfg.seed) if p == LOGGED else pol for p, pol in policies.items()}
    sim = {w: {p: episode_outcomes(model, pol, S.platform_reward, init_obs, full, S.session_transition,
                                   seed=cfg.seed) for p, pol in acting.items()} for w, model in worlds.items()}
    truth = ab_world(cfg)
    true_totals = {p: session_totals(truth.rollout(None if p == LOGGED else pol, "test", cfg.seed))
                   for p, pol in policies.items()}
    true_returns = {p: float(t["revenue"].mean()) for p, t in true_totals.items()}
    sim_returns = {w: {p: float(o["returns"].mean()) for p, o in r.items()} for w, r in sim.items()}
    names = list(policies)
    gain = true_returns[ORACLE] - true_returns[LOGGED]
    edges = np.arange(cfg.horizon + 1) + 0.5  # one bin per session length 1 .. horizon
    lengths = {w: distribution_error(r[LOGGED]["lengths"], test.lengths, bins=edges) for w, r in sim.items()}
    return {
        "sim_returns": sim_returns, "true_returns": true_returns,
        "true_means": {p: {k: float(v.mean()) for k, v in t.items()} for p, t in true_totals.items()},
        "oracle_share": {p: (true_returns[p] - true_returns[LOGGED]) / gain if gain > 0 else None
                         for p in names if p not in (ORACLE, LOGGED)},
        "ranking_spearman": {w: spearman(np.array([r[p] for p in names]), np.array([true_returns[p] for p in names]))
                             for w, r in sim_returns.items()},
        "session_lengths": {w: {"mean": float(r[LOGGED]["lengths"].mean()), "real_mean": float(test.lengths.mean()),
                                "total_variation": d["total_variation"]} for (w, r), d in
                            zip(sim.items(), lengths.values(), strict=True)},
        "ab_test": ab_test(cfg, {p: pol for p, pol in policies.items() if p != LOGGED}),
    }


def report_markdown(metrics: dict[str, Any]) -> str:
    """The run's report: fidelity per method, then each policy in the true world and its A/B test."""
    fid, ev, methods = metrics["fidelity"], metrics["evaluation"], metrics["config"]["methods"]
    lines = [f"# Session world: {metrics['data']['train']}", "",
             "## Fidelity on the test logs", "",
             "Log-likelihood of the logged (clicked, left) per step; trend: Pearson of the per-step click and exit "
             "rates (logged items replayed); TV: total-variation distance of the click / exit shares, and of the "
             "four joint (clicked, left) outcomes sampled at the logged steps; session lengths: the logged "
             "recommender run in each world until the user leaves (closed loop).", "",
             "| method | test LL | trend clicked | trend left | TV clicked | TV left | TV joint | mean session length "
             f"(real {ev['session_lengths'][methods[0]]['real_mean']:.2f}) | TV session lengths |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        r, ln = fid[m], ev["session_lengths"][m]
        lines.append(f"| {m} | {r['log_likelihood']['test']['response']:.4f} | {r['trend']['clicked']['pearson']:.3f} "
                     f"| {r['trend']['left']['pearson']:.3f} | {r['distribution']['clicked']['total_variation']:.4f} "
                     f"| {r['distribution']['left']['total_variation']:.4f} | {r['joint']['total_variation']:.4f} "
                     f"| {ln['mean']:.2f} | {ln['total_variation']:.3f} |")
    cell = lambda d: f"{d['delta_pct']:+.1f} [{d['ci_low']:+.1f}, {d['ci_high']:+.1f}]"  # noqa: E731
    ab = ev["ab_test"]
    lines += ["", "## Platform policies in the true world (test period)", "",
              f"Revenue per session of the logged recommender: {ev['true_returns'][LOGGED]:.3f}; A/B tests on "
              f"{metrics['config']['ab_users']} fresh users (half control: the logged recommender).", "",
              "| policy trained in | true revenue / session | share of the oracle's gain | its own world's estimate "
              "| Δrevenue % [95% CI] | Δclicks % | Δsession length % |", "|---|---|---|---|---|---|---|"]
    for p in [*methods, ORACLE]:
        share = ev["oracle_share"].get(p)
        own = ev["sim_returns"][p][p] if p in ev["sim_returns"] else None
        a = ab["policies"][p]
        lines.append(f"| {p} | {ev['true_returns'][p]:.3f} | {'—' if share is None else f'{100 * share:.0f}%'} | "
                     f"{'—' if own is None else f'{own:.3f}'} | {cell(a['revenue'])} | {cell(a['clicks'])} | "
                     f"{cell(a['length'])} |")
    lines += ["", "Ranking of the policies (Spearman with the true world): "
              + ", ".join(f"{w} {v:.2f}" for w, v in ev["ranking_spearman"].items()), "",
              "![A/B test](ab_test.png)", "", "Fidelity figures and tables: [fidelity/report.md](fidelity/report.md)", ""]
    return "\n".join(lines)


def save_ab_figure(evaluation: dict[str, Any], run_dir: str) -> str:
    """Bar chart of each policy's Δrevenue in the A/B test with its 95% interval (``ab_test.png``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = evaluation["ab_test"]["policies"]
    names = list(res)
    mid = np.array([res[p]["revenue"]["delta_pct"] for p in names])
    err = np.array([[mid[i] - res[p]["revenue"]["ci_low"], res[p]["revenue"]["ci_high"] - mid[i]]
                    for i, p in enumerate(names)]).T
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(names, mid, yerr=err, capsize=4, color=["C0"] * (len(names) - 1) + ["k"])
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_ylabel("Δ revenue per session % (95% CI)")
    ax.set_title("A/B test against the logged recommender (true world)")
    fig.tight_layout()
    path = os.path.join(run_dir, "ab_test.png")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def run_sessions(cfg: SessionsConfig) -> str:
    """Run the experiment; returns the run folder."""
    run_name = cfg.run_name or f"sessions__{cfg.preset}__{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = os.path.join(cfg.out_dir, run_name)
    os.makedirs(run_dir, exist_ok=True)
    t_start = time.perf_counter()
    paths = write_logs(cfg, run_dir)
    train, test = read_logs(paths["train"]), read_logs(paths["test"])
    phase1 = sorted([("recon", m) for m in cfg.methods], key=lambda j: -recon_budget(cfg, j[1], train.n_steps))
    phases = [(phase1 + [("policy", ORACLE)], "sessions: worlds"), ([("policy", m) for m in cfg.methods],
                                                                    "sessions: policies")]
    timings: dict[str, Any] = {}
    for phase, desc in phases:
        totals = [recon_budget(cfg, n, train.n_steps) if k == "recon" else cfg.policy_timesteps for k, n in phase]
        outs = run_jobs(_job, [(cfg, k, n, run_dir) for k, n in phase], totals, cfg.workers, cfg.progress_bar, desc,
                        cfg.engine, cfg.address)
        timings.update({f"{k}:{n}": out for (k, n), out in zip(phase, outs, strict=True)})
    models = {m: method_class(m).load(_model_path(run_dir, m), transition=S.session_transition) for m in cfg.methods}
    fidelity = fidelity_report(models, train, test, S.session_transition, {"clicked": 0, "left": 1},
                               os.path.join(run_dir, "fidelity"), n_samples=cfg.ll_samples, seed=cfg.seed)
    policies: dict[str, Any] = {LOGGED: None, **{p: PlatformPolicy.load(_policy_path(run_dir, p))
                                                 for p in [*cfg.methods, ORACLE]}}
    evaluation = evaluate(cfg, policies, models, test)
    certifier = make_certifier(train, test, list(models.values()), S.platform_reward, S.session_transition, cfg.seed)
    evaluation["certificates"] = against_truth(certifier, {p: pol for p, pol in policies.items() if p != LOGGED},
                                               evaluation["true_returns"], evaluation["true_returns"][LOGGED])
    figures = [os.path.basename(save_ab_figure(evaluation, run_dir))]
    metrics = {"config": dataclasses.asdict(cfg), "data": {"train": repr(train), "test": repr(test)},
               "fidelity": fidelity, "evaluation": evaluation, "timings": timings, "figures": figures,
               "wall_seconds": time.perf_counter() - t_start}
    with open(os.path.join(run_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2, default=float)
    with open(os.path.join(run_dir, "report.md"), "w") as f:
        f.write(report_markdown(metrics) + "\n" + verdict_table(evaluation["certificates"]))
    return run_dir
