"""Policy search that stays where the logs speak, certified: ``python -m benchmarks.supported_search RUN_DIR
[RUN_DIR ...] [--world DEMER-exo-switch] [--timesteps N] [--on-confounded check] [--halt-threshold U]
[--support-logs test] [--objective floor] [--act sample]``.

For each finished recommender run (``python train.py recommender``) a platform policy is trained in the run's saved
world (PPO, the run's budget and seed) where a trajectory ends, with nothing more to earn, at the first step the
certificate would not vouch for (:class:`~sb3_demer.uncertainty.LogSupport` on the training logs, ``halt_threshold
= 1``: an action the logged policy would not take there, or an observation farther from the logs than the logged
steps lie from each other).  The policy then learns what it can earn inside the logs' support, which is what the
certificate credits.  Its true return (fresh users of the true world), its world's promise and its certificate
(from the held-out logs; ``on_confounded="counterfactual"``, or ``"check"`` with ``--on-confounded check``, for a
world whose hidden state is not a Gaussian kept for the episode) are reported beside the run's unrestricted policy.
The search may keep farther from the support's edge (``--halt-threshold`` below 1), stay in the support the
certificate credits, built from the held-out logs (``--support-logs test``), or, instead of halting, earn the
certificate's floor at a step outside and go on (``--objective floor``: the certificate's pessimistic return).
PPO trains a policy by sampling its Gaussian and a :class:`~sb3_demer.platform.PlatformPolicy` acts by its mean;
``--act sample`` deploys the supported policy as it was trained, a draw of its distribution at every step, and that
is what its truth, its promise and its certificate measure.
Prints a markdown table and writes ``supported_search.json`` beside this file (``--out`` to change).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
from typing import Any

import numpy as np

from benchmarks.certificates import load_recommender_world

HERE = os.path.dirname(os.path.abspath(__file__))


def search_run(run_dir: str, world: str, timesteps: int | None, on_confounded: str = "counterfactual",
               halt_threshold: float = 1.0, support_logs: str = "train", objective: str = "halt",
               act: str = "mean") -> dict[str, Any]:
    """One run: the supported policy's and the run's own policy's true return, promise and certificate."""
    import torch as th

    from sb3_demer.certificate import Certifier, against_truth
    from sb3_demer.confounding import confounding_test
    from sb3_demer.data import concat
    from sb3_demer.evaluation.metrics import episode_outcomes
    from sb3_demer.experiments import recommender as E
    from sb3_demer.platform import PlatformPolicy, train_platform_policy
    from sb3_demer.uncertainty import LogSupport
    from sb3_demer.worlds import recommender as R

    th.set_num_threads(1)
    run = load_recommender_world(run_dir, world)
    cfg, train, test, transition, model = (run[k] for k in ("cfg", "train", "test", "transition", "model"))
    certifier = Certifier(test, [model], R.platform_reward, transition, seed=cfg.seed,
                          confounding=confounding_test(concat(train, test), seed=cfg.seed),
                          on_confounded=on_confounded)
    # the training logs' support, or the one the certificate credits (built from the held-out logs)
    support = LogSupport(train, seed=cfg.seed) if support_logs == "train" else certifier.support
    if objective == "halt":  # a trajectory ends at its first step outside
        venv = model.make_vec_env(cfg.policy_n_envs, R.platform_reward, seed=cfg.seed, penalty=support,
                                  penalty_coef=0.0, halt_threshold=halt_threshold)
    else:  # what the certificate credits: a step outside earns the floor, and the trajectory goes on
        def floored(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
            return np.where(support.outside(obs, act_a), certifier.floor, R.platform_reward(obs, act_a, act_b))

        venv = model.make_vec_env(cfg.policy_n_envs, floored, seed=cfg.seed)
    supported = train_platform_policy(venv, cfg.policy_algo, timesteps or cfg.policy_timesteps, seed=cfg.seed)
    if act == "sample":  # deployed as trained: a draw of its distribution at every step
        supported = functools.partial(supported, deterministic=False)
        th.manual_seed(cfg.seed)
    policies = {"supported": supported, "unrestricted": PlatformPolicy.load(E._path(run_dir, "policies", world))}
    truth = E.eval_world(cfg)
    true = {name: float(truth.rollout(E.in_truth(cfg, p), "test", cfg.seed)["returns"].mean())
            for name, p in policies.items()}
    logged = float(truth.rollout(None, "test", cfg.seed)["returns"].mean())
    promised = {name: float(episode_outcomes(model, p, R.platform_reward, train.obs[:, 0], train.lengths, transition,
                                             seed=cfg.seed)["returns"].mean()) for name, p in policies.items()}
    certs = against_truth(certifier, policies, true, logged)
    oracle = run["metrics"]["evaluation"]["true"][E.ORACLE]["mean"]
    return {"run": run_dir, "world": world, "halt_threshold": halt_threshold,
            "support_logs": support_logs, "objective": objective, "act": act, "logged": logged, "oracle": oracle,
            "checks": certifier.checks, "policies": {
                name: {"true": true[name], "promised": promised[name],
                       "oracle_share": (true[name] - logged) / (oracle - logged),
                       "deploy": certs[name]["deploy"], "certified_value": certs[name]["certified_value"],
                       "false_accept": certs[name]["false_accept"], "reason": certs[name]["reason"]}
                for name in policies}}


#: how a row's policy acts, per ``act`` (the supported policy's; the run's own acts by its mean action)
ACTS = {"mean": "its mean action", "sample": "a draw of its distribution"}


def table(results: list[dict[str, Any]]) -> str:
    """One row per run and policy."""
    lines = ["| run | policy | acts by | true (promise) | share of the oracle's gain | verdict (certified) |",
             "|---|---|---|---|---|---|"]
    for r in results:
        for name, p in r["policies"].items():
            value = "" if p["certified_value"] is None else f" ({p['certified_value']:.2f})"
            acts = ACTS[r.get("act", "mean") if name == "supported" else "mean"]
            lines.append(f"| {os.path.basename(r['run'].rstrip('/'))} | {name} | {acts} | "
                         f"{p['true']:.2f} ({p['promised']:.2f}) | {100 * p['oracle_share']:.0f}% | "
                         f"{'deploy' if p['deploy'] else 'keep logged'}{value} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="finished recommender runs")
    parser.add_argument("--world", default="DEMER-exo-switch", help="the runs' world (default: DEMER-exo-switch)")
    parser.add_argument("--timesteps", type=int, default=None, help="PPO's budget (default: the run's)")
    parser.add_argument("--on-confounded", default="counterfactual", choices=("check", "counterfactual"),
                        help="how a world may judge on confounded logs (Certifier's on_confounded; default: "
                             "counterfactual, which needs a Gaussian hidden state kept for the episode)")
    parser.add_argument("--halt-threshold", type=float, default=1.0,
                        help="end a simulated trajectory where LogSupport's u exceeds this (default 1: its edge; "
                             "below 1 the search keeps away from the edge)")
    parser.add_argument("--support-logs", default="train", choices=("train", "test"),
                        help="the logs whose support the search stays in (default: train; test: the held-out logs "
                             "the certificate's own support is built from)")
    parser.add_argument("--objective", default="halt", choices=("halt", "floor"),
                        help="halt: a trajectory ends at its first step outside the support (default); floor: "
                             "such a step earns the certificate's floor and the trajectory goes on, so the search "
                             "maximises the certificate's pessimistic return")
    parser.add_argument("--act", default="mean", choices=("mean", "sample"),
                        help="how the supported policy acts once trained: its mean action (default) or a draw of "
                             "its distribution, as PPO trained it; its truth, promise and certificate measure that")
    parser.add_argument("--out", default=os.path.join(HERE, "supported_search.json"))
    args = parser.parse_args(argv)
    results = [search_run(r, args.world, args.timesteps, args.on_confounded, args.halt_threshold,
                          args.support_logs, args.objective, args.act) for r in args.runs]
    print(table(results))
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2, default=float)


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
