"""The paper's artificial-environment experiment (§5.1): reconstruct the toy world with DEMER and MAIL and measure.

``python train.py`` runs :data:`PRESETS` ``["default"]``; ``python train.py toy --preset paper`` the multi-seed
comparison.  Writes ``logs/<run>/``: ``metrics.json`` (per seed and aggregated), figures, TensorBoard runs under
``tb/`` and models under ``models/<method>_seed<k>.zip``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_demer.config import AdversarialConfig, DiscriminatorConfig, WorldConfig
from sb3_demer.evaluation.metrics import fidelity_report
from sb3_demer.evaluation.toy import toy_metrics
from sb3_demer.evaluation.toy_plots import policy_maps, save_learning_curves, save_policy_maps
from sb3_demer.experiments.settings import (
    RunSettings,
    counts_logged_samples,
    experiment_methods,
    from_preset,
    grounding_kwargs,
    merge_kwargs,
    method_class,
    method_kwargs,
    training_kwargs,
)
from sb3_demer.jobs import ProgressReporter, run_jobs
from sb3_demer.options import derive, documented, option
from sb3_demer.worlds import toy

#: Targets of the default run, averaged over seeds.
TARGETS = {"pi_p_error": ("<=", 0.01), "pi_d_error": ("<=", 0.01), "hidden_abs_corr": (">=", 0.95)}


@documented
@dataclass
class ToyConfig(RunSettings):
    """Settings of the toy experiment (paper §5.1 implementation details as defaults)."""

    preset: str = derive(RunSettings, "preset", "default")
    methods: tuple[str, ...] = derive(RunSettings, "methods", ("DEMER", "MAIL", "GAIL", "SUP"))
    seeds: tuple[int, ...] = option((0,), "training seed(s)", cli="experiment", flag="--seed")
    iterations: int = derive(RunSettings, "iterations", 200)
    n_envs: int = derive(RunSettings, "n_envs", 200)
    data_seed: int = derive(RunSettings, "data_seed", 1234)
    sup_epochs: int = derive(RunSettings, "sup_epochs", 300)
    n_train_episodes: int = option(1000, "logged training episodes")
    n_test_episodes: int = option(200, "held-out logged episodes for the metrics")
    eval_every: int = option(20, "iterations between learning-curve evaluations", cli="experiment", minimum=1)
    # the logged a_d has a point mass exactly at its maximum, where clipping at the logged range biases the
    # adversarial methods (docs/toy.md): every method's a_B box is widened by 10%
    act_b_margin: float = derive(WorldConfig, "act_b_margin", 0.1, cli="experiment")
    disc_learning_rate: float = derive(DiscriminatorConfig, "learning_rate", cli="experiment", flag="--disc-lr")
    reward_form: str = derive(DiscriminatorConfig, "reward_form", cli="experiment")
    sub_sampling_factor: int = option(4, "TRPO only: its Fisher-vector products use every k-th sample of a batch "
                                         "(sb3-contrib's ``sub_sampling_factor``; 4 makes an iteration 1.8x faster "
                                         "with one torch thread, so 200 iterations fit the default run's 10 minutes)",
                                      cli="experiment", minimum=1)

PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {"seeds": (0, 1, 2)},
    "tiny": {"iterations": 4, "n_envs": 50, "n_train_episodes": 200, "n_test_episodes": 50, "eval_every": 2,
             "sup_epochs": 20, "progress_bar": False, "workers": 1, "sub_sampling_factor": 1},
}


def make_config(preset: str = "default", **overrides: Any) -> ToyConfig:
    """A :class:`ToyConfig` from a preset name and field overrides (``None`` overrides are ignored).

    Bad values are refused here, before any training starts.
    """
    cfg = from_preset(ToyConfig, PRESETS, preset, overrides, "toy", experiment_methods())
    for name in ("iterations", "n_train_episodes", "n_test_episodes", "sup_epochs", "eval_every",
                 "sub_sampling_factor"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name}: expected an integer >= 1, found {getattr(cfg, name)}")
    if not cfg.disc_learning_rate > 0:  # named as the experiment names it; the discriminator's config checks the rest
        raise ValueError(f"disc_learning_rate: expected > 0, found {cfg.disc_learning_rate}")
    # The components' own configurations validate the settings they receive, here in the parent process.
    WorldConfig(act_b_margin=cfg.act_b_margin)
    AdversarialConfig(n_envs=cfg.n_envs, n_generator_steps=cfg.n_generator_steps, **grounding_kwargs(cfg))
    training_kwargs(cfg)
    DiscriminatorConfig(learning_rate=cfg.disc_learning_rate, reward_form=cfg.reward_form)
    if not cfg.seeds:
        raise ValueError("seeds: expected at least one seed, found none")
    return cfg


def model_kwargs(cfg: ToyConfig, method: str) -> dict[str, Any]:
    """Constructor keyword arguments of ``method`` (but the seed and the TensorBoard folder): the config's training
    settings under ``cfg.model_kwargs``, less those the method does not take (SUP has no agents)."""
    kwargs = merge_kwargs({"algo": cfg.algo, "n_envs": cfg.n_envs, "n_generator_steps": cfg.n_generator_steps,
                           "act_b_margin": cfg.act_b_margin,
                           "disc_kwargs": {"learning_rate": cfg.disc_learning_rate, "reward_form": cfg.reward_form}},
                          training_kwargs(cfg), copy.deepcopy(cfg.model_kwargs))
    if str(cfg.algo).upper() == "TRPO":
        kwargs["agent_kwargs"] = {"sub_sampling_factor": cfg.sub_sampling_factor, **kwargs.get("agent_kwargs", {})}
    return method_kwargs(method, kwargs)


class MetricsCurveCallback(BaseCallback):
    """Evaluates the toy metrics every ``every_timesteps`` simulated steps; logs them to ``eval/`` and keeps them."""

    def __init__(self, every_timesteps: int, test: Any, test_hidden: np.ndarray) -> None:
        super().__init__()
        self.every = every_timesteps
        self.test, self.test_hidden = test, test_hidden
        self.points: list[dict[str, float]] = []
        self.next_at = every_timesteps
        self.seconds = 0.0
        self._t0: float | None = None  # None until training starts: the untrained point is at 0 s

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()

    def _on_step(self) -> bool:
        # Evaluation only reads deterministic predictions, so doing it mid-rollout changes nothing in training.
        if self.model.num_timesteps >= self.next_at:
            self.next_at += self.every
            self.record(self.model)
        return True

    def record(self, model: Any) -> None:
        """Evaluate now; evaluation time is excluded from ``seconds``."""
        if self._t0 is not None:
            self.seconds += time.perf_counter() - self._t0
        m = toy_metrics(model, self.test, self.test_hidden, rollouts=False)
        point = {"timesteps": int(model.num_timesteps), "seconds": round(self.seconds, 3), **m}
        self.points.append(point)
        for k, v in m.items():
            model.logger.record(f"eval/{k}", v)
        model.logger.dump(model.num_timesteps)
        self._t0 = time.perf_counter()


def _aggregate(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Mean and std over seeds of every scalar metric (and of each rollout error)."""
    flat: dict[str, list[float]] = {}
    for res in runs.values():
        for k, v in res["final"].items():
            if isinstance(v, dict):
                for kk, vv in v.items():
                    flat.setdefault(f"{k}.{kk}", []).append(vv)
            else:
                flat.setdefault(k, []).append(v)
        flat.setdefault("train_seconds", []).append(res["train_seconds"])
    return {k: {"mean": float(np.mean(v)), "std": float(np.std(v)), "n": len(v)} for k, v in flat.items()}


def _compare(aggregate: dict[str, dict[str, Any]]) -> dict[str, str]:
    """Which of DEMER and MAIL is better on each shared error metric (lower is better), as measured."""
    if "DEMER" not in aggregate or "MAIL" not in aggregate:
        return {}
    out = {}
    for key, d in aggregate["DEMER"].items():
        if key == "train_seconds" or key not in aggregate["MAIL"] or "error" not in key:
            continue
        m = aggregate["MAIL"][key]
        out[key] = ("DEMER" if d["mean"] < m["mean"] else "MAIL") + f" (DEMER {d['mean']:.4f}, MAIL {m['mean']:.4f})"
    return out


def _targets(aggregate: dict[str, dict[str, Any]]) -> dict[str, Any]:
    demer = aggregate.get("DEMER", {})
    out = {}
    for key, (op, bound) in TARGETS.items():
        if key in demer:
            value = demer[key]["mean"]
            out[key] = {"target": f"{op} {bound}", "value": value,
                        "met": bool(value <= bound if op == "<=" else value >= bound)}
    return out


def _toy_data(cfg: ToyConfig) -> tuple[Any, Any, np.ndarray]:
    train, _ = toy.generate_toy_data(cfg.n_train_episodes, seed=cfg.data_seed)
    test, test_hidden = toy.generate_toy_data(cfg.n_test_episodes, seed=cfg.data_seed + 1)
    return train, test, test_hidden


def _budget(cfg: ToyConfig, method: str) -> tuple[int, int]:
    """``(total_timesteps, evaluation interval)`` of one run: SUP and the likelihood trainer count logged samples, the
    others simulated steps."""
    if counts_logged_samples(cfg, method):
        n_steps = cfg.n_train_episodes * toy.HORIZON
        n_evals = max(1, cfg.iterations // cfg.eval_every)
        return cfg.sup_epochs * n_steps, max(1, cfg.sup_epochs // n_evals) * n_steps
    per_iter = method_class(method).iteration_steps(cfg.n_generator_steps, cfg.n_envs, toy.HORIZON)  # type: ignore[attr-defined]
    return cfg.iterations * per_iter, cfg.eval_every * per_iter


def _train_one(cfg: ToyConfig, method: str, seed: int, run_dir: str, queue: Any = None,
               job: int = 0) -> dict[str, Any]:
    """Train and measure one (method, seed); saves the model. Runs in a worker process when ``workers > 1``."""
    import torch as th

    if cfg.torch_threads:
        th.set_num_threads(cfg.torch_threads)
    train, test, test_hidden = _toy_data(cfg)
    model = method_class(method)(train, toy.toy_transition, seed=seed, tensorboard_log=os.path.join(run_dir, "tb"),
                            **model_kwargs(cfg, method))
    budget, every = _budget(cfg, method)
    if not counts_logged_samples(cfg, method):
        assert budget == cfg.iterations * model.steps_per_iteration, "budget out of step with the trainer"
    curve_cb = MetricsCurveCallback(every, test, test_hidden)
    curve_cb.init_callback(model)  # type: ignore[arg-type]
    curve_cb.record(model)  # the untrained state
    callbacks = [curve_cb] + ([ProgressReporter(queue, job)] if queue is not None else [])
    t0 = time.perf_counter()
    model.learn(budget, callback=callbacks, tb_log_name=f"{method}_seed{seed}",
                progress_bar=cfg.progress_bar and queue is None)
    train_seconds = time.perf_counter() - t0
    if curve_cb.points[-1]["timesteps"] != model.num_timesteps:
        curve_cb.record(model)
    final = toy_metrics(model, test, test_hidden, seed=seed)
    model.save(os.path.join(run_dir, "models", f"{method.lower()}_seed{seed}.zip"))
    return {"final": final, "untrained": curve_cb.points[0], "curve": curve_cb.points,
            "train_seconds": train_seconds, "num_timesteps": model.num_timesteps, "budget": budget}


def run_toy(cfg: ToyConfig) -> str:
    """Run the experiment; returns the run folder."""
    run_name = cfg.run_name or f"toy__{cfg.preset}__{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = os.path.join(cfg.out_dir, run_name)
    os.makedirs(os.path.join(run_dir, "models"), exist_ok=True)
    train, test, test_hidden = _toy_data(cfg)
    t_start = time.perf_counter()
    jobs = [(m, s) for m in cfg.methods for s in cfg.seeds]
    outputs = run_jobs(_train_one, [(cfg, m, s, run_dir) for m, s in jobs], [_budget(cfg, m)[0] for m, _ in jobs],
                       cfg.workers, cfg.progress_bar, "toy", cfg.engine, cfg.address)

    results: dict[str, dict[str, Any]] = {m: {} for m in cfg.methods}
    curves: dict[str, list[list[dict[str, float]]]] = {m: [] for m in cfg.methods}
    for (method, seed), out in zip(jobs, outputs, strict=True):
        results[method][str(seed)] = out
        curves[method].append(out["curve"])
    # Figures and the fidelity suite use each method's last seed, loaded back from its saved file.
    last_models = {m: method_class(m).load(os.path.join(run_dir, "models", f"{m.lower()}_seed{cfg.seeds[-1]}.zip"),
                                             transition=toy.toy_transition) for m in cfg.methods}
    aggregate = {m: _aggregate(r) for m, r in results.items()}
    obs, act_a, _ = test.flat()
    ref = {m: (obs, act_a, test_hidden[test.mask]) for m in last_models}
    figures = save_policy_maps(policy_maps(last_models, ref), run_dir)
    figures.append(save_learning_curves(curves, run_dir))
    # The method-agnostic fidelity suite (log-likelihood, trend and distribution of the response a_d): the columns
    # the paper reports for its real-world data.
    fidelity = fidelity_report(last_models, train, test, toy.toy_transition, {"a_d": 0}, run_dir, seed=0)
    figures += [os.path.join(run_dir, f) for f in ("distribution_a_d.png", "distribution_error_a_d.png")]
    metrics = {
        "config": dataclasses.asdict(cfg),
        "runs": results,
        "aggregate": aggregate,
        "demer_vs_mail": _compare(aggregate),
        "fidelity": fidelity,
        "targets": _targets(aggregate),
        "figures": [os.path.basename(p) for p in figures],
        "wall_seconds": time.perf_counter() - t_start,
    }
    with open(os.path.join(run_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2, default=float)
    return run_dir


def summary_table(metrics: dict[str, Any]) -> str:
    """Markdown table of the aggregated metrics: the mean, and ``± std`` over seeds where there are several."""
    keys = ["pi_p_error", "pi_d_error", "hidden_abs_corr", "hidden_spearman", "hidden_affine_mae", *(
        f"rollout_v_error.{p}" for p in ("learned", "const_0", "const_0.5", "const_1", "uniform"))]
    methods = list(metrics["aggregate"])
    keys = [k for k in keys if any(k in metrics["aggregate"][m] for m in methods)]
    lines = ["| metric | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for key in keys:
        cells = []
        for m in methods:
            a = metrics["aggregate"][m].get(key)
            cells.append("—" if not a else f"{a['mean']:.4f}" if a.get("n", 2) < 2 else
                         f"{a['mean']:.4f} ± {a['std']:.4f}")
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
