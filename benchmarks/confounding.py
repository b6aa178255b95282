"""The confounding test on the logs of every world of the project: ``python -m benchmarks.confounding``.

Logs of each world's logged policy (the recommender at several confounding levels, the driver world with a daily
and a persistent hidden state, the session world, the toy world), the test at its defaults (level 1%, 50 draws of
the null), seed 0.  Prints a markdown table and writes ``benchmarks/confounding.json``.  Which verdict is right is
known by construction: only the recommender's logged policy (confounding > 0) reads a hidden state.
"""

from __future__ import annotations

import argparse
import json
import os
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def logs(quick: bool, both_periods: bool = False) -> dict[str, tuple[object, bool]]:
    """``{name: (logs, truly confounded)}``; with ``both_periods``, the recommender's logs of both periods joined
    (what its experiment tests: twice the sessions) instead of every world's training period."""
    import gymnasium as gym

    from sb3_demer.data import TrajectoryDataset, concat
    from sb3_demer.worlds import driver, recommender, sessions, toy

    def arrays(run, lengths=None, **kwargs):
        return TrajectoryDataset.from_arrays(run["obs"], run["act_a"], run["act_b"], lengths=lengths, **kwargs)

    users = 200 if quick else 1000
    if both_periods:
        return {f"recommender, confounding {c:g}, both periods": (concat(
            *(arrays(recommender.RecommenderWorld(users, 30, c, seed=0).rollout(None, period, 0))
              for period in ("train", "test"))), c > 0) for c in (0.0, 0.1, 0.2, 0.5, 1.0)}
    out = {f"recommender, confounding {c:g}": (arrays(recommender.RecommenderWorld(users, 30, c, seed=0)
                                                      .rollout(None, "train", 0)), c > 0)
           for c in (0.0, 0.1, 0.2, 0.5, 1.0)}
    for hidden in ("daily", "persistent"):
        run = driver.DriverWorld(scale=0.02 if quick else 0.1, hidden=hidden, seed=0).rollout(None, "train", 0)
        out[f"driver ({hidden} hidden state)"] = (arrays(run), False)
    run = sessions.SessionWorld(600 if quick else 3000, 20, 0).rollout(None, "train", 0)
    out["sessions"] = (arrays(run, run["lengths"], act_a_space=gym.spaces.Discrete(sessions.N_ITEMS)), False)
    out["toy"] = (toy.generate_toy_data(200 if quick else 1000, seed=0)[0], False)
    return out


def main(argv: list[str] | None = None) -> dict:
    import torch as th

    from sb3_demer.confounding import confounding_test

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller logs (a smoke run)")
    p.add_argument("--both-periods", action="store_true",
                   help="the recommender's logs of both periods joined, as its experiment tests them (the rows are "
                        "added to the JSON)")
    p.add_argument("--out", default=os.path.join(HERE, "confounding.json"), help="the JSON written")
    args = p.parse_args(argv)
    th.set_num_threads(1)
    rows = json.load(open(args.out)) if args.both_periods and os.path.exists(args.out) else {}
    print("| logs | truly confounded | z | p | held-out correlation | verdict | seconds |\n|---|---|---|---|---|---|---|")
    for name, (data, truth) in logs(args.quick, args.both_periods).items():
        t0 = time.perf_counter()
        result = confounding_test(data)
        rows[name] = {**result.to_dict(), "truly_confounded": truth, "seconds": time.perf_counter() - t0}
        verdict = ("function of the observation" if result.deterministic else
                   "confounded" if result.confounded else "not confounded")
        print(f"| {name} | {'yes' if truth else 'no'} | {result.z:.1f} | {result.p_value:.2g} | "
              f"{result.explained:.3f} | {verdict} | {rows[name]['seconds']:.0f} |", flush=True)
    with open(args.out, "w") as f:
        json.dump(rows, f, indent=2)
    return rows


if __name__ == "__main__":
    main()
