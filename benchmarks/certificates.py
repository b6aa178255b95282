"""The certificate's verdicts on finished experiment runs, under other settings: ``python -m benchmarks.certificates
RUN_DIR [RUN_DIR ...] [--unsupported floor logged_mean] [--support-quantile 0.05] [--on-confounded refuse check
counterfactual] [--state-support confounded never] [--state-region neighbours box] [--state-columns all network]
[--confounding-splits 5]``.

Every policy a run trained (and its references) is certified again from the run's held-out logs and all its rebuilt
worlds (the confounding test on both periods' logs, as the experiments run it), and compared with the true returns the
run measured: false accepts (deployed, yet more than 1% below the logged policy in truth) and refused gains (kept the
logged policy, yet the candidate is more than 1% above it). Recommender, driver and session runs (``python train.py
recommender|driver|sessions``).  Prints a markdown table and writes ``certificates.json`` beside this file (``--out`` to
change).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from typing import Any

HERE = os.path.dirname(os.path.abspath(__file__))


def run_config(cls: type, raw: dict[str, Any]) -> Any:
    """An experiment's config from its ``metrics.json`` (lists back to tuples)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items() if k in names})


def load_recommender_world(run_dir: str, world: str) -> dict[str, Any]:
    """One world of a finished recommender run (``python train.py recommender``): ``{"metrics", "cfg", "train",
    "test", "transition", "model"}`` (the run's ``metrics.json``, its configuration, both periods' logs, the known
    transition and the saved world)."""
    from sb3_demer.experiments import recommender as E
    from sb3_demer.experiments.settings import method_class

    with open(os.path.join(run_dir, "metrics.json")) as f:
        metrics = json.load(f)
    if "confounding" not in metrics["config"]:
        raise ValueError(f"run_dir: expected a recommender run (python train.py recommender), found {run_dir!r}")
    cfg = run_config(E.RecommenderConfig, metrics["config"])
    if world not in cfg.methods:
        raise ValueError(f"world: expected one of the run's methods {list(cfg.methods)}, found {world!r}")
    transition = E.transition_of(cfg)
    return {"metrics": metrics, "cfg": cfg, "transition": transition,
            "train": E.read_logs(os.path.join(run_dir, "data", "train.parquet"), cfg),
            "test": E.read_logs(os.path.join(run_dir, "data", "test.parquet"), cfg),
            "model": method_class(world).load(E._path(run_dir, "models", world), transition=transition)}


def load_run(run_dir: str) -> dict[str, Any]:
    """A finished run's logs (both periods), worlds (one per method, in ``methods``' order), policies, true returns,
    reward, transition and seed."""
    from sb3_demer.experiments.settings import method_class
    from sb3_demer.platform import PlatformPolicy

    with open(os.path.join(run_dir, "metrics.json")) as f:
        metrics = json.load(f)
    raw, ev = metrics["config"], metrics["evaluation"]
    if "confounding" in raw:
        from sb3_demer.experiments import recommender as E
        from sb3_demer.worlds import recommender as R

        cfg = run_config(E.RecommenderConfig, raw)
        transition, reward = E.transition_of(cfg), R.platform_reward
        worlds = [method_class(m).load(E._path(run_dir, "models", m), transition=transition) for m in cfg.methods]
        policies = {p: PlatformPolicy.load(E._path(run_dir, "policies", p)) for p in [*cfg.methods, E.ORACLE]}
        policies.update(R.reference_policies(cfg.seed))
        true = {p: t["mean"] for p, t in ev["true"].items()}
        test, logged = E.read_logs(os.path.join(run_dir, "data", "test.parquet"), cfg), true[E.LOGGED]
        train = E.read_logs(os.path.join(run_dir, "data", "train.parquet"), cfg)
    else:
        driver = "policy_space" in raw
        if driver:
            from sb3_demer.experiments import driver as E
            from sb3_demer.worlds import driver as W

            cfg = run_config(E.DriverConfig, raw)
            transition, reward, base = W.driver_transition, W.platform_reward, E._base_policy(cfg)
            worlds = [method_class(m).load(E._model_path(run_dir, m, "train"), transition=transition)
                      for m in cfg.methods]
        else:
            from sb3_demer.experiments import sessions as E
            from sb3_demer.worlds import sessions as S

            cfg = run_config(E.SessionsConfig, raw)
            transition, reward, base = S.session_transition, S.platform_reward, None
            worlds = [method_class(m).load(E._model_path(run_dir, m), transition=transition) for m in cfg.methods]
        policies = {p: PlatformPolicy.load(E._policy_path(run_dir, p), base_policy=base)
                    for p in [*cfg.methods, E.ORACLE]}
        true, logged = ev["true_returns"], ev["true_returns"][E.LOGGED]
        test = E.read_logs(os.path.join(run_dir, "data", "test.parquet"))
        train = E.read_logs(os.path.join(run_dir, "data", "train.parquet"))
    return {"train": train, "test": test, "worlds": worlds, "policies": policies, "true": true, "logged": logged,
            "reward": reward, "transition": transition, "seed": cfg.seed, "methods": list(cfg.methods)}


def add_confounding_splits(parser: argparse.ArgumentParser) -> None:
    """The ``--confounding-splits`` option (``args.splits``) of the benchmarks that certify finished runs."""
    parser.add_argument("--confounding-splits", type=int, default=1, dest="splits",
                        help="splits of the episodes the confounding test averages its z over, in the logs' test and "
                             "in every world's check (confounding_test's n_splits)")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import torch as th

    from sb3_demer.certificate import ON_CONFOUNDED, STATE_COLUMNS, STATE_SUPPORT, UNSUPPORTED, Certifier, against_truth
    from sb3_demer.confounding import confounding_test, fit_behaviour
    from sb3_demer.data import concat
    from sb3_demer.uncertainty import STATE_REGIONS

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="finished run folders")
    p.add_argument("--unsupported", nargs="+", default=["floor", "logged_mean"], choices=UNSUPPORTED)
    p.add_argument("--support-quantile", type=float, default=0.01, dest="support_quantile")
    p.add_argument("--on-confounded", nargs="+", default=["refuse"], choices=ON_CONFOUNDED, dest="on_confounded",
                   help="what confounded logs allow (Certifier's on_confounded); each one listed is run")
    p.add_argument("--state-support", nargs="+", default=["confounded"], choices=STATE_SUPPORT, dest="state_support",
                   help="where a step whose observation lies outside the logs is unsupported (Certifier's "
                        "state_support); each one listed is run")
    p.add_argument("--state-region", nargs="+", default=["neighbours"], choices=STATE_REGIONS, dest="state_region",
                   help="what lies outside the logs (Certifier's state_region); each one listed is run")
    p.add_argument("--state-columns", nargs="+", default=["all"], choices=STATE_COLUMNS, dest="state_columns",
                   help="which observation columns the state test reads (Certifier's state_columns); each one "
                        "listed is run")
    add_confounding_splits(p)
    p.add_argument("--out", default=os.path.join(HERE, "certificates.json"))
    args = p.parse_args(argv)
    th.set_num_threads(1)
    results: dict[str, Any] = {}
    print("| run | unsupported steps earn | confounded logs | state support | policies deployed | false accepts | "
          "refused gains | deployed (true) |\n|---|---|---|---|---|---|---|---|")
    settings = [(m, o, s, r, c) for m in args.unsupported for o in args.on_confounded for s in args.state_support
                for r in (args.state_region if s != "never" else args.state_region[:1])
                for c in (args.state_columns if s != "never" else args.state_columns[:1])]
    for run_dir in args.runs:
        run = load_run(run_dir)
        behaviour = fit_behaviour(run["test"], run["seed"])
        # on all the logs, as the experiments run it (its power grows with the logs)
        test = confounding_test(concat(run["train"], run["test"]), seed=run["seed"], n_splits=args.splits)
        for mode, on, state, region, columns in settings:
            certifier = Certifier(run["test"], run["worlds"], run["reward"], run["transition"], unsupported=mode,
                                  support_quantile=args.support_quantile, confounding=test, behaviour=behaviour,
                                  seed=run["seed"], on_confounded=on, state_support=state, state_region=region,
                                  state_columns=columns)
            certs = against_truth(certifier, run["policies"], run["true"], run["logged"])
            name = os.path.basename(os.path.normpath(run_dir))
            results[f"{name}/{mode}" + ("" if on == "refuse" else f"/{on}")
                    + ("" if state == "confounded" else f"/states-{state}")
                    + ("" if region == "neighbours" or state == "never" else f"/region-{region}")
                    + ("" if columns == "all" or state == "never" else f"/columns-{columns}")] = certs
            deployed = [f"{p} {c['true_return']:.4g}" for p, c in certs.items() if c["deploy"]]
            where = state if state == "never" else f"{state}, {region}" + ("" if columns == "all" else f", {columns}")
            print(f"| {name} | {mode} | {on} | {where} | {len(deployed)} of {len(certs)} | "
                  f"{sum(c['false_accept'] for c in certs.values())} | {sum(c['refused_gain'] for c in certs.values())} "
                  f"| {', '.join(deployed) or '— (logged ' + format(run['logged'], '.4g') + ')'} |", flush=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2, default=float)
    return results


if __name__ == "__main__":
    main()
