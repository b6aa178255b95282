"""Ray's overhead: ``python -m benchmarks.sweep [--trainings 8] [--iterations 30]`` (needs the ``[ray]`` extra).

The same short toy DEMER trainings (one per seed) run twice on this machine, each time two at a time with one torch
thread each: through the worker-process runner the experiments use (:func:`sb3_demer.jobs.run_jobs`) and as Ray
Tune trials (:func:`sb3_demer.tune.run_sweep`, Ray started in-process, one CPU per trial).  Prints the wall times,
their ratio and the time per trial, from which it estimates the wall time of the sweep on a cluster of ``--nodes``
nodes of ``--cpus-per-node`` CPUs, and writes ``benchmarks/sweep_results.json``.  Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import tempfile
import time
from typing import Any

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trainings", type=int, default=8, help="trainings (seeds) in each run (8)")
    p.add_argument("--iterations", type=int, default=30, help="DEMER iterations per training (30)")
    p.add_argument("--workers", type=int, default=2, help="trainings at once on this machine (2)")
    p.add_argument("--nodes", type=int, default=10, help="nodes of the cluster the estimate is for (10)")
    p.add_argument("--cpus-per-node", type=int, default=2, help="CPUs per node of that cluster (2)")
    p.add_argument("--out", default=os.path.join(HERE, "sweep_results.json"), help="where to write the JSON")
    args = p.parse_args(argv)

    from sb3_demer import DEMER
    from sb3_demer.ensemble import _train_member
    from sb3_demer.jobs import run_jobs
    from sb3_demer.tune import run_sweep
    from sb3_demer.worlds import toy

    data = toy.generate_toy_data(1000, seed=1234)[0]
    kwargs = {"n_envs": 200, "n_generator_steps": 3}
    budget = args.iterations * DEMER.iteration_steps(3, 200, toy.HORIZON)
    seeds = list(range(args.trainings))
    with tempfile.TemporaryDirectory() as tmp:
        # the sweep holds out 10% of the episodes for its score; the runner trains on the same 90%
        train, _ = data.split(0.1, seed=0)
        jobs = [("DEMER", train, toy.toy_transition, kwargs, s, budget, os.path.join(tmp, f"m{s}.zip"), None,
                 f"m{s}", False) for s in seeds]
        t0 = time.perf_counter()
        run_jobs(_train_member, jobs, [budget] * len(jobs), args.workers, False, "runner")
        runner = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = run_sweep("DEMER", data, toy.toy_transition, budget, seeds=seeds, method_kwargs=kwargs,
                           report_every=args.iterations, max_concurrent_trials=args.workers, out_dir=tmp,
                           run_name="bench")
        ray_wall = time.perf_counter() - t0
    finished = [r for r in result.trials if r["status"] == "TERMINATED"]
    if len(finished) != len(seeds):
        raise RuntimeError(f"only {len(finished)} of {len(seeds)} trials finished: {result.failed}")
    per_trial = sum(r["seconds"] for r in finished) / len(finished)
    waves = math.ceil(len(seeds) / (args.nodes * args.cpus_per_node))
    out = {
        "machine": f"{platform.machine()} {platform.system()}, {os.cpu_count()} cores",
        "trainings": len(seeds), "iterations": args.iterations, "workers": args.workers,
        "runner_wall_s": runner, "ray_wall_s": ray_wall, "ratio": ray_wall / runner,
        "seconds_per_trial": per_trial,
        "estimate": {"nodes": args.nodes, "cpus_per_node": args.cpus_per_node,
                     "wall_s": waves * per_trial + (ray_wall - math.ceil(len(seeds) / args.workers) * per_trial)},
    }
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
    print(f"{len(seeds)} toy DEMER trainings x {args.iterations} iterations, {args.workers} at a time:")
    print(f"  worker-process runner : {runner:7.1f} s")
    print(f"  Ray Tune trials       : {ray_wall:7.1f} s   ratio {out['ratio']:.3f}")
    print(f"  per trial             : {per_trial:7.1f} s (inside the trial: building, training, scoring)")
    print(f"  estimate on {args.nodes} nodes x {args.cpus_per_node} CPUs: {out['estimate']['wall_s']:.0f} s "
          f"({waves} wave(s) of trials + this run's fixed overhead)")
    return out


if __name__ == "__main__":
    main()
