"""How much of a rebuilt world's policy value is the world and how much the policy search's seed:
``python -m benchmarks.policy_seeds RUN_DIR [RUN_DIR ...] [--seeds 10 11 12] [--timesteps N] [--certify]``.

A recommender run (``python train.py recommender``) trains one PPO policy in each rebuilt world, with the run's seed,
and one PPO run is a noisy measure of a world: the same world trains policies whose true returns differ by more than
a click per session from one seed to the next.  This trains a policy with each further seed in each saved world of
each run (the run's algorithm, budget and vectorised envs; no warm start unless the run had one), evaluates it in the
true world on the run's fresh users and in its own world, and reports, per world, every seed's true return and
promise, and the mean share of the oracle's gain over the logged policy over the run's own policy and these.

With ``--certify`` each new policy is certified as the run certified its own (all the run's worlds, its held-out
logs), and the report names what a user would deploy: the candidate with the highest certified value among those
the certificate deploys, or the logged policy (no truth used), beside its true return.

Prints a markdown table and writes ``policy_seeds.json`` beside this file (``--out`` to change).  One PPO run takes
about 30 seconds on two cores; nothing else should train meanwhile.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np

from benchmarks.certificates import run_config

HERE = os.path.dirname(os.path.abspath(__file__))


def seeds_in_run(run_dir: str, seeds: list[int], timesteps: int | None = None, worlds: list[str] | None = None,
                 certify: bool = False) -> dict[str, Any]:
    """The run's worlds' policies for each of ``seeds``: ``{world: {"runs": [{seed, true, promise}], ...}}``, the
    run's own policy first, with the logged and oracle returns the run measured.  With ``certify`` every new policy
    is also certified as the run certified its own (every world of the run, the held-out logs; ``deploy``,
    ``certified``, ``false_accept``), and ``chosen`` is what a user would deploy: the candidate with the highest
    certified value among those deployed (no truth used), or the logged policy."""
    from sb3_demer.evaluation.metrics import episode_outcomes
    from sb3_demer.experiments import recommender as E
    from sb3_demer.experiments.settings import method_class
    from sb3_demer.platform import train_platform_policy
    from sb3_demer.worlds import recommender as R

    with open(os.path.join(run_dir, "metrics.json")) as f:
        metrics = json.load(f)
    if "confounding" not in metrics["config"]:
        raise ValueError(f"run_dir: expected a recommender run (python train.py recommender), found {run_dir!r}")
    cfg = run_config(E.RecommenderConfig, metrics["config"])
    ev = metrics["evaluation"]
    logged, oracle = ev["true"][E.LOGGED]["mean"], ev["true"][E.ORACLE]["mean"]
    train = E.read_logs(os.path.join(run_dir, "data", "train.parquet"), cfg)
    transition = E.transition_of(cfg)
    obs, act_a, _ = train.flat()
    names = list(cfg.methods) if worlds is None else worlds
    unknown = [w for w in names if w not in cfg.methods]
    if unknown:
        raise ValueError(f"worlds: expected some of the run's methods {list(cfg.methods)}, found {unknown}")
    out: dict[str, Any] = {"run": run_dir, "confounding": cfg.confounding, "logged": logged, "oracle": oracle,
                           "worlds": {}}
    # the certificate judges in every world of the run, as the run's own did
    models = {n: method_class(n).load(E._path(run_dir, "models", n), transition=transition)
              for n in (cfg.methods if certify else names)}
    cert = None
    if certify:
        from sb3_demer.certificate import against_truth
        from sb3_demer.experiments.settings import certifier

        test = E.read_logs(os.path.join(run_dir, "data", "test.parquet"), cfg)
        cert = certifier(train, test, list(models.values()), R.platform_reward, transition, cfg.seed)
    for name in names:
        model = models[name]
        runs = [{"seed": cfg.seed, "true": ev["true"][name]["mean"], "promise": ev["promised"][name][name]}]
        if cert is not None:
            own = ev["certificates"][name]
            runs[0].update(deploy=own["deploy"], certified=own["certified_value"], false_accept=own["false_accept"])
        truth = E.eval_world(cfg)
        for seed in seeds:
            venv = model.make_vec_env(cfg.policy_n_envs, R.platform_reward, seed=seed)
            policy = train_platform_policy(venv, cfg.policy_algo, timesteps or cfg.policy_timesteps, seed=seed,
                                           warm_start=(obs, act_a) if cfg.policy_warm_start else None)
            true = float(truth.rollout(E.in_truth(cfg, policy), "test", seed)["returns"].mean())
            promise = float(episode_outcomes(model, policy, R.platform_reward, train.obs[:, 0], train.lengths,
                                             transition, seed=seed)["returns"].mean())
            runs.append({"seed": seed, "true": true, "promise": promise})
            if cert is not None:
                c = against_truth(cert, {name: policy}, {name: true}, logged)[name]
                runs[-1].update(deploy=c["deploy"], certified=c["certified_value"], false_accept=c["false_accept"])
            print(f"{run_dir} {name} seed {seed}: true {true:.2f}, promised {promise:.2f}", flush=True)
        shares = [(r["true"] - logged) / (oracle - logged) for r in runs]
        out["worlds"][name] = {"runs": runs, "mean_share": float(np.mean(shares)),
                               "beats_logged": int(sum(r["true"] > logged for r in runs))}
    if cert is not None:
        deployed = [(r["certified"], w, r) for w, v in out["worlds"].items() for r in v["runs"] if r["deploy"]]
        best = max(deployed, key=lambda d: d[0]) if deployed else None
        out["chosen"] = {"world": None, "seed": None, "true": logged, "certified": None} if best is None else \
            {"world": best[1], "seed": best[2]["seed"], "true": best[2]["true"], "certified": best[0]}
        out["chosen"]["share"] = (out["chosen"]["true"] - logged) / (oracle - logged)
    return out


def table(results: list[dict[str, Any]]) -> str:
    """One row per run and world: every seed's true return (promise), the mean share of the oracle's gain."""
    lines = ["| run | world | true clicks per seed (promise) | mean share of the oracle's gain | beat the logged |",
             "|---|---|---|---|---|"]
    for res in results:
        for name, w in res["worlds"].items():
            cells = ", ".join(f"{r['true']:.2f} ({r['promise']:.1f}" + (
                "" if "deploy" not in r else f"; {'deployed' if r['deploy'] else 'kept logged'} "
                f"{r['certified']:.2f}") + ")" for r in w["runs"])
            lines.append(f"| {os.path.basename(res['run'].rstrip('/'))} | {name} | {cells} | "
                         f"{100 * w['mean_share']:.0f}% | {w['beats_logged']} of {len(w['runs'])} |")
    for res in results:
        if "chosen" in res:
            c = res["chosen"]
            what = "the logged policy" if c["world"] is None else f"{c['world']} seed {c['seed']}, certified " \
                f"{c['certified']:.2f}"
            lines.append(f"\n{os.path.basename(res['run'].rstrip('/'))}: deployed by the highest certified value: "
                         f"{what}, true {c['true']:.2f} ({100 * c['share']:.0f}% of the oracle's gain)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="finished recommender runs (logs/recommender__...)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[10, 11], help="PPO seeds beside the run's own")
    parser.add_argument("--worlds", nargs="+", default=None, help="the runs' methods to use (default: all)")
    parser.add_argument("--timesteps", type=int, default=None, help="PPO budget (default: the run's)")
    parser.add_argument("--certify", action="store_true", help="certify every policy as the run did, and report "
                                                                  "the one a user would deploy")
    parser.add_argument("--out", default=os.path.join(HERE, "policy_seeds.json"))
    args = parser.parse_args(argv)
    results = [seeds_in_run(r, args.seeds, args.timesteps, args.worlds, args.certify) for r in args.runs]
    print(table(results))
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
