"""Several fits of one world on the same logs, and one certificate over them: ``python -m benchmarks.restarts RUN_DIR
[RUN_DIR ...] [--group-size 3] [--candidates judges all] [--judged-by any others] [--unsupported floor]
[--on-confounded check] [--state-support confounded never] [--state-columns all network] [--confounding-splits 5]``.

A deconfounding world's fit is not convex (a chain of hidden types, the aimed steps' evidence): fitted again from
another seed on the same logs it lands elsewhere, and only some of its fits account for the logged process
(:func:`~sb3_demer.certificate.logged_process_check`; docs/deconfounding.md measures two of nine with one split of the
confounding test, five with five splits). The check sees the error all fits of these logs share, the logged policy's
knowledge taken for its actions' effect; it cannot see the errors that differ from fit to fit. A user who fits the
world ``K`` times can give the certificate every fit (``Certifier(test, worlds=[...], on_confounded="check")``): the
fits that pass judge, and a candidate is certified by the least of their bounds, so a candidate that earns its value
from one fit's own error is judged by the others too (``--judged-by others``: by the others only, ``trained_in``).
A policy is trained in each fit (the runs' own), and the best certified is deployed, its bound corrected for the
number of candidates (:meth:`~sb3_demer.certificate.Certifier.best`).

The runs (``python train.py recommender`` with one method, the same logs and different seeds) are split, in the order
given, into groups of ``--group-size``; each group is one repetition of that procedure. Per group: which fits pass,
every candidate's certificate, the one deployed, and its true return and gain against the true gain of the group's
oracles (each run's oracle trained in the true world; each gain against the logged policy's true return measured by
the same run). Candidates are the policies trained in the fits that pass (``judges``) or in all of them (``all``).
Prints a markdown table and writes ``restarts.json`` beside this file (``--out`` to change).
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np

from benchmarks.certificates import add_confounding_splits, load_run

HERE = os.path.dirname(os.path.abspath(__file__))
CANDIDATES = ("judges", "all")
JUDGED_BY = ("any", "others")


def same_logs(runs: dict[str, dict[str, Any]]) -> None:
    """Refuse runs whose logs differ (a group's fits must be fits of the same logs)."""
    names = list(runs)
    first = runs[names[0]]
    for name in names[1:]:
        for period in ("train", "test"):
            a, b = first[period], runs[name][period]
            if not all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("obs", "act_a", "act_b", "mask")):
                raise ValueError(f"runs: expected fits of the same logs, found {name!r}'s {period} logs differ from "
                                 f"{names[0]!r}'s")


def group_certifier(runs: dict[str, dict[str, Any]], splits: int = 1, **settings: Any) -> Any:
    """One Certifier over every run's world (the group's fits), from the first run's held-out logs and seed; the
    confounding test (and so each world's check) over ``splits`` splits of the episodes."""
    from sb3_demer.certificate import Certifier
    from sb3_demer.confounding import confounding_test, fit_behaviour
    from sb3_demer.data import concat

    same_logs(runs)
    for name, run in runs.items():
        if len(run["methods"]) != 1:
            raise ValueError(f"runs: expected runs of one method each, found {name!r} with {run['methods']}")
    first = next(iter(runs.values()))
    seed = first["seed"]
    # on all the logs, as the runs test them (its power grows with the logs)
    test = confounding_test(concat(first["train"], first["test"]), seed=seed, n_splits=splits)
    return Certifier(first["test"], [run["worlds"][0] for run in runs.values()], first["reward"], first["transition"],
                     behaviour=fit_behaviour(first["test"], seed), confounding=test, seed=seed, **settings)


def group_result(runs: dict[str, dict[str, Any]], certifier: Any, candidates: str, judged_by: str = "any"
                 ) -> dict[str, Any]:
    """One group's procedure: the candidates certified by ``certifier`` (:func:`group_certifier`) with the bound
    corrected for their number (``judged_by="others"``: each by the fits that pass other than its own), the best
    certified deployed; beside the truth the runs measured."""
    from sb3_demer.experiments.recommender import ORACLE

    names = list(runs)
    judges = [names[i] for i in certifier.judges]
    pool = judges if candidates == "judges" else names
    own = {n: names.index(n) for n in pool} if judged_by == "others" else None
    chosen, certs = certifier.best({n: runs[n]["policies"][runs[n]["methods"][0]] for n in pool}, own) if pool \
        else (None, {})
    rows = {}
    for name, cert in certs.items():
        run = runs[name]
        true = run["true"][run["methods"][0]]
        rows[name] = {**cert.to_dict(), "true_return": true, "logged_true": run["logged"], "gain": true - run["logged"]}
    oracle_gain = float(np.mean([run["true"][ORACLE] - run["logged"] for run in runs.values()]))
    gain = rows[chosen]["gain"] if chosen is not None else 0.0
    false_accept = bool(chosen is not None and gain < -0.01 * abs(rows[chosen]["logged_true"]))
    return {"runs": names, "judges": judges, "checks": dict(zip(names, certifier.checks, strict=False)),
            "candidates": rows, "chosen": chosen, "deployed_gain": gain, "oracle_gain": oracle_gain,
            "share": gain / oracle_gain if oracle_gain > 0 else None, "false_accept": false_accept,
            "logged_true": float(np.mean([run["logged"] for run in runs.values()]))}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import torch as th

    from sb3_demer.certificate import ON_CONFOUNDED, STATE_COLUMNS, STATE_SUPPORT, UNSUPPORTED

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="finished recommender run folders, one method each, the same logs")
    p.add_argument("--group-size", type=int, default=3, dest="group_size",
                   help="fits per repetition of the procedure (the runs are split into groups of this size, in order)")
    p.add_argument("--candidates", nargs="+", default=["judges"], choices=CANDIDATES,
                   help="the policies certified: those trained in the fits that pass the check, or in all fits")
    p.add_argument("--judged-by", nargs="+", default=["any"], choices=JUDGED_BY, dest="judged_by",
                   help="which fits that pass judge a candidate: any of them, or those other than the one it was "
                        "trained in (Certifier's trained_in)")
    p.add_argument("--unsupported", default="floor", choices=UNSUPPORTED)
    p.add_argument("--on-confounded", default="check", choices=ON_CONFOUNDED, dest="on_confounded")
    p.add_argument("--state-support", default="confounded", choices=STATE_SUPPORT, dest="state_support")
    p.add_argument("--state-columns", nargs="+", default=["network"], choices=STATE_COLUMNS, dest="state_columns",
                   help="which observation columns the state test reads (Certifier's state_columns); each one listed "
                        "is run")
    add_confounding_splits(p)
    p.add_argument("--out", default=os.path.join(HERE, "restarts.json"))
    args = p.parse_args(argv)
    if args.group_size < 1 or len(args.runs) % args.group_size:
        raise SystemExit(f"--group-size: expected a size >= 1 that divides the {len(args.runs)} runs given, found "
                         f"{args.group_size}")
    th.set_num_threads(1)
    loaded = {os.path.basename(os.path.normpath(r)): load_run(r) for r in args.runs}
    names = list(loaded)
    groups = [names[i:i + args.group_size] for i in range(0, len(names), args.group_size)]
    results: dict[str, Any] = {"group_size": args.group_size, "confounding_splits": args.splits, "settings": {}}
    print("| group | columns | candidates | fits that pass | deployed (true, certified) | gain | oracles' gain |\n"
          "|---|---|---|---|---|---|---|")
    for columns in args.state_columns:
        out: dict[str, list[dict[str, Any]]] = {f"{pool}/judged-by-{by}": [] for pool in args.candidates
                                                for by in args.judged_by}
        for group in groups:
            runs = {n: loaded[n] for n in group}
            certifier = group_certifier(runs, args.splits, unsupported=args.unsupported,
                                        on_confounded=args.on_confounded, state_support=args.state_support,
                                        state_columns=columns)
            for name, check in zip(group, certifier.checks, strict=False):
                print(f"<!-- {name}: {'passes' if check['passed'] else 'fails'}: {check['reason']} -->", flush=True)
            for pool in args.candidates:
                for judged_by in args.judged_by:
                    res = group_result(runs, certifier, pool, judged_by)
                    out[f"{pool}/judged-by-{judged_by}"].append(res)
                    chosen = res["chosen"]
                    what = "— (logged kept)" if chosen is None else \
                        f"{chosen} ({res['candidates'][chosen]['true_return']:.4g}, " \
                        f"{res['candidates'][chosen]['certified_value']:.4g})"
                    print(f"| {', '.join(group)} | {columns} | {pool}, judged by {judged_by} | "
                          f"{', '.join(res['judges']) or 'none'} | {what} | {res['deployed_gain']:+.3f} | "
                          f"{res['oracle_gain']:.3f} |", flush=True)
        for pool, rows in out.items():
            key = f"columns-{columns}/candidates-{pool}"
            mean_gain = float(np.mean([r["deployed_gain"] for r in rows]))
            mean_oracle = float(np.mean([r["oracle_gain"] for r in rows]))
            share = mean_gain / mean_oracle if mean_oracle > 0 else None
            false_accepts = sum(r["false_accept"] for r in rows)
            results["settings"][key] = {"groups": rows, "mean_deployed_gain": mean_gain,
                                        "mean_oracle_gain": mean_oracle, "share_of_mean_gain": share,
                                        "false_accepts": false_accepts}
            print(f"\n{key}: mean gain deployed {mean_gain:+.3f} of the oracles' {mean_oracle:.3f} "
                  f"({'—' if share is None else f'{100 * share:.0f}%'}), false accepts {false_accepts}\n", flush=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2, default=float)
    return results


if __name__ == "__main__":
    main()
