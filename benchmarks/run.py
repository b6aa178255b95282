"""How fast DEMER trains and how its cost grows: ``python -m benchmarks.run [--quick]``.

Prints a table and writes ``benchmarks/results.json``.  Everything runs on the paper's toy world
(``N = 200``, ``T = 8``, ``K = 3``) unless a section says otherwise:

1. ``iteration``: a full DEMER iteration (both agents + discriminator), TRPO and PPO;
2. ``naive``: the same algorithm as a typical SB3 user would write it (:mod:`benchmarks.naive`);
3. ``floor``: the same rollout and update as bare batched PyTorch (:mod:`benchmarks.floor`);
4. ``scaling``: seconds per iteration against ``N`` and against the dataset size; load time and peak RSS of a
   10^6-episode parquet log (in a fresh process);
5. ``time_to_quality``: wall-clock seconds until ``pi_p`` error <= 0.02, ``pi_d`` error <= 0.02 and
   ``|corr(a_H, a_h)| >= 0.9`` (evaluation time excluded);
6. ``threads_under_load``: a TRPO iteration while another process keeps every core busy with torch (as a second
   training would), with the library's default thread setting, one thread, and torch's default;
7. ``discrete``: a TRPO and a PPO iteration on the toy world's discrete twin (``a_A`` and ``a_B`` quantised into
   ``Discrete(5)``: categorical heads, one-hot inputs) against the continuous world, at the same ``N``, ``T``, ``K``,
   networks and log size, the four timed in turn.

Sections 1-5 train with the process's torch threads (``--threads``, else torch's default), not the library's
one-thread default, so that they measure the code rather than the setting; section 6 measures the setting.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from typing import Any

import torch as th

from sb3_demer import DEMER
from sb3_demer.evaluation.toy import toy_metrics
from sb3_demer.worlds import toy

HERE = os.path.dirname(os.path.abspath(__file__))


#: ``n_threads`` of the benchmarked worlds unless a section says otherwise: the process's torch setting
PROCESS_THREADS = None
_DEFAULT = object()


def _world(n_envs: int = 200, n_episodes: int = 1000, algo: str = "TRPO", seed: int = 0,
           agent_kwargs: dict[str, Any] | None = None, n_threads: Any = PROCESS_THREADS) -> DEMER:
    """The toy world's DEMER; ``n_threads=_DEFAULT`` keeps the library's default."""
    data, _ = toy.generate_toy_data(n_episodes, seed=1234)
    threads = {} if n_threads is _DEFAULT else {"n_threads": n_threads}
    return DEMER(data, toy.toy_transition, algo=algo, n_envs=n_envs, seed=seed, agent_kwargs=agent_kwargs, **threads)


def _time(fn, repeats: int) -> float:
    """Seconds per call of ``fn`` after one warm-up call."""
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def bench_iteration(algo: str, repeats: int, n_envs: int = 200, n_episodes: int = 1000,
                    agent_kwargs: dict[str, Any] | None = None, n_threads: Any = PROCESS_THREADS) -> dict[str, float]:
    model = _world(n_envs, n_episodes, algo, agent_kwargs=agent_kwargs, n_threads=n_threads)
    per = model.steps_per_iteration
    first = [True]

    def one() -> None:
        model.learn(per, reset_num_timesteps=first[0])
        first[0] = False

    sec = _time(one, repeats)
    return {"seconds_per_iteration": sec, "env_steps_per_second": per / sec, "steps_per_iteration": per}


class QuantisedToyTransition:
    """The toy transition on category codes: a code stands for its bin's centre."""

    def __init__(self, centres_a: Any, centres_b: Any) -> None:
        self.centres_a, self.centres_b = centres_a, centres_b

    def __call__(self, obs: Any, act_a: Any, act_b: Any) -> Any:
        a = self.centres_a[act_a.astype(int)]
        b = self.centres_b[act_b.astype(int)]
        return toy.toy_transition(obs, a, b)


def discrete_toy(n_episodes: int = 1000, n_bins: int = 5) -> tuple[Any, QuantisedToyTransition]:
    """The toy logs with ``a_A`` and ``a_B`` quantised into ``n_bins`` categories by their quantiles, and the
    transition that reads the codes."""
    import numpy as np

    from sb3_demer import TrajectoryDataset

    data, _ = toy.generate_toy_data(n_episodes, seed=1234)
    codes, centres = [], []
    for x in (data.act_a, data.act_b):
        edges = np.quantile(x[data.mask], np.linspace(0, 1, n_bins + 1))
        code = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, n_bins - 1)
        codes.append(code.astype(np.int64))
        centres.append(0.5 * (edges[1:] + edges[:-1]))
    return (TrajectoryDataset.from_arrays(data.obs, codes[0], codes[1], lengths=data.lengths),
            QuantisedToyTransition(*centres))


def bench_discrete(repeats: int, n_envs: int = 200, algos: tuple[str, ...] = ("TRPO", "PPO")) -> dict[str, Any]:
    """Seconds per iteration of each algorithm on the continuous toy world and on its discrete twin, the four
    worlds timed in turn (median of ``repeats`` each, after one warm-up)."""
    data, transition = discrete_toy()
    models = {(algo, kind): _world(n_envs, algo=algo) if kind == "continuous" else
              DEMER(data, transition, algo=algo, n_envs=n_envs, seed=0, n_threads=PROCESS_THREADS)
              for algo in algos for kind in ("continuous", "discrete")}
    times = _interleaved({k: _one_iteration(m) for k, m in models.items()}, repeats)
    out: dict[str, Any] = {"spaces": f"{data.act_a_space} / {data.act_b_space}", "repeats": repeats}
    for algo in algos:
        cont, disc = (times[(algo, k)] for k in ("continuous", "discrete"))
        out[algo] = {"continuous": cont, "discrete": disc, "ratio": disc / cont}
    return out


def bench_naive(repeats: int) -> dict[str, float]:
    from benchmarks.naive import NaiveDEMER

    world = _world()
    naive = NaiveDEMER(world)
    sec = _time(naive.iteration, repeats)
    return {"seconds_per_iteration": sec, "env_steps_per_second": world.steps_per_iteration / sec}


def bench_floor(repeats: int) -> dict[str, float]:
    from benchmarks.floor import FloorDEMER

    world = _world()
    floor = FloorDEMER(world)
    sec = _time(floor.iteration, repeats)
    return {"seconds_per_iteration": sec, "env_steps_per_second": world.steps_per_iteration / sec}


def _one_iteration(model: Any) -> Any:
    """A call that trains ``model`` for one more iteration."""
    return lambda: model.learn(model.steps_per_iteration, reset_num_timesteps=False)


def _interleaved(runs: dict[Any, Any], repeats: int) -> dict[Any, float]:
    """Median seconds of each call in ``runs``, the calls timed in turn ``repeats`` times after one warm-up round (so
    that the machine's drift falls on all of them alike)."""
    import statistics

    times: dict[Any, list[float]] = {k: [] for k in runs}
    for i in range(repeats + 1):
        for k, fn in runs.items():
            t0 = time.perf_counter()
            fn()
            if i:
                times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def bench_floor_ratio(repeats: int) -> dict[str, Any]:
    """The TRPO iteration (paper settings) with the library's TRPO and with sb3-contrib's own class, beside the
    bare-torch floor, the three timed in turn (median of ``repeats`` each, after one warm-up): what the one-pass
    actor gradients (``sb3_demer/training/trpo.py``) save, and the floor ratio."""
    from sb3_contrib import TRPO as ContribTRPO

    from benchmarks.floor import FloorDEMER

    floor = FloorDEMER(_world())
    out: dict[str, Any] = _interleaved({"sb3_demer TRPO": _one_iteration(_world()),
                                        "sb3-contrib TRPO": _one_iteration(_world(algo=ContribTRPO)),
                                        "floor": floor.iteration}, repeats)
    out["floor_over_ours"] = out["floor"] / out["sb3_demer TRPO"]
    out["floor_over_contrib"] = out["floor"] / out["sb3-contrib TRPO"]
    out["repeats"], out["torch_threads"] = repeats, th.get_num_threads()
    return out


def floor_row(d: dict[str, Any]) -> str:
    return (f"| TRPO iteration ({d['torch_threads']} thread(s)): sb3-demer's TRPO / sb3-contrib's / the floor | "
            f"{d['sb3_demer TRPO']:.2f} s / {d['sb3-contrib TRPO']:.2f} s / {d['floor']:.2f} s -> "
            f"**{d['floor_over_ours']:.2f}x** the floor's speed (sb3-contrib's class: {d['floor_over_contrib']:.2f}x) |")


LOAD_PROCESS = """
from sb3_demer import DEMER
from sb3_demer.worlds import toy
data, _ = toy.generate_toy_data(1000, seed=1234)
model = DEMER(data, toy.toy_transition, seed=1, n_threads=None)  # a second training, torch's default threads
while True:
    model.learn(model.steps_per_iteration, reset_num_timesteps=False)
"""


def bench_threads_under_load(repeats: int) -> dict[str, Any]:
    """Seconds per TRPO iteration while :data:`LOAD_PROCESS` runs, per thread setting of ``learn``."""
    settings = {"library default": _DEFAULT, "1 thread": 1, "torch default": None}
    before = th.get_num_threads()
    th.set_num_threads(os.cpu_count() or 1)  # what torch's default would be in a fresh process
    load = subprocess.Popen([sys.executable, "-c", LOAD_PROCESS], cwd=os.path.dirname(HERE))
    try:
        time.sleep(8.0)  # past its start-up
        out = {name: bench_iteration("TRPO", repeats, n_threads=n)["seconds_per_iteration"]
               for name, n in settings.items()}
    finally:
        load.kill()
        load.wait()
        th.set_num_threads(before)
    out["default_speed_over_one_thread"] = out["1 thread"] / out["library default"]
    out["torch_default_slowdown"] = out["torch default"] / out["1 thread"]
    return out


LOAD_SCRIPT = """
import resource, sys, time
from sb3_demer import TrajectoryDataset
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
data = TrajectoryDataset.from_parquet(sys.argv[1], episode="episode", step="step", obs=["tw", "r", "v"],
                                      act_a=["a_p"], act_b=["a_d"])
seconds = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(seconds, peak / 1024, before / 1024, data.n_episodes, data.n_steps)
"""


def bench_parquet(n_episodes: int) -> dict[str, float]:
    data, _ = toy.generate_toy_data(n_episodes, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "logs.parquet")
        data.to_dataframe(obs=["tw", "r", "v"], act_a=["a_p"], act_b=["a_d"]).to_parquet(path)
        size = os.path.getsize(path)
        out = subprocess.run([sys.executable, "-c", LOAD_SCRIPT, path], capture_output=True, text=True, check=True,
                             cwd=os.path.dirname(HERE))
    seconds, peak_mb, base_mb, n_ep, n_steps = out.stdout.split()
    return {"n_episodes": int(n_ep), "n_steps": int(n_steps), "file_mb": size / 2**20, "load_seconds": float(seconds),
            "peak_rss_mb": float(peak_mb), "rss_before_load_mb": float(base_mb)}


def bench_time_to_quality(max_iterations: int, every: int = 5) -> dict[str, Any]:
    train, _ = toy.generate_toy_data(1000, seed=1234)
    test, hidden = toy.generate_toy_data(200, seed=1235)
    model = DEMER(train, toy.toy_transition, seed=0)
    seconds, it, reached = 0.0, 0, None
    trace = []
    while it < max_iterations:
        t0 = time.perf_counter()
        model.learn(every * model.steps_per_iteration, reset_num_timesteps=it == 0)
        seconds += time.perf_counter() - t0
        it += every
        m = toy_metrics(model, test, hidden, rollouts=False)
        trace.append({"iteration": it, "seconds": seconds, **{k: m[k] for k in ("pi_p_error", "pi_d_error",
                                                                                  "hidden_corr")}})
        if m["pi_p_error"] <= 0.02 and m["pi_d_error"] <= 0.02 and abs(m["hidden_corr"]) >= 0.9:
            reached = {"seconds": seconds, "iteration": it}
            break
    return {"reached": reached, "trace": trace, "note": "learn() is called every 5 iterations to evaluate; "
            "its schedules are constant, so this matches one long call"}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--out", default=os.path.join(HERE, "results.json"), help="where to write the JSON")
    p.add_argument("--only", choices=("discrete", "floor"), default=None,
                   help="run this section alone and update its entry of the JSON (the others are kept)")
    args = p.parse_args(argv)
    if args.threads:
        th.set_num_threads(args.threads)
    q = args.quick
    if args.only is not None:
        old = json.load(open(args.out)) if os.path.exists(args.out) else {}
        key, bench, row = {"discrete": ("discrete", bench_discrete, discrete_row),
                           "floor": ("floor_ratio", bench_floor_ratio, floor_row)}[args.only]
        old[key] = bench(1 if q else 7)
        with open(args.out, "w") as f:
            json.dump(old, f, indent=2)
        print(row(old[key]))
        return old
    res: dict[str, Any] = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                                       "cpus": os.cpu_count(), "torch": th.__version__,
                                       "torch_threads": th.get_num_threads()},
                           "quick": q}
    rep = 1 if q else 3
    res["iteration"] = {algo: bench_iteration(algo, rep) for algo in ("TRPO", "PPO")}
    # the toy experiment's setting: TRPO's Fisher-vector products on every 4th sample
    res["iteration"]["TRPO_subsample4"] = bench_iteration("TRPO", rep, agent_kwargs={"sub_sampling_factor": 4})
    res["naive"] = bench_naive(1)
    res["floor"] = bench_floor(rep)
    res["ratios"] = {
        "batched_over_naive": res["naive"]["seconds_per_iteration"] / res["iteration"]["TRPO"]["seconds_per_iteration"],
        "floor_over_batched": res["floor"]["seconds_per_iteration"] / res["iteration"]["TRPO"]["seconds_per_iteration"],
    }
    ns = (50, 200) if q else (50, 200, 800, 3200)
    res["scaling_n_envs"] = {n: bench_iteration("TRPO", 1, n_envs=n)["seconds_per_iteration"] for n in ns}
    sizes = (10**3, 10**4) if q else (10**3, 10**4, 10**5, 10**6)
    res["scaling_dataset"] = {n: bench_iteration("TRPO", 1 if q else 2, n_episodes=n)["seconds_per_iteration"]
                              for n in sizes}
    flat = list(res["scaling_dataset"].values())
    res["ratios"]["dataset_cost_spread"] = max(flat) / min(flat) - 1.0
    res["parquet"] = bench_parquet(10**4 if q else 10**6)
    res["time_to_quality"] = bench_time_to_quality(5 if q else 120)
    res["threads_under_load"] = bench_threads_under_load(1 if q else 2)
    res["discrete"] = bench_discrete(1 if q else 7)
    res["floor_ratio"] = bench_floor_ratio(1 if q else 5)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)
    print(table(res))
    return res


def discrete_row(d: dict[str, Any]) -> str:
    cells = "; ".join(f"{a} {d[a]['discrete']:.2f} s vs {d[a]['continuous']:.2f} s -> {d[a]['ratio']:.2f}x"
                      for a in ("TRPO", "PPO") if a in d)
    return f"| iteration, discrete {d['spaces']} vs the continuous toy world | {cells} |"


def table(res: dict[str, Any]) -> str:
    it, r = res["iteration"], res["ratios"]
    ttq = res["time_to_quality"]["reached"]
    pq = res["parquet"]
    lines = [
        f"machine: {res['machine']['platform']}, {res['machine']['cpus']} CPUs, torch {res['machine']['torch']} "
        f"({res['machine']['torch_threads']} threads)",
        "| measure | value |", "|---|---|",
        f"| DEMER iteration, TRPO | {it['TRPO']['seconds_per_iteration']:.2f} s, "
        f"{it['TRPO']['env_steps_per_second']:,.0f} env steps/s |",
        f"| DEMER iteration, TRPO, sub_sampling_factor=4 | {it['TRPO_subsample4']['seconds_per_iteration']:.2f} s, "
        f"{it['TRPO_subsample4']['env_steps_per_second']:,.0f} env steps/s |",
        f"| DEMER iteration, PPO | {it['PPO']['seconds_per_iteration']:.2f} s, "
        f"{it['PPO']['env_steps_per_second']:,.0f} env steps/s |",
        f"| naive SB3 (DummyVecEnv + predict in step + learn loop) | {res['naive']['seconds_per_iteration']:.2f} s "
        f"-> batched is {r['batched_over_naive']:.1f}x faster |",
        f"| bare batched PyTorch floor | {res['floor']['seconds_per_iteration']:.2f} s -> sb3-demer runs at "
        f"{r['floor_over_batched']:.2f}x the floor's speed |",
        "| s/iteration vs N | " + ", ".join(f"N={k}: {v:.2f}" for k, v in res["scaling_n_envs"].items()) + " |",
        "| s/iteration vs episodes in the log | " + ", ".join(f"{int(k):.0e}: {v:.2f}"
                                                            for k, v in res["scaling_dataset"].items())
        + f" (spread {100 * r['dataset_cost_spread']:.0f}%) |",
        f"| parquet log of {pq['n_episodes']:,} episodes ({pq['file_mb']:.0f} MB) | load {pq['load_seconds']:.1f} s, "
        f"peak RSS {pq['peak_rss_mb']:.0f} MB |",
        "| time to quality (pi_p, pi_d <= 0.02, corr >= 0.9) | "
        + (f"{ttq['seconds']:.0f} s ({ttq['iteration']} iterations)" if ttq else "not reached") + " |",
    ]
    if "threads_under_load" in res:
        tl = res["threads_under_load"]
        lines.append(f"| TRPO iteration under a competing load: library default / 1 thread / torch default | "
                     f"{tl['library default']:.2f} s / {tl['1 thread']:.2f} s / {tl['torch default']:.2f} s -> the "
                     f"default runs at {tl['default_speed_over_one_thread']:.2f}x one thread's speed; torch's default "
                     f"is {tl['torch_default_slowdown']:.1f}x slower |")
    if "discrete" in res:
        lines.append(discrete_row(res["discrete"]))
    if "floor_ratio" in res:
        lines.append(floor_row(res["floor_ratio"]))
    return "\n".join(lines)


if __name__ == "__main__":
    main()
