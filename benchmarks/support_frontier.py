"""What a certificate that holds only where the logs speak could deploy, and what the worlds say of it: ``python -m
benchmarks.support_frontier RUN_DIR [RUN_DIR ...] [--worlds W ...] [--latent-switch auto|RATE] [--on-confounded
check] [--state-columns network]``.

A certificate that floors every step outside the logs' support (:class:`~sb3_demer.certificate.Certifier`, SPIBB's
principle) can at best deploy a policy that stays inside it.  On the confounded recommender the logs hold few runs of
focused slates, so the observation-only heuristic (focus the slate on the topic clicked most recently) spends most of
its steps outside.  This benchmark asks whether the target can be reached inside: it runs a family of
observation-only policies that follow the recent clicks (:class:`ClickFollowing`) in the true world, counts the share
of their steps the certificate would call unsupported (:class:`~sb3_demer.uncertainty.LogSupport` on the run's
training logs, on their true trajectories), and asks each of the run's worlds what the policy earns (its promise from
the training logs' start states) and what it certifies (from the held-out logs; ``on_confounded="counterfactual"``, or
``--on-confounded check``; ``--state-columns``, the certificate's ``state_columns``).

The family: ``focus`` (at every step, the heuristic; at half the steps, drawn at random, ``focus 0.5``), and ``tilt
[-1, x]``: the clicked topic's score at ``+1`` and every other score uniform in ``[-1, x]`` (a slate mostly of that
topic, whose other scores look like the exploring logged policy's), random scores before the first click.  Prints a
markdown table and writes ``support_frontier.json`` beside this file (``--out`` to change).

``--latent-switch`` asks the saved worlds again with their kept hidden state allowed to switch
(``WorldConfig.latent_switch``; ``auto``: the rate estimated from the run's training logs,
:func:`~sb3_demer.start_latents.estimate_switch_rate`).  A switching world's networks are fitted with the state kept,
so this is the world that the same run with ``latent_switch`` would have saved.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np

from benchmarks.certificates import load_recommender_world

HERE = os.path.dirname(os.path.abspath(__file__))


class ClickFollowing:
    """Observation-only scores ``obs -> act_a``: with probability ``share`` per step (once anything was clicked), the
    topic clicked most recently scores ``+1`` and every other topic uniformly in ``[low, high]``; otherwise every
    score is uniform in ``[-1, 1]``.  Reads the first ``K`` observation columns (the recent clicks)."""

    def __init__(self, share: float = 1.0, low: float = -1.0, high: float = -1.0, n_topics: int = 5,
                 seed: int = 0) -> None:
        if not 0.0 <= share <= 1.0 or not -1.0 <= low <= high <= 1.0:
            raise ValueError(f"share, low, high: expected 0 <= share <= 1 and -1 <= low <= high <= 1, found {share}, "
                             f"{low}, {high}")
        self.share, self.low, self.high, self.k = share, low, high, n_topics
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        recent = np.asarray(obs, np.float64)[:, : self.k]
        n = recent.shape[0]
        explore = self.rng.uniform(-1.0, 1.0, (n, self.k))
        aimed = self.rng.uniform(self.low, self.high, (n, self.k))
        aimed[np.arange(n), recent.argmax(axis=1)] = 1.0
        follow = (self.rng.random(n) < self.share) & (recent.max(axis=1) > 0)
        return np.where(follow[:, None], aimed, explore).astype(np.float32)


#: the family, by name: ``ClickFollowing``'s ``(share, low, high)``
FAMILY = {"focus (heuristic)": (1.0, -1.0, -1.0), "focus 0.5": (0.5, -1.0, -1.0), "tilt [-1, -0.5]": (1.0, -1.0, -0.5),
          "tilt [-1, 0]": (1.0, -1.0, 0.0), "tilt [-1, 0.25]": (1.0, -1.0, 0.25), "random": (0.0, -1.0, 1.0)}


def with_switch(model: Any, train: Any, switch: str | float, seed: int) -> float:
    """Let ``model``'s kept hidden state switch at ``switch`` per step (``"auto"``: estimated from ``train``); returns
    the rate.  Raises the config's own ``ValueError`` where the world keeps no state that may switch."""
    import dataclasses

    from sb3_demer.start_latents import estimate_switch_rate

    inner = model.world
    rate = estimate_switch_rate(inner, train, seed=seed)[0] if switch == "auto" else float(switch)
    inner.config = dataclasses.replace(inner.config, latent_switch=rate)
    return rate


def frontier_run(run_dir: str, worlds: list[str] | None, switch: str | float | None = None,
                 on_confounded: str = "counterfactual", state_columns: str = "all") -> dict[str, Any]:
    """One run: every policy of the family in truth (its return, its share of unsupported steps) and in each world
    (with ``switch``, its kept state switching: :func:`with_switch`), certified with ``on_confounded`` and
    ``state_columns`` (:class:`~sb3_demer.certificate.Certifier`'s)."""
    import torch as th

    from sb3_demer.certificate import Certifier, against_truth
    from sb3_demer.confounding import confounding_test
    from sb3_demer.data import TrajectoryDataset, concat
    from sb3_demer.evaluation.metrics import episode_outcomes
    from sb3_demer.experiments import recommender as E
    from sb3_demer.uncertainty import LogSupport
    from sb3_demer.worlds import recommender as R

    th.set_num_threads(1)
    names = worlds or _methods(run_dir)
    first = load_recommender_world(run_dir, names[0])
    cfg, train, test, transition = (first[k] for k in ("cfg", "train", "test", "transition"))
    support, truth, trace = LogSupport(train, seed=cfg.seed), E.eval_world(cfg), E.action_trace(cfg)
    true, outside = {}, {}
    for name, args in FAMILY.items():
        run = truth.rollout(ClickFollowing(*args, seed=cfg.seed), "test", cfg.seed)
        data = TrajectoryDataset.from_arrays(run["obs"], run["act_a"], run["act_b"])
        obs, act_a, _ = (data if trace is None else trace.dataset(data)).flat()
        true[name] = float(run["returns"].mean())
        outside[name] = float(support.outside(obs, act_a).mean())
    logged = float(truth.rollout(None, "test", cfg.seed)["returns"].mean())
    oracle = first["metrics"]["evaluation"]["true"][E.ORACLE]["mean"]
    confounding = confounding_test(concat(train, test), seed=cfg.seed)
    out: dict[str, Any] = {"run": run_dir, "logged": logged, "oracle": oracle, "on_confounded": on_confounded,
                           "state_columns": state_columns, "policies": {
        name: {"true": true[name], "oracle_share": (true[name] - logged) / (oracle - logged),
               "unsupported": outside[name], "worlds": {}} for name in FAMILY}, "checks": {}}
    for world in names:
        model = first["model"] if world == names[0] else load_recommender_world(run_dir, world)["model"]
        rate = None if switch is None else with_switch(model, train, switch, cfg.seed)
        policies = {name: ClickFollowing(*args, seed=cfg.seed) for name, args in FAMILY.items()}
        certifier = Certifier(test, [model], R.platform_reward, transition, seed=cfg.seed, confounding=confounding,
                              on_confounded=on_confounded, state_columns=state_columns)
        out["checks"][world] = {**{k: certifier.checks[0].get(k) for k in ("passed", "reason", "parts")},
                                "latent_switch": rate}
        certs = against_truth(certifier, policies, true, logged)
        for name in FAMILY:
            promised = episode_outcomes(model, ClickFollowing(*FAMILY[name], seed=cfg.seed), R.platform_reward,
                                        train.obs[:, 0], train.lengths, transition, seed=cfg.seed)["returns"].mean()
            out["policies"][name]["worlds"][world] = {"promised": float(promised),
                                                      "certified_value": certs[name]["certified_value"],
                                                      "deploy": certs[name]["deploy"],
                                                      "false_accept": certs[name]["false_accept"]}
    return out


def _methods(run_dir: str) -> list[str]:
    with open(os.path.join(run_dir, "metrics.json")) as f:
        return list(json.load(f)["config"]["methods"])


#: the check a world passes to judge, per ``on_confounded``
CHECKS = {"counterfactual": "counterfactual check", "check": "check of its account of the logged process"}


def table(results: list[dict[str, Any]]) -> str:
    """One row per run and policy; per world its promise and its certified value (``-``: its check fails)."""
    lines = []
    for r in results:
        worlds = list(r["checks"])
        passed = ", ".join(f"{w} {'passes' if c['passed'] else 'fails'}" for w, c in r["checks"].items())
        lines += [f"**{os.path.basename(r['run'].rstrip('/'))}** (logged {r['logged']:.2f}, oracle {r['oracle']:.2f}; "
                  f"{CHECKS[r.get('on_confounded', 'counterfactual')]}: {passed}; the state test reads "
                  f"{r.get('state_columns', 'all')} columns)", "",
                  "| policy | true | share of the oracle's gain | unsupported steps | "
                  + " | ".join(f"{w}: promise, certified" for w in worlds) + " |",
                  "|---|---|---|---|" + "---|" * len(worlds)]
        for name, p in r["policies"].items():
            cells = []
            for w in worlds:
                c = p["worlds"][w]
                cert = "-" if c["certified_value"] is None else f"{c['certified_value']:.2f}"
                cells.append(f"{c['promised']:.2f}, {cert}{' (deploy)' if c['deploy'] else ''}")
            lines.append(f"| {name} | {p['true']:.2f} | {100 * p['oracle_share']:.0f}% | "
                         f"{100 * p['unsupported']:.1f}% | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from sb3_demer.certificate import STATE_COLUMNS

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="finished recommender runs")
    parser.add_argument("--worlds", nargs="+", default=None, help="the runs' worlds to ask (default: all)")
    parser.add_argument("--latent-switch", default=None,
                        help="let the worlds' kept hidden state switch at this rate per step ('auto': estimated from "
                             "the training logs)")
    parser.add_argument("--on-confounded", default="counterfactual", choices=("counterfactual", "check"),
                        dest="on_confounded", help="how a world may judge on confounded logs (Certifier's "
                                                   "on_confounded)")
    parser.add_argument("--state-columns", default="all", choices=STATE_COLUMNS, dest="state_columns",
                        help="which observation columns the certificate's state test reads (Certifier's "
                             "state_columns)")
    parser.add_argument("--out", default=os.path.join(HERE, "support_frontier.json"))
    args = parser.parse_args(argv)
    switch = args.latent_switch if args.latent_switch in (None, "auto") else float(args.latent_switch)
    results = [frontier_run(r, args.worlds, switch, args.on_confounded, args.state_columns) for r in args.runs]
    print(table(results))
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2, default=float)


if __name__ == "__main__":
    main()
