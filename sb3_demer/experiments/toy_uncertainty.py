"""Does an uncertainty score rank a rebuilt toy world's counterfactual errors?

The toy world's rules are known, so each constant platform program ``a_p = c`` (``c`` on a grid over ``[0, 1]``,
programs the logged policy ``pi_p`` never runs for long) and uniformly random programs give a true rollout error of
a reconstruction: the mean ``|v_t - v_hat_t|`` from held-out start states (as ``rollout_v_error`` of
:mod:`sb3_demer.evaluation.toy`). Per score, the mean uncertainty along the reconstruction's own rollout is compared
with that error across the programs (Spearman):

* ``SUP ensemble``: the disagreement of an ensemble of SUP members (bootstrap resamples, trained here in seconds);
* ``DEMER discriminator`` and ``DEMER support``: the discriminator score and the platform support of a saved DEMER
  toy model (for example the one ``python train.py`` wrote), each against that model's own rollout error.

    python -m sb3_demer.experiments.toy_uncertainty logs/<toy run>/models/demer_seed0.zip --out logs/toy_uncertainty

Writes ``toy_uncertainty.json`` with every program's uncertainty and error.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_demer.evaluation.metrics import spearman
from sb3_demer.evaluation.toy import rollout_learned_world
from sb3_demer.worlds import toy

#: constant programs of the grid
PROGRAMS = tuple(round(c, 2) for c in np.linspace(0.0, 1.0, 11))


def _program(name: str, n: int, horizon: int, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    if name == "uniform":
        draws = np.random.default_rng(seed).uniform(0.0, 1.0, size=(horizon, n, 1)).astype(np.float32)
        step = iter(range(horizon))
        return lambda o: draws[next(step)]
    value = float(name)
    return lambda o: np.full((o.shape[0], 1), value, np.float32)


def rank_scores(scores: dict[str, tuple[Any, Callable[[np.ndarray, np.ndarray], np.ndarray]]], init: np.ndarray,
                horizon: int = toy.HORIZON, seed: int = 0) -> dict[str, Any]:
    """Per score ``{label: (world, score)}``: each program's mean uncertainty along the world's rollout, the world's
    true rollout error, and their Spearman correlation over the programs."""
    names = [f"{c:g}" for c in PROGRAMS] + ["uniform"]
    out: dict[str, Any] = {}
    for label, (world, score) in scores.items():
        u, err = [], []
        for name in names:
            true_v = toy.rollout_true_world(init, _program(name, len(init), horizon, seed), horizon=horizon)["v"]
            platform = _program(name, len(init), horizon, seed)
            seen: list[float] = []

            def scored(o: np.ndarray, platform: Callable = platform, seen: list = seen, score: Callable = score) -> np.ndarray:
                a = np.clip(np.asarray(platform(o), np.float32), 0.0, 1.0)
                seen.append(float(np.mean(score(o, a))))
                return a

            learned_v = rollout_learned_world(world, init, scored, horizon=horizon)
            u.append(float(np.mean(seen)))
            err.append(float(np.mean(np.abs(true_v[:, 1:] - learned_v[:, 1:]))))
        out[label] = {"programs": names, "uncertainty": u, "rollout_v_error": err,
                      "spearman": spearman(np.array(u), np.array(err))}
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import torch as th

    from sb3_demer import DEMER
    from sb3_demer.ensemble import Ensemble
    from sb3_demer.experiments.toy import _toy_data, make_config
    from sb3_demer.uncertainty import EnsembleDisagreement, PlatformSupport

    p = argparse.ArgumentParser(description="Spearman between uncertainty scores and a toy world's rollout errors")
    p.add_argument("demer", help="a saved DEMER toy model (e.g. logs/<run>/models/demer_seed0.zip)")
    p.add_argument("--members", type=int, default=4, help="SUP ensemble members (4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join("logs", "toy_uncertainty"))
    args = p.parse_args(argv)
    th.set_num_threads(1)
    cfg = make_config("default")
    train, test, _ = _toy_data(cfg)
    demer = DEMER.load(args.demer, transition=toy.toy_transition)
    ens = Ensemble("SUP", train, toy.toy_transition, n_members=args.members, seed=args.seed)
    ens.learn(cfg.sup_epochs * train.n_steps)
    scores = {"SUP ensemble": (ens, EnsembleDisagreement(ens, toy.toy_transition)),
              "DEMER discriminator": (demer, demer.discriminator_score()),
              "DEMER support": (demer, PlatformSupport(demer.world))}
    result = rank_scores(scores, test.obs[:, 0], seed=args.seed)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "toy_uncertainty.json"), "w") as f:
        json.dump({"demer": args.demer, "members": args.members, "seed": args.seed, "scores": result}, f, indent=2)
    for label, r in result.items():
        print(f"{label:22s} Spearman(uncertainty, rollout error) over {len(r['programs'])} programs: "
              f"{r['spearman']:+.3f}")
    return result


if __name__ == "__main__":
    main()
