"""Many trainings at once on Ray Tune: seeds, ensemble members and hyper-parameter searches (the ``[ray]`` extra).

One entry point, :func:`run_sweep`: every training of a reconstruction method is a Tune trial, over seeds, ensemble
members (bootstrap resamples of the episodes) and a search space of the method's constructor arguments.

.. code-block:: python

    from sb3_demer.tune import run_sweep
    from ray import tune

    result = run_sweep("DEMER", data, my_transition, total_timesteps=200_000, seeds=(0, 1, 2),
                       param_space={"likelihood_lr": [0.0, 1e-3]})                   # a grid, x 3 seeds
    result = run_sweep("DEMER", data, my_transition, total_timesteps=200_000, search="optuna", num_samples=20,
                       scheduler="asha", param_space={"likelihood_lr": tune.loguniform(1e-4, 1e-2)})
    print(result.markdown())            # per trial and over seeds; logs/<run>/ holds tables, TensorBoard, models

* **Where**: Ray starts in-process on this machine (nothing to set up) unless ``address`` names a cluster
  (``"auto"``, ``"ray://host:10001"``).  Each trial takes ``cpus_per_trial`` CPUs and one torch thread per CPU,
  so trials never oversubscribe the cores.
* **Score**: every ``report_every`` iterations (epochs for SUP) a trial reports the held-out fidelity score
  ``val_nll``, the mean negative log-likelihood of the responses of ``val_fraction`` of the episodes held out of
  every trial's training (marginal over the hidden action for DEMER), with a checkpoint.  Searches (Tune's
  ``OptunaSearch``) and early stopping (ASHA or the median rule) use it.
* **Faults**: a trial whose training raises is reported (``status`` ``"ERROR"`` and its message) while the others
  go on; a trial whose worker dies is retried (``max_failures``) and resumes from its last checkpoint through the
  trainers' own ``resume_from``.
* **Results**: ``logs/<run>/trials.csv`` and ``results.json`` (one row per trial), ``summary.md`` (per
  configuration over seeds: mean, 95% bootstrap interval, interquartile mean as rliable reports them), every
  trial's TensorBoard run and model in its folder, ``best_config.json`` and ``best_model.zip``; with ``ensemble``,
  ``ensemble.zip`` per configuration.
"""

from __future__ import annotations

import copy
import csv
import json
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_demer.data import TrajectoryDataset
from sb3_demer.jobs import RAY_MISSING, require_ray  # noqa: F401 (RAY_MISSING: re-exported, the message's one home)
from wrappers.common import Transition

SEARCHES = ("grid", "optuna")
SCHEDULERS = (None, "asha", "median")
#: what a trial reports besides the score
_REPORTED = ("val_nll", "num_timesteps", "unit", "start_unit", "node_id", "pid", "seconds")


# ---------------------------------------------------------------------------------------------------- the trial
def _progress_unit(model: Any, callback_locals: Mapping[str, Any]) -> int:
    """Iterations done (adversarial methods) or epochs done (SUP, read from its learn loop)."""
    trainer = model.trainer
    if hasattr(trainer, "iteration"):
        return int(trainer.iteration)
    run = callback_locals.get("run")
    return int(run["epoch"]) if isinstance(run, Mapping) else int(trainer.n_epochs_trained)


def held_out_nll(model: Any, val: TrajectoryDataset, n_samples: int = 16) -> float:
    """Mean negative log-likelihood of ``val``'s responses under ``model`` (marginal over the hidden action)."""
    obs, act_a, act_b = val.flat()
    return float(-np.mean(model.log_prob_b(obs, act_a, act_b, n_samples=n_samples)))


class TuneReporter(BaseCallback):
    """An SB3 callback that reports the held-out score and the latest checkpoint to Tune at every
    ``report_every``-th iteration (epoch for SUP), inside a trial.

    It reports at the first step after an iteration ends: the weights are then those the trainer's checkpoint of
    that iteration holds.
    """

    def __init__(self, report_every: int, val: TrajectoryDataset, checkpoint_dir: str, start_unit: int,
                 t0: float) -> None:
        super().__init__()
        self.report_every, self.val, self.checkpoint_dir, self.t0 = report_every, val, checkpoint_dir, t0
        self.start_unit = self.last = start_unit

    def _on_step(self) -> bool:
        unit = _progress_unit(self.model, self.locals)
        if unit >= self.last + self.report_every and unit % self.report_every == 0:
            self.report(unit, checkpoint=True)
        return True

    def report(self, unit: int, checkpoint: bool, **extra: Any) -> None:
        """Send the score (and, with ``checkpoint``, the checkpoint folder) for ``unit`` iterations done."""
        import ray
        from ray import tune

        self.last = unit
        metrics = {"val_nll": held_out_nll(self.model, self.val), "num_timesteps": int(self.model.num_timesteps),
                   "unit": unit, "start_unit": self.start_unit, "node_id": ray.get_runtime_context().get_node_id(),
                   "pid": os.getpid(), "seconds": time.perf_counter() - self.t0, **extra}
        if checkpoint and os.path.exists(os.path.join(self.checkpoint_dir, "latest.zip")):
            tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(self.checkpoint_dir))
        else:
            tune.report(metrics)


def _nested(config: Mapping[str, Any]) -> dict[str, Any]:
    """Flat search-space keys to constructor arguments: ``"disc_kwargs.n_updates"`` -> ``{"disc_kwargs": {...}}``."""
    out: dict[str, Any] = {}
    for key, value in config.items():
        head, _, tail = key.partition(".")
        if tail:
            out.setdefault(head, {})[tail] = value
        else:
            out[key] = value
    return out


def _trial(config: dict[str, Any], *, method: str, data: TrajectoryDataset, val: TrajectoryDataset,
           transition: Transition, base_kwargs: dict[str, Any], total_timesteps: int, report_every: int) -> None:
    """One Tune trial: train ``method`` with the trial's configuration, report, save the model in the trial folder."""
    import torch as th
    from ray import tune

    from sb3_demer.methods import METHODS
    from sb3_demer.ensemble import bootstrap_episodes
    from sb3_demer.config import merge_kwargs

    t0 = time.perf_counter()
    config = dict(config)
    seed, member = int(config.pop("seed")), config.pop("member", None)
    th.set_num_threads(max(1, int(config.pop("_threads", 1))))
    trial_dir = tune.get_context().get_trial_dir()
    checkpoint_dir = os.path.join(trial_dir, "checkpoint_work")
    os.makedirs(checkpoint_dir, exist_ok=True)
    resume, start_unit = None, 0
    checkpoint = tune.get_checkpoint()
    if checkpoint is not None:  # a retry after the worker died: continue from the last reported checkpoint
        with checkpoint.as_directory() as folder:
            shutil.copy(os.path.join(folder, "latest.zip"), os.path.join(checkpoint_dir, "resume.zip"))
        resume = os.path.join(checkpoint_dir, "resume.zip")
    try:
        train = data if member is None else bootstrap_episodes(data, seed + 1000 + int(member))
        kwargs = merge_kwargs(base_kwargs, _nested(config))
        model = METHODS[method](train, transition, seed=seed + (int(member) if member is not None else 0),
                                tensorboard_log=os.path.join(trial_dir, "tb"), **kwargs)
        if resume is not None:
            from sb3_demer.serialization import read_file

            state = read_file(resume, method=method).train_json or {}
            start_unit = int(state.get("iteration", state.get("epoch", 0)))  # adversarial / SUP
        reporter = TuneReporter(report_every, val, checkpoint_dir, start_unit, t0)
        model.learn(total_timesteps, callback=reporter, checkpoint_dir=checkpoint_dir, checkpoint_every=report_every,
                    resume_from=resume)
        model.save(os.path.join(trial_dir, "model.zip"))
        unit = _progress_unit(model, {})
        reporter.report(unit, checkpoint=False, done=True, status="TERMINATED", error="")
    except Exception as err:  # reported as this trial's failure; the sweep goes on (a dead worker is retried)
        # the score is infinite (the worst) so that searches and schedulers read a failure, never a good value
        import ray

        tune.report({"val_nll": float("inf"), "status": "ERROR", "error": f"{type(err).__name__}: {err}", "done": True,
                     "start_unit": start_unit, "node_id": ray.get_runtime_context().get_node_id(), "pid": os.getpid(),
                     "seconds": time.perf_counter() - t0})


# ---------------------------------------------------------------------------------------------------- results
def interquartile_mean(x: Sequence[float]) -> float:
    """The mean of the middle 50% of the values (rliable's IQM: a 25% trimmed mean, fractional at the edges)."""
    x = np.sort(np.asarray(x, np.float64))
    n = x.size
    if n == 0:
        return float("nan")
    lo, hi = 0.25 * n, 0.75 * n
    weights = np.clip(np.minimum(np.arange(1, n + 1), hi) - np.maximum(np.arange(n), lo), 0, None)
    return float(np.sum(weights * x) / np.sum(weights))


def bootstrap_interval(x: Sequence[float], confidence: float = 0.95, n_resamples: int = 2000,
                       seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean (over seeds); a single value is its own interval."""
    x = np.asarray(x, np.float64)
    if x.size < 2:
        return (float(x[0]), float(x[0])) if x.size else (float("nan"), float("nan"))
    means = np.random.default_rng(seed).choice(x, size=(n_resamples, x.size)).mean(axis=1)
    alpha = (1 - confidence) / 2
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha))


@dataclass
class SweepResult:
    """What :func:`run_sweep` measured.

    :param run_dir: ``<out_dir>/<run_name>``
    :param trials: one row per trial: ``trial``, the searched settings, ``seed`` (and ``member``), ``status``
        (``"TERMINATED"``: finished, ``"ERROR"``: its training raised, ``"STOPPED"``: stopped early by the scheduler),
        ``error``, ``val_nll``, ``num_timesteps``, ``node_id``, ``start_unit`` (> 0: resumed), ``trial_dir``, ``model``
    :param groups: per configuration (the settings but the seed and member): ``n``, ``mean``, ``ci_low``,
        ``ci_high``, ``iqm`` of ``val_nll`` over its finished trials
    :param best: the finished trial with the lowest ``val_nll`` (``None`` if none finished)
    """

    run_dir: str
    trials: list[dict[str, Any]]
    groups: list[dict[str, Any]] = field(default_factory=list)
    best: dict[str, Any] | None = None

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [t for t in self.trials if t["status"] != "TERMINATED"]

    def markdown(self) -> str:
        """The per-configuration table over seeds and the failed trials, as Markdown."""
        lines = ["| configuration | trials | val_nll mean | 95% bootstrap CI | IQM |", "|---|---|---|---|---|"]
        for g in self.groups:
            lines.append(f"| {g['config'] or '(defaults)'} | {g['n']} | {g['mean']:.4f} | [{g['ci_low']:.4f}, "
                         f"{g['ci_high']:.4f}] | {g['iqm']:.4f} |")
        for t in self.failed:
            lines.append(f"\nfailed: {t['trial']} ({t['config']}, seed {t['seed']}): {t['error']}")
        if self.best is not None:
            lines.append(f"\nbest: {self.best['trial']} ({self.best['config'] or 'defaults'}, seed "
                         f"{self.best['seed']}): val_nll {self.best['val_nll']:.4f}")
        return "\n".join(lines)


def _describe(config: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(config.items()))


def _collect(results: Any, searched: Sequence[str]) -> list[dict[str, Any]]:
    rows = []
    for r in results:
        metrics = dict(r.metrics or {})
        cfg = dict(r.config or {})
        settings = {k: cfg[k] for k in searched if k in cfg}
        # a trial without a final report was stopped early by the scheduler (or failed in Ray itself)
        status = metrics.get("status", "ERROR" if r.error is not None else "STOPPED")
        error = metrics.get("error") or ("" if r.error is None else f"{type(r.error).__name__}: {r.error}")
        trial_dir = r.path
        model = os.path.join(trial_dir, "model.zip")
        rows.append({"trial": os.path.basename(trial_dir), "config": _describe(settings), "settings": settings,
                     "seed": cfg.get("seed"), "member": cfg.get("member"), "status": status, "error": error,
                     **{k: metrics.get(k) for k in _REPORTED}, "trial_dir": trial_dir,
                     "model": model if os.path.exists(model) else None})
    return sorted(rows, key=lambda row: (row["config"], row["member"] or 0, row["seed"]))


def _group(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[str, list[float]] = {}
    for row in rows:
        if row["status"] == "TERMINATED" and row["val_nll"] is not None:
            groups.setdefault(row["config"], []).append(float(row["val_nll"]))
    out = []
    for config, values in sorted(groups.items()):
        low, high = bootstrap_interval(values)
        out.append({"config": config, "n": len(values), "mean": float(np.mean(values)), "ci_low": low,
                    "ci_high": high, "iqm": interquartile_mean(values)})
    return out


def _write(result: SweepResult, meta: dict[str, Any]) -> None:
    run_dir = result.run_dir
    columns = ["trial", "config", "seed", "member", "status", "error", *_REPORTED, "model"]
    with open(os.path.join(run_dir, "trials.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(result.trials)
    with open(os.path.join(run_dir, "results.json"), "w") as f:
        json.dump({"sweep": meta, "trials": result.trials, "groups": result.groups, "best": result.best}, f,
                  indent=2, default=repr)
    with open(os.path.join(run_dir, "summary.md"), "w") as f:
        f.write(f"# Sweep {os.path.basename(run_dir)}: {meta['method']}, score val_nll (lower is better)\n\n")
        f.write(result.markdown() + "\n")
    if result.best is not None and result.best["model"]:
        shutil.copy(result.best["model"], os.path.join(run_dir, "best_model.zip"))
        with open(os.path.join(run_dir, "best_config.json"), "w") as f:
            json.dump({**result.best["settings"], "seed": result.best["seed"]}, f, indent=2, default=repr)


# ---------------------------------------------------------------------------------------------------- the sweep
def _param_space(tune: Any, param_space: Mapping[str, Any], search: str, seeds: Sequence[int],
                 ensemble: int) -> dict[str, Any]:
    """Tune's space: lists become grids (or Optuna's categorical choices), seeds and members grids."""
    space: dict[str, Any] = {}
    for key, value in param_space.items():
        if isinstance(value, list | tuple):
            if not value:
                raise ValueError(f"param_space: {key!r} has an empty list of values")
            space[key] = tune.grid_search(list(value)) if search == "grid" else tune.choice(list(value))
        else:
            space[key] = value
    # a search samples configurations one at a time: it takes one seed (then re-train the best over seeds)
    space["seed"] = tune.grid_search(list(seeds)) if search == "grid" else int(seeds[0])
    if ensemble:
        space["member"] = tune.grid_search(list(range(ensemble)))
    return space


def _check(method: str, data: Any, transition: Any, search: str, scheduler: str | None, seeds: Sequence[int],
           total_timesteps: int, report_every: int, val_fraction: float, ensemble: int, cpus_per_trial: float,
           num_samples: int, param_space: Mapping[str, Any]) -> None:
    import pickle

    from sb3_demer.methods import METHODS

    if method not in METHODS:
        raise ValueError(f"method: expected one of {list(METHODS)}, found {method!r}")
    if not isinstance(data, TrajectoryDataset):
        raise TypeError(f"data: expected a TrajectoryDataset, found {type(data).__name__}")
    try:
        pickle.dumps(transition)
    except Exception as err:
        raise TypeError(f"transition: trials run in other processes and need a picklable transition (a "
                        f"module-level function), found {transition!r}") from err
    if search not in SEARCHES:
        raise ValueError(f"search: expected one of {SEARCHES}, found {search!r}")
    if scheduler not in SCHEDULERS:
        raise ValueError(f"scheduler: expected one of {SCHEDULERS}, found {scheduler!r}")
    if not seeds:
        raise ValueError("seeds: expected at least one seed, found none")
    for name, value, low in (("total_timesteps", total_timesteps, 1), ("report_every", report_every, 1),
                             ("num_samples", num_samples, 1)):
        if not isinstance(value, int) or value < low:
            raise ValueError(f"{name}: expected an integer >= {low}, found {value!r}")
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction: expected a share in (0, 1) of episodes held out for the score, found "
                         f"{val_fraction!r}")
    if ensemble == 1 or ensemble < 0:
        raise ValueError(f"ensemble: expected 0 (none) or at least 2 members, found {ensemble}")
    if search != "grid" and (len(seeds) > 1 or ensemble):
        raise ValueError(f"seeds, ensemble: search={search!r} samples one configuration at a time and takes one seed "
                         f"and no ensemble, found seeds {list(seeds)} and ensemble {ensemble}; search with one seed, "
                         "then train the best configuration over seeds with a grid sweep")
    if not cpus_per_trial > 0:
        raise ValueError(f"cpus_per_trial: expected > 0, found {cpus_per_trial!r}")
    reserved = {"seed", "member", "_threads"} & set(param_space)
    if reserved:
        raise ValueError(f"param_space: {sorted(reserved)} are set by the sweep (seeds=, ensemble=), not searched")


def run_sweep(method: str, data: TrajectoryDataset, transition: Transition, total_timesteps: int, *,
              param_space: Mapping[str, Any] | None = None, seeds: Sequence[int] = (0,), ensemble: int = 0,
              method_kwargs: Mapping[str, Any] | None = None, report_every: int = 5, val_fraction: float = 0.1,
              search: str = "grid", num_samples: int = 1, scheduler: str | None = None,
              max_concurrent_trials: int | None = None, cpus_per_trial: float = 1, address: str | None = None,
              max_failures: int = 1, out_dir: str = "logs", run_name: str | None = None,
              verbose: int = 0) -> SweepResult:
    """Train ``method`` on ``data`` as Ray Tune trials: over ``seeds``, ``ensemble`` members and ``param_space``.

    :param method: ``"DEMER"``, ``"MAIL"``, ``"GAIL"`` or ``"SUP"``
    :param data: the logged episodes; ``val_fraction`` of them are held out of every trial for the score
    :param transition: the predefined transition, a module-level (picklable) function
    :param total_timesteps: every trial's ``learn`` budget
    :param param_space: constructor arguments to search: a list is a grid (or Optuna's categorical choice), a Tune
        domain (``tune.loguniform(1e-4, 1e-2)``) is sampled; ``"disc_kwargs.n_updates"`` reaches a nested setting
    :param seeds: every configuration is trained once per seed
    :param ensemble: ``E >= 2``: every configuration and seed trains ``E`` members on bootstrap resamples of the
        episodes (member ``i``: seed ``seed + i``, resample seed ``seed + 1000 + i``, as
        :class:`~sb3_demer.ensemble.Ensemble`) and ``ensemble_<k>.zip`` holds each configuration's ensemble
    :param method_kwargs: constructor arguments of every trial (the searched ones override them)
    :param report_every: iterations (epochs for SUP) between reports and checkpoints
    :param search: ``"grid"`` (every combination) or ``"optuna"`` (``num_samples`` configurations chosen by Tune's
        ``OptunaSearch``, TPE, on ``val_nll``)
    :param num_samples: Tune's ``num_samples`` (with a grid: repeats of the whole grid)
    :param scheduler: ``None``, ``"asha"`` (``ASHAScheduler``) or ``"median"`` (``MedianStoppingRule``) on ``val_nll``
    :param max_concurrent_trials: at most this many trials at once (default: as many as the CPUs allow)
    :param cpus_per_trial: CPUs (and torch threads) per trial
    :param address: an existing Ray cluster (``"auto"``, ``"ray://host:10001"``, ``"host:6379"``); ``None``: the
        connection this process already has (left open), else Ray starts in-process on this machine (shut down
        afterwards)
    :param max_failures: retries of a trial whose worker died (each resumes from the trial's last checkpoint)
    :param out_dir: the folder of ``<run_name>/`` (default ``sweep__<method>__<time>``)
    :param verbose: Tune's console output (0 silent, 1 status tables)
    """
    ray = require_ray()
    from ray import tune

    param_space = dict(param_space or {})
    _check(method, data, transition, search, scheduler, seeds, total_timesteps, report_every, val_fraction,
           ensemble, cpus_per_trial, num_samples, param_space)
    run_name = run_name or f"sweep__{method.lower()}__{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = os.path.abspath(os.path.join(out_dir, run_name))
    os.makedirs(run_dir, exist_ok=True)
    if address is not None and ray.is_initialized():
        raise ValueError(f"address: this process is already connected to Ray (ray.init was called), found address "
                         f"{address!r}; pass address=None to use that connection, or call ray.shutdown() first")
    train, val = data.split(val_fraction, seed=0)
    started = not ray.is_initialized()  # a connection the caller made stays open; one made here is closed
    if started:
        ray.init(address=address, include_dashboard=False, logging_level="ERROR", log_to_driver=bool(verbose))
    try:
        space = _param_space(tune, param_space, search, seeds, ensemble)
        space["_threads"] = max(1, int(cpus_per_trial))
        trainable = tune.with_resources(
            tune.with_parameters(_trial, method=method, data=train, val=val, transition=transition,
                                 base_kwargs=copy.deepcopy(dict(method_kwargs or {})),
                                 total_timesteps=int(total_timesteps), report_every=int(report_every)),
            {"cpu": cpus_per_trial})
        tune_config = tune.TuneConfig(num_samples=num_samples, max_concurrent_trials=max_concurrent_trials,
                                      **_search_and_scheduler(search, scheduler))
        run_config = tune.RunConfig(name=run_name, storage_path=os.path.abspath(out_dir), verbose=verbose,
                                    failure_config=tune.FailureConfig(max_failures=max_failures))
        results = tune.Tuner(trainable, param_space=space, tune_config=tune_config, run_config=run_config).fit()
        rows = _collect(results, list(param_space))
    finally:
        if started:
            ray.shutdown()
    result = SweepResult(run_dir, rows, _group(rows))
    finished = [r for r in rows if r["status"] == "TERMINATED" and r["val_nll"] is not None]
    result.best = min(finished, key=lambda r: r["val_nll"]) if finished else None
    meta = {"method": method, "total_timesteps": total_timesteps, "seeds": list(seeds), "ensemble": ensemble,
            "search": search, "scheduler": scheduler, "num_samples": num_samples, "report_every": report_every,
            "val_fraction": val_fraction, "address": address, "param_space": {k: repr(v) for k, v in
                                                                              param_space.items()}}
    _write(result, meta)
    if ensemble:
        _write_ensembles(result, transition, data)
    return result


def _search_and_scheduler(search: str, scheduler: str | None) -> dict[str, Any]:
    out: dict[str, Any] = {"metric": "val_nll", "mode": "min"}
    if search == "optuna":
        from ray.tune.search.optuna import OptunaSearch

        out["search_alg"] = OptunaSearch()
    if scheduler == "asha":
        from ray.tune.schedulers import ASHAScheduler

        out["scheduler"] = ASHAScheduler(grace_period=1, reduction_factor=2)
    elif scheduler == "median":
        from ray.tune.schedulers import MedianStoppingRule

        out["scheduler"] = MedianStoppingRule(grace_period=1, min_samples_required=2)
    return out


def _write_ensembles(result: SweepResult, transition: Transition, data: TrajectoryDataset) -> None:
    """One :class:`~sb3_demer.ensemble.Ensemble` file per configuration and seed from its finished members."""
    from sb3_demer.ensemble import Ensemble
    from sb3_demer.methods import load_any

    groups: dict[tuple[str, Any], list[str]] = {}
    for row in result.trials:
        if row["status"] == "TERMINATED" and row["model"]:
            groups.setdefault((row["config"], row["seed"]), []).append(row["model"])
    written = []
    for k, ((config, seed), paths) in enumerate(sorted(groups.items(), key=lambda kv: str(kv[0]))):
        if len(paths) < 2:
            continue
        members = [load_any(p, transition=transition) for p in paths]
        path = os.path.join(result.run_dir, f"ensemble_{k}.zip")
        Ensemble.from_members(members, spec=data.spec(), transition=transition).save(path)
        written.append({"file": os.path.basename(path), "config": config, "seed": seed, "members": len(paths)})
    with open(os.path.join(result.run_dir, "ensembles.json"), "w") as f:
        json.dump(written, f, indent=2, default=repr)
