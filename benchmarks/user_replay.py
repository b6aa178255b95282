"""Where a saved recommender world's replays of its logged users fall short: ``python -m benchmarks.user_replay
RUN_DIR [RUN_DIR ...] [--world DEMER-exo-post] [--particles 128]``.

Each run's world (an episode-latent world) infers every held-out user's hidden state from the whole episode
(:func:`~sb3_demer.start_latents.posterior_paths`), replays the episode's logged actions from it
(:func:`~sb3_demer.start_latents.logged_users`, what ``Certifier(on_confounded="counterfactual")`` checks) and
compares the replays with the logs, split two ways:

* the steps whose action was aimed (:func:`~sb3_demer.aimed.find_aimed_actions`, fitted on the training logs) and
  the others: the clicks per step in the logs and in the replays;
* the sessions whose aimed slates all focus one topic, and those whose aimed slates focus two or more (the logged
  policy followed an interest that moved): the clicks per aimed step and the return.

Prints a markdown table and writes ``user_replay.json`` beside this file (``--out`` to change).  A run takes about
a minute on two cores; nothing else should train meanwhile.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np

from benchmarks.certificates import load_recommender_world

HERE = os.path.dirname(os.path.abspath(__file__))


def replay_run(run_dir: str, world: str, particles: int) -> dict[str, Any]:
    """One run's world: ``{"run", "world", "steps": {...}, "sessions": {...}}`` (see the module docstring)."""
    from sb3_demer.aimed import find_aimed_actions
    from sb3_demer.certificate import logged_rewards
    from sb3_demer.evaluation.metrics import simulate_open_loop
    from sb3_demer.start_latents import logged_users, posterior_paths
    from sb3_demer.worlds import recommender as R

    run = load_recommender_world(run_dir, world)
    cfg, train, test, transition, model = (run[k] for k in ("cfg", "train", "test", "transition", "model"))
    aimed = find_aimed_actions(train, seed=cfg.seed).aimed(test) & test.mask
    users = posterior_paths(model.world, test, n_particles=particles, seed=cfg.seed)  # and switches, if any
    with logged_users(model.world, users.noise, users.switches, users.states):
        replay = simulate_open_loop(model, test, transition, seed=cfg.seed)
    logs, sim = logged_rewards(test, R.platform_reward), logged_rewards(replay, R.platform_reward)
    topic = test.act_a.argmax(-1)
    topics = np.array([len(np.unique(topic[i][aimed[i]])) for i in range(test.n_episodes)])
    steps = {name: {"share": float(where.sum() / test.mask.sum()), "logs": float(logs[where].mean()),
                    "world": float(sim[where].mean())}
             for name, where in (("aimed", aimed), ("unaimed", test.mask & ~aimed))}
    sessions = {}
    for name, keep in (("one aimed topic", topics == 1), ("two or more", topics >= 2)):
        where = aimed & keep[:, None]
        sessions[name] = {"sessions": int(keep.sum()), "aimed_logs": float(logs[where].mean()),
                          "aimed_world": float(sim[where].mean()), "return_logs": float(logs[keep].sum(1).mean()),
                          "return_world": float(sim[keep].sum(1).mean())}
    return {"run": run_dir, "world": world, "particles": particles, "return_logs": float(logs.sum(1).mean()),
            "return_world": float(sim.sum(1).mean()), "steps": steps, "sessions": sessions}


def table(results: list[dict[str, Any]]) -> str:
    """One row per run: clicks per step and return, logs against the replays."""
    lines = ["| run | return, logs / replays | clicks per aimed step | per unaimed step | sessions with one aimed "
             "topic: n, aimed clicks, return | with two or more |", "|---|---|---|---|---|---|"]
    for r in results:
        st, se = r["steps"], r["sessions"]
        cells = [f"{s['sessions']}, {s['aimed_logs']:.3f} / {s['aimed_world']:.3f}, {s['return_logs']:.2f} / "
                 f"{s['return_world']:.2f}" for s in se.values()]
        lines.append(f"| {os.path.basename(r['run'].rstrip('/'))} | {r['return_logs']:.2f} / {r['return_world']:.2f} | "
                     f"{st['aimed']['logs']:.3f} / {st['aimed']['world']:.3f} | {st['unaimed']['logs']:.3f} / "
                     f"{st['unaimed']['world']:.3f} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="finished recommender runs with an episode-latent world")
    parser.add_argument("--world", default="DEMER-exo-post", help="the runs' world (default: DEMER-exo-post)")
    parser.add_argument("--particles", type=int, default=128, help="prior draws weighed per held-out episode")
    parser.add_argument("--out", default=os.path.join(HERE, "user_replay.json"))
    args = parser.parse_args(argv)
    results = [replay_run(r, args.world, args.particles) for r in args.runs]
    print(table(results))
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
