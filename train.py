"""Command line of sb3-demer: reconstruct a world from logs and measure the reconstruction.

    python train.py                          # the paper's toy reconstruction (DEMER, MAIL, GAIL, SUP; 1 seed)
    python train.py toy --preset paper       # the same on 3 seeds
    python train.py toy --method demer --algo ppo --iterations 50 --seed 3
    python train.py driver                   # ride-hailing world: reconstructions, policies, true A/B test
    python train.py driver --preset paper    # larger logs, longer training

Every run writes ``<out>/<run>/`` with ``metrics.json``, figures, TensorBoard runs (``tb/``) and models
(``models/<method>_seed<k>.zip``).  ``python train.py --help`` lists every flag.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

TASKS = ("toy", "driver")
#: the likelihood-grounding flags both tasks take
GROUNDING = ("likelihood_lr", "likelihood_steps", "val_fraction", "bc_warmstart_epochs", "adversarial_updates")
PRESETS = {"toy": ("default", "paper", "tiny"), "driver": ("quick", "paper", "tiny")}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("task", nargs="?", default="toy", choices=TASKS, help="which world to reconstruct (default: toy)")
    p.add_argument("--preset", default=None, choices=sorted({p for v in PRESETS.values() for p in v}),
                   help="named settings. toy: default (1 seed x 200 iterations), paper (3 seeds x 200), tiny; "
                        "driver: quick (default, under 20 min), paper, tiny")
    p.add_argument("--method", default=["all"], nargs="+", choices=("all", "demer", "mail", "gail", "sup"),
                   help="reconstruction method(s); all = DEMER, MAIL, GAIL and SUP (default: all)")
    p.add_argument("--algo", default=None, choices=("trpo", "ppo", "a2c"), help="SB3 algorithm of both agents (TRPO)")
    p.add_argument("--iterations", type=int, default=None,
                   help="DEMER iterations per run (K generator steps of both agents + 1 discriminator step)")
    p.add_argument("--timesteps", type=int, default=None,
                   help="simulated steps per run, both agents together (overrides --iterations)")
    p.add_argument("--seed", type=int, nargs="+", default=None, dest="seeds",
                   help="training seed(s) (driver: one seed)")
    p.add_argument("--policy-timesteps", type=int, default=None, dest="policy_timesteps",
                   help="driver: steps of every platform policy")
    p.add_argument("--policy-space", default=None, dest="policy_space", choices=("free", "residual"),
                   help="driver: platform policies adjust the logged program by at most twice its exploration "
                        "noise (residual, the default) or act anywhere in the action box (free)")
    p.add_argument("--policy-algo", default=None, dest="policy_algo", choices=("ppo", "trpo", "a2c"),
                   help="driver: SB3 algorithm of every platform policy (PPO)")
    p.add_argument("--ensemble", type=int, default=None, dest="ensemble_size",
                   help="driver: members of the SUP and DEMER ensembles (0: none, the default)")
    p.add_argument("--penalty-coefs", type=float, nargs="+", default=None, dest="penalty_coefs",
                   help="driver: penalty weights tried for pessimistic policies (needs --ensemble >= 2); the weight "
                        "is chosen by the lower-bound return over the ensemble's members")
    p.add_argument("--penalties", nargs="+", default=None, choices=("ensemble", "discriminator"),
                   help="driver: uncertainties of the pessimistic policies (both)")
    p.add_argument("--worlds-from", default=None, dest="worlds_from",
                   help="driver: reuse the logs and reconstructions of this finished run folder (same world "
                        "settings); only the platform policies are trained")
    p.add_argument("--K", type=int, default=None, dest="n_generator_steps", help="generator steps per D step (3)")
    p.add_argument("--N", type=int, default=None, dest="n_envs", help="trajectories per generator step (200)")
    p.add_argument("--eval-every", type=int, default=None, dest="eval_every", help="iterations between evaluations")
    p.add_argument("--act-b-margin", type=float, default=None, dest="act_b_margin",
                   help="toy: widen every method's a_d box by this fraction of the logged range on each side (0.1)")
    p.add_argument("--reward-form", default=None, dest="reward_form", choices=("softplus", "logit"),
                   help="toy: discriminator reward, -log(1 - D) (softplus, the paper's) or log D - log(1 - D) (logit)")
    p.add_argument("--disc-lr", type=float, default=None, dest="disc_learning_rate",
                   help="toy: Adam learning rate of the discriminator (1e-3)")
    p.add_argument("--sub-sampling-factor", type=int, default=None, dest="sub_sampling_factor",
                   help="toy, TRPO: Fisher-vector products on every k-th sample of a batch (1: all)")
    p.add_argument("--likelihood-lr", type=float, default=None, dest="likelihood_lr",
                   help="adversarial methods: weight of the likelihood term (0: the paper's algorithm, the default)")
    p.add_argument("--likelihood-steps", type=int, default=None, dest="likelihood_steps",
                   help="adversarial methods: likelihood steps after each policy update (1)")
    p.add_argument("--val-fraction", type=float, default=None, dest="val_fraction",
                   help="adversarial methods: held-out share of episodes to keep the best iterate (0: last iterate)")
    p.add_argument("--bc-warmstart", type=int, default=None, dest="bc_warmstart_epochs",
                   help="adversarial methods: epochs of the marginal-likelihood warm start (0)")
    p.add_argument("--likelihood-only", action="store_const", const=False, default=None, dest="adversarial_updates",
                   help="adversarial methods: train by the likelihood term alone, no policy-gradient update (ablation)")
    p.add_argument("--out", default=None, dest="out_dir", help="output folder (default: logs)")
    p.add_argument("--run-name", default=None, dest="run_name", help="run folder name")
    p.add_argument("--workers", type=int, default=None, help="runs trained at once in separate processes (2)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    preset = args.preset or PRESETS[args.task][0]
    if preset not in PRESETS[args.task]:
        parser.error(f"--preset: expected one of {list(PRESETS[args.task])} for {args.task}, found {preset!r}")
    if args.task == "driver":
        return run_driver_task(args, preset)
    from sb3_demer import DEMER
    from sb3_demer.experiments import toy as toy_exp
    from sb3_demer.worlds import toy as toy_world

    methods = ("DEMER", "MAIL", "GAIL", "SUP") if "all" in args.method else tuple(m.upper() for m in args.method)
    overrides = {k: getattr(args, k) for k in ("iterations", "seeds", "n_generator_steps", "n_envs", "eval_every",
                                               "out_dir", "run_name", "workers", "reward_form",
                                               "disc_learning_rate", "sub_sampling_factor", "act_b_margin",
                                               *GROUNDING)}
    overrides["methods"] = methods
    overrides["algo"] = args.algo.upper() if args.algo else None
    if args.no_progress:
        overrides["progress_bar"] = False
    if args.seeds is not None:
        overrides["seeds"] = tuple(args.seeds)
    cfg = toy_exp.make_config(preset, **overrides)
    if args.timesteps is not None:
        per_iter = DEMER.iteration_steps(cfg.n_generator_steps, cfg.n_envs, toy_world.HORIZON)
        cfg.iterations = max(1, -(-args.timesteps // per_iter))
    t0 = time.perf_counter()
    run_dir = toy_exp.run_toy(cfg)
    with open(os.path.join(run_dir, "metrics.json")) as f:
        metrics = json.load(f)
    print(toy_exp.summary_table(metrics))
    for key, verdict in metrics["demer_vs_mail"].items():
        print(f"better on {key}: {verdict}")
    for key, t in metrics["targets"].items():
        print(f"target {key} {t['target']}: {t['value']:.4f} {'met' if t['met'] else 'NOT met'}")
    print(f"\nrun folder : {run_dir}  ({time.perf_counter() - t0:.0f} s)")
    print(f"metrics    : {os.path.join(run_dir, 'metrics.json')}")
    print(f"models     : {os.path.join(run_dir, 'models')}")
    print(f"tensorboard: tensorboard --logdir {os.path.join(run_dir, 'tb')}")
    return 0


def run_driver_task(args: argparse.Namespace, preset: str) -> int:
    from sb3_demer.experiments import driver as driver_exp

    if args.seeds is not None and len(args.seeds) != 1:
        raise SystemExit(f"--seed: expected one seed for the driver task, found {args.seeds}")
    methods = driver_exp.DriverConfig.methods if "all" in args.method else tuple(m.upper() for m in args.method)
    if args.timesteps is not None or args.eval_every is not None:
        raise SystemExit("--timesteps/--eval-every: not used by the driver task (use --iterations)")
    toy_only = [f for f, v in (("--reward-form", args.reward_form), ("--disc-lr", args.disc_learning_rate),
                               ("--sub-sampling-factor", args.sub_sampling_factor),
                               ("--act-b-margin", args.act_b_margin)) if v is not None]
    if toy_only:
        raise SystemExit(f"{'/'.join(toy_only)}: toy settings, not used by the driver task")
    overrides = {k: getattr(args, k) for k in ("iterations", "n_generator_steps", "n_envs", "out_dir", "run_name",
                                               "workers", "policy_timesteps", "policy_space", "ensemble_size",
                                               "worlds_from", *GROUNDING)}
    overrides.update(penalty_coefs=tuple(args.penalty_coefs) if args.penalty_coefs else None,
                     penalties=tuple(args.penalties) if args.penalties else None)
    overrides.update(methods=methods, algo=args.algo.upper() if args.algo else None,
                     policy_algo=args.policy_algo.upper() if args.policy_algo else None,
                     seed=args.seeds[0] if args.seeds else None)
    if args.no_progress:
        overrides["progress_bar"] = False
    cfg = driver_exp.make_config(preset, **overrides)
    t0 = time.perf_counter()
    run_dir = driver_exp.run_driver(cfg)
    with open(os.path.join(run_dir, "metrics.json")) as f:
        metrics = json.load(f)
    print(driver_exp.returns_markdown(metrics["evaluation"]))
    for key, t in metrics["targets"].items():
        print(f"target {key} ({t['target']}): {'met' if t['met'] else 'NOT met'} -> {t['value']}")
    print(f"\nrun folder : {run_dir}  ({time.perf_counter() - t0:.0f} s)")
    print(f"report     : {os.path.join(run_dir, 'report.md')}")
    print(f"tensorboard: tensorboard --logdir {os.path.join(run_dir, 'tb')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
