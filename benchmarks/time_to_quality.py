"""Time to quality per training recipe: ``python -m benchmarks.time_to_quality [--quick] [--worlds toy driver]``.

For each world (the toy world; the driver world's quick-preset logs) and each recipe, one torch thread, nothing else
running, three seeds: the wall-clock seconds of training (evaluation excluded) until the held-out log-likelihood of
the test logs' responses is within 1% of its final value, the final value, and on the toy world the seconds until
``pi_p`` and ``pi_d`` errors are <= 0.02 and ``|corr(a_H, a_h)|`` >= 0.9 against the known rules.  Medians over the
seeds are printed as a markdown table and everything is written to ``benchmarks/time_to_quality.json``.

Recipes (DEMER's networks unless named otherwise):

* ``SUP``: behaviour cloning of the response (``SUP``);
* ``likelihood``: maximum marginal likelihood alone, no simulation (``trainer="likelihood"``);
* ``likelihood+posterior``: the same with the importance-weighted bound, the hidden action's draws from a learned
  posterior ``q(a_H | o_A, a_A, a_B)`` (``likelihood_kwargs={"posterior": True}``);
* ``grounded``: Algorithm 1 with the likelihood term, model selection and the warm start (``likelihood_lr=1e-3,
  likelihood_steps=5, val_fraction=0.1, bc_warmstart_epochs=30``);
* ``paper``: Algorithm 1 as published (the class defaults).

Each training is one ``learn`` call; a callback scores the world after every epoch (likelihood recipes) or every
few iterations (adversarial ones), its own time excluded from the training seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

HERE = os.path.dirname(os.path.abspath(__file__))
RECIPES = ("SUP", "likelihood", "likelihood+posterior", "grounded", "paper")
GROUNDED = {"likelihood_lr": 1e-3, "likelihood_steps": 5, "val_fraction": 0.1, "bc_warmstart_epochs": 30}


def _worlds(quick: bool) -> dict[str, dict[str, Any]]:
    from sb3_demer.experiments import driver as D
    from sb3_demer.worlds import driver as W
    from sb3_demer.worlds import toy

    train, _ = toy.generate_toy_data(200 if quick else 1000, seed=1234)
    test, hidden = toy.generate_toy_data(50 if quick else 200, seed=1235)
    cfg = D.make_config("tiny" if quick else "quick")
    world = D.log_world(cfg)
    to_data = lambda period: D.TrajectoryDataset.from_dataframe(  # noqa: E731
        world.generate_logs(period, seed=cfg.data_seed), episode="driver_id", step="day", obs=list(W.OBS_NAMES),
        act_a=list(W.ACT_A_NAMES), act_b=list(W.ACT_B_NAMES))
    return {"toy": {"train": train, "test": test, "hidden": hidden, "transition": toy.toy_transition,
                    "n_envs": 200, "iterations": 10 if quick else 120, "every": 5},
            "driver": {"train": to_data("train"), "test": to_data("test"), "hidden": None,
                       "transition": W.driver_transition, "n_envs": cfg.n_envs,
                       "iterations": 4 if quick else cfg.iterations, "every": 4}}


def _model(recipe: str, w: dict[str, Any], seed: int) -> Any:
    from sb3_demer import DEMER, SUP

    if recipe == "SUP":
        return SUP(w["train"], w["transition"], seed=seed)
    if recipe.startswith("likelihood"):
        kwargs = {"likelihood_kwargs": {"posterior": True}} if recipe.endswith("+posterior") else {}
        return DEMER(w["train"], w["transition"], trainer="likelihood", seed=seed, **kwargs)
    extra = GROUNDED if recipe == "grounded" else {}
    return DEMER(w["train"], w["transition"], n_envs=w["n_envs"], seed=seed, **extra)


def _score(model: Any, w: dict[str, Any], seed: int) -> dict[str, float]:
    from sb3_demer.evaluation.toy import toy_metrics

    obs, act_a, act_b = w["test"].flat()
    out = {"test_ll": float(np.mean(model.log_prob_b(obs, act_a, act_b, n_samples=64, seed=seed)))}
    if w["hidden"] is not None:
        m = toy_metrics(model, w["test"], w["hidden"], rollouts=False)
        out.update({k: float(m[k]) for k in ("pi_d_error", "pi_p_error", "hidden_corr") if k in m})
    return out


class _Scores(BaseCallback):
    """Scores the world as it trains: after every epoch (likelihood recipes, whose ``on_step`` comes once per epoch)
    or every ``every`` iterations (adversarial recipes); the scoring time is excluded from ``seconds``."""

    def __init__(self, w: dict[str, Any], seed: int, every: int | None) -> None:
        super().__init__()
        self.w, self.seed, self.every, self.last = w, seed, every, 0
        self.trace: list[dict[str, float]] = []
        self.t0, self.eval_seconds = time.perf_counter(), 0.0

    def _on_step(self) -> bool:
        if self.every is not None:
            it = self.model.trainer.iteration
            if it == self.last or it % self.every:
                return True
            self.last = it
        self.record()
        return True

    def record(self) -> None:
        t = time.perf_counter()
        self.trace.append({"seconds": t - self.t0 - self.eval_seconds, **_score(self.model, self.w, self.seed)})
        self.eval_seconds += time.perf_counter() - t


def run_one(recipe: str, w: dict[str, Any], seed: int, max_epochs: int = 200) -> dict[str, Any]:
    """One training (one ``learn`` call) scored as it goes, then the world it keeps."""
    model = _model(recipe, w, seed)
    adversarial = recipe in ("grounded", "paper")
    scores = _Scores(w, seed, w["every"] if adversarial else None)
    budget = w["iterations"] * model.steps_per_iteration if adversarial else max_epochs * model.trainer.steps_per_iteration
    model.learn(budget, callback=scores)
    scores.record()  # the kept iterate (the best held-out one where the recipe selects)
    return {"trace": scores.trace, **_reached(scores.trace, w["hidden"] is not None)}


def _reached(trace: list[dict[str, float]], toy_targets: bool) -> dict[str, Any]:
    final = trace[-1]["test_ll"]
    within = next(p["seconds"] for p in trace if abs(p["test_ll"] - final) <= 0.01 * abs(final))
    out: dict[str, Any] = {"final_test_ll": final, "seconds_to_1pct": within, "total_seconds": trace[-1]["seconds"]}
    if toy_targets:
        ok = [p for p in trace if p.get("pi_d_error", 1) <= 0.02 and p.get("pi_p_error", 0) <= 0.02
              and abs(p.get("hidden_corr", 0)) >= 0.9]
        out["seconds_to_toy_targets"] = ok[0]["seconds"] if ok else None
        out["final_toy"] = {k: trace[-1].get(k) for k in ("pi_p_error", "pi_d_error", "hidden_corr")}
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small logs and budgets, one seed: a smoke run")
    p.add_argument("--worlds", nargs="+", default=["toy", "driver"], choices=("toy", "driver"))
    p.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=RECIPES)
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds (0 1 2; --quick: 0)")
    p.add_argument("--out", default=os.path.join(HERE, "time_to_quality.json"))
    args = p.parse_args(argv)
    th.set_num_threads(1)
    seeds = args.seeds or ([0] if args.quick else [0, 1, 2])
    worlds = _worlds(args.quick)
    res: dict[str, Any] = {"seeds": seeds, "quick": args.quick, "runs": {}}
    for wname in args.worlds:
        toy_col = " | to pi_p, pi_d <= 0.02, corr >= 0.9" if worlds[wname]["hidden"] is not None else ""
        print(f"| world | recipe | to within 1% of the final held-out LL | final held-out LL | training{toy_col} |")
        print("|---|---|---|---|---|" + ("---|" if toy_col else ""))
        for recipe in args.recipes:
            runs = [run_one(recipe, worlds[wname], s) for s in seeds]
            res["runs"][f"{wname}/{recipe}"] = runs
            print(row(wname, recipe, runs), flush=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)
    return res


def row(world: str, recipe: str, runs: list[dict[str, Any]]) -> str:
    med = lambda key: statistics.median(r[key] for r in runs)  # noqa: E731
    toy = ""
    if "seconds_to_toy_targets" in runs[0]:
        hits = [r["seconds_to_toy_targets"] for r in runs if r["seconds_to_toy_targets"] is not None]
        toy = (f" | {statistics.median(hits):.1f} s ({len(hits)}/{len(runs)} seeds)" if hits else
               f" | not reached (0/{len(runs)})")
    return (f"| {world} | {recipe} | {med('seconds_to_1pct'):.1f} s | {med('final_test_ll'):.4f} | "
            f"{med('total_seconds'):.1f} s{toy} |")


if __name__ == "__main__":
    main()
