"""Where a rebuilt recommender's promises go wrong: ``python -m benchmarks.session_curves RUN_DIR [RUN_DIR ...]
[--users 2000] [--figure docs/figures/session_curves.png]``.

A world's promise for a policy is a whole session's clicks; this splits it by step.  For each rebuilt world of each
recommender run (``python train.py recommender``) and in the true world, the mean clicks at every step of a session
under three fixed policies that need no training: uniformly random scores (what the logged policy does when it
explores), the observation-only heuristic (focus on the topic clicked most recently), and one slate focused on topic
0 at every step (which matches a fifth of the users).  A world that is right where the logs are gets the random
policy right; the other two ask what the logs hardly show, slates focused again and again, whose users in truth tire
of them (the users' boredom).

Prints one line per world and policy (clicks at a few steps and per session, beside the truth) and writes
``session_curves.json`` beside this file (``--out``), and with ``--figure`` a figure of the curves.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np

from benchmarks.certificates import run_config

HERE = os.path.dirname(os.path.abspath(__file__))
SHOWN = (0, 1, 2, 5, 10, 20, 29)


def fixed_policies(seed: int = 0) -> dict[str, Any]:
    """The three fixed policies ``obs (n, K+1) -> scores (n, K)``: random, heuristic, focus on topic 0."""
    from sb3_demer.worlds import recommender as R

    refs = R.reference_policies(seed)
    return {"random": refs["random"], "heuristic": refs["heuristic"],
            "focus topic 0": lambda obs: np.tile(R.focused(np.zeros(1, np.int64)), (len(obs), 1))}


def world_curve(model: Any, policy: Any, n: int, horizon: int, seed: int = 0) -> np.ndarray:
    """Mean clicks per step ``(horizon,)`` of ``n`` sessions under ``policy`` in a rebuilt world (fresh users from its
    start states, one batched step for all of them)."""
    from sb3_demer.worlds import recommender as R

    venv = model.make_vec_env(n, R.platform_reward, seed=seed)
    obs, per_step = venv.reset(), []
    for _ in range(horizon):
        obs, rewards, _, _ = venv.step(np.clip(np.asarray(policy(obs), np.float32), -1.0, 1.0))
        per_step.append(float(rewards.mean()))
    return np.asarray(per_step)


def curves_of_run(run_dir: str, n: int, seed: int = 0) -> dict[str, Any]:
    """``{"truth": {policy: curve}, "worlds": {world: {policy: curve}}}`` for one recommender run."""
    from sb3_demer.experiments import recommender as E
    from sb3_demer.experiments.settings import method_class
    from sb3_demer.worlds import recommender as R

    with open(os.path.join(run_dir, "metrics.json")) as f:
        raw = json.load(f)["config"]
    if "confounding" not in raw:
        raise ValueError(f"run_dir: expected a recommender run (python train.py recommender), found {run_dir!r}")
    cfg = run_config(E.RecommenderConfig, raw)
    transition = E.transition_of(cfg)
    truth = E.eval_world(cfg)
    policies = fixed_policies(seed)
    out: dict[str, Any] = {"run": run_dir, "truth": {}, "worlds": {}}
    for name, policy in policies.items():
        clicks = truth.rollout(E.in_truth(cfg, policy), "test", seed, n=n)["act_b"]
        out["truth"][name] = clicks.sum(axis=2).mean(axis=0).tolist()
    for method in cfg.methods:
        model = method_class(method).load(E._path(run_dir, "models", method), transition=transition)
        out["worlds"][method] = {name: world_curve(model, policy, n, cfg.horizon, seed).tolist()
                                 for name, policy in policies.items()}
    return out


def lines(result: dict[str, Any]) -> list[str]:
    """One line per world and policy: clicks at the steps :data:`SHOWN` and per session, the truth's beside."""
    out = []
    for method, by_policy in result["worlds"].items():
        for name, curve in by_policy.items():
            true = np.asarray(result["truth"][name])
            at = lambda c: " ".join(f"{c[t]:.2f}" for t in SHOWN if t < len(c))  # noqa: E731
            out.append(f"{os.path.basename(result['run'].rstrip('/'))} {method:>18} {name:>13}: world {at(curve)} "
                       f"({sum(curve):.2f} a session), truth {at(true)} ({true.sum():.2f})")
    return out


def save_figure(results: list[dict[str, Any]], path: str) -> None:
    """One panel per fixed policy: the truth and every world's clicks per step."""
    from sb3_demer.evaluation.driver_plots import _plt

    plt = _plt()
    names = list(results[0]["truth"])
    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3.4), constrained_layout=True, sharey=True)
    for ax, name in zip(axes, names, strict=True):
        ax.plot(results[0]["truth"][name], "k-", lw=2.5, label="true world")
        for res in results:
            run = os.path.basename(res["run"].rstrip("/")).split("__")[-1]
            for method, by_policy in res["worlds"].items():
                ax.plot(by_policy[name], "--", lw=1.2, label=f"{method} ({run})")
        ax.set_title(name)
        ax.set_xlabel("step of the session")
    axes[0].set_ylabel("clicks per slate")
    axes[-1].legend(fontsize=7)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="finished recommender runs (logs/recommender__...)")
    parser.add_argument("--users", type=int, default=2000, help="sessions per policy and world")
    parser.add_argument("--out", default=os.path.join(HERE, "session_curves.json"))
    parser.add_argument("--figure", default=None, help="where to save the figure (default: none)")
    args = parser.parse_args(argv)
    results = [curves_of_run(r, args.users) for r in args.runs]
    for res in results:
        print("\n".join(lines(res)))
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)
    if args.figure:
        save_figure(results, args.figure)


if __name__ == "__main__":
    main()
