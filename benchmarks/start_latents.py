"""Where a rebuilt world's simulated users come from, the prior or the logged users' posterior, measured on saved
recommender worlds: ``python -m benchmarks.start_latents RUN_DIR [RUN_DIR ...] [--world DEMER-exo] [--seeds 10 11
12] [--timesteps N]``.

Each run's world (``--world``, an episode-latent world of the run) is asked the same questions twice: as it was
trained (a new episode's kept hidden state drawn from ``pi_h``, the prior) and with
:func:`~sb3_demer.start_latents.posterior_start_noise` fitted on the run's training logs
(``start_latents="posterior"``: every simulated episode starts from a logged user's posterior draw).  The networks are
the same; only where the users come from differs.  Per variant:

* the logs its own model of the logged policy writes from the held-out logs' start states: their mean, median and
  99th-percentile return, and the share of sessions above the logs' largest return (against the held-out logs);
* the certificate's check of the world (:func:`~sb3_demer.certificate.logged_process_check`);
* what it promises the references (random slates, the heuristic), beside their truth;
* PPO policies trained in it with each seed (the run's algorithm and budget): true return, promise, and the
  certificate's verdict from the held-out logs and this world (``on_confounded="check"``).

Prints a markdown table and writes ``start_latents.json`` beside this file (``--out`` to change).  A run takes
about a minute per PPO policy on two cores; nothing else should train meanwhile.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np

from benchmarks.certificates import load_recommender_world

HERE = os.path.dirname(os.path.abspath(__file__))
VARIANTS = ("prior", "posterior")


def compare_run(run_dir: str, world: str, seeds: list[int], timesteps: int | None = None) -> dict[str, Any]:
    """Both variants of one run's world: ``{"run", "world", "logged", "oracle", "logs", "variants": {variant: ...}}``
    (see the module docstring)."""
    from sb3_demer.certificate import against_truth, logged_rewards
    from sb3_demer.episodes import simulate_logged
    from sb3_demer.experiments import recommender as E
    from sb3_demer.experiments.settings import certifier
    from sb3_demer.platform import train_platform_policy
    from sb3_demer.start_latents import posterior_start_noise
    from sb3_demer.worlds import recommender as R

    run = load_recommender_world(run_dir, world)
    cfg, train, test, transition, model = (run[k] for k in ("cfg", "train", "test", "transition", "model"))
    ev = run["metrics"]["evaluation"]
    logged, oracle = ev["true"][E.LOGGED]["mean"], ev["true"][E.ORACLE]["mean"]
    truth = E.eval_world(cfg)
    logs = logged_rewards(test, R.platform_reward).sum(1)
    posterior = posterior_start_noise(model.world, train, seed=cfg.seed)
    refs = R.reference_policies(cfg.seed)
    out: dict[str, Any] = {"run": run_dir, "world": world, "logged": logged, "oracle": oracle,
                           "logs": _returns(logs, logs.max()), "references": {p: ev["true"][p]["mean"] for p in refs},
                           "variants": {}}
    for variant in VARIANTS:
        model.world.start_noise = posterior if variant == "posterior" else None
        sim = logged_rewards(simulate_logged(model.world, test, transition, seed=cfg.seed), R.platform_reward).sum(1)
        cert = certifier(train, test, [model], R.platform_reward, transition, cfg.seed)
        row: dict[str, Any] = {"logged_model": _returns(sim, logs.max()),
                               "check": cert.checks[0] if cert.checks else None,
                               "promised": {p: _promise(model, pol, train, transition, cfg.seed)
                                            for p, pol in refs.items()},
                               "policies": []}
        for seed in seeds:
            venv = model.make_vec_env(cfg.policy_n_envs, R.platform_reward, seed=seed)
            policy = train_platform_policy(venv, cfg.policy_algo, timesteps or cfg.policy_timesteps, seed=seed)
            true = float(truth.rollout(E.in_truth(cfg, policy), "test", seed)["returns"].mean())
            verdict = against_truth(cert, {"policy": policy}, {"policy": true}, logged)["policy"]
            row["policies"].append({"seed": seed, "true": true,
                                    "promise": _promise(model, policy, train, transition, seed),
                                    "share": (true - logged) / (oracle - logged), "deploy": verdict["deploy"],
                                    "certified": verdict["certified_value"], "false_accept": verdict["false_accept"]})
            print(f"{run_dir} {world} ({variant}) seed {seed}: true {true:.2f}, promised "
                  f"{row['policies'][-1]['promise']:.2f}", flush=True)
        out["variants"][variant] = row
    return out


def _returns(x: np.ndarray, most: float) -> dict[str, float]:
    """Sessions' returns summarised: mean, median, 99th percentile, share above ``most`` (the logs' largest)."""
    return {"mean": float(x.mean()), "median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
            "above_logs": float((x > most).mean())}


def _promise(model: Any, policy: Any, train: Any, transition: Any, seed: int) -> float:
    """The world's mean return of ``policy`` from the training logs' start states."""
    from sb3_demer.evaluation.metrics import episode_outcomes
    from sb3_demer.worlds import recommender as R

    return float(episode_outcomes(model, policy, R.platform_reward, train.obs[:, 0], train.lengths, transition,
                          seed=seed)["returns"].mean())


def _check_cell(c: dict[str, Any] | None) -> str:
    """A world's check in a table cell (``None``: the logs are not confounded, nothing to check)."""
    if c is None:
        return "—"
    if c.get("value") is None:
        return c["reason"]
    return f"z {c['z']:.1f} ({c['z_needed']:.1f}); earns {c['value']['mean']:.2f}: " \
        f"{'passes' if c['passed'] else 'fails'}"


def table(results: list[dict[str, Any]]) -> str:
    """One row per run and variant."""
    lines = ["| run | users from | logged-policy model: mean / median / p99, above the logs' most | check | "
             "random, heuristic promised (truth) | PPO policies: true (promise), verdict | mean share of the "
             "oracle's gain |", "|---|---|---|---|---|---|---|"]
    for res in results:
        refs = res["references"]
        for variant, v in res["variants"].items():
            m, check = v["logged_model"], _check_cell(v["check"])
            promised = ", ".join(f"{v['promised'][p]:.2f} ({refs[p]:.2f})" for p in refs)
            pols = ", ".join(f"{p['true']:.2f} ({p['promise']:.2f}) {'deploy' if p['deploy'] else 'keep'}"
                             for p in v["policies"])
            share = f"{100 * np.mean([p['share'] for p in v['policies']]):.0f}%" if v["policies"] else "—"
            lines.append(f"| {os.path.basename(res['run'].rstrip('/'))} | {variant} | {m['mean']:.2f} / "
                         f"{m['median']:.1f} / {m['p99']:.1f}, {100 * m['above_logs']:.1f}% | {check} | {promised} | "
                         f"{pols} | {share} |")
    for res in results:
        lg = res["logs"]
        lines.append(f"\n{os.path.basename(res['run'].rstrip('/'))}: held-out logs {lg['mean']:.2f} / "
                     f"{lg['median']:.1f} / {lg['p99']:.1f}; logged policy {res['logged']:.2f}, oracle "
                     f"{res['oracle']:.2f} in truth")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="finished recommender runs with an episode-latent world")
    parser.add_argument("--world", default="DEMER-exo", help="the runs' world to compare (default: DEMER-exo)")
    parser.add_argument("--seeds", type=int, nargs="*", default=[10, 11, 12], help="PPO seeds (none: no policies)")
    parser.add_argument("--timesteps", type=int, default=None, help="PPO budget (default: the run's)")
    parser.add_argument("--out", default=os.path.join(HERE, "start_latents.json"))
    args = parser.parse_args(argv)
    results = [compare_run(r, args.world, args.seeds, args.timesteps) for r in args.runs]
    print(table(results))
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
