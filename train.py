"""Command line of sb3-demer: reconstruct a world from logs and measure the reconstruction.

    python train.py                          # the paper's toy reconstruction (DEMER, MAIL, GAIL, SUP; 1 seed)
    python train.py toy --preset paper       # the same on 3 seeds
    python train.py toy --method demer --algo ppo --iterations 50 --seed 3
    python train.py driver                   # ride-hailing world: reconstructions, policies, true A/B test
    python train.py driver --preset paper    # larger logs, longer training

Every run writes <out>/<run>/ with metrics.json, figures, TensorBoard runs (tb/) and models (models/).
"python train.py toy --help" and "python train.py driver --help" list each task's flags.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

TASKS = ("toy", "driver")
#: the training options beyond the paper both tasks take (sb3_demer.experiments.settings.TRAINING_OPTIONS)
GROUNDING = ("likelihood_lr", "likelihood_steps", "val_fraction", "bc_warmstart_epochs", "adversarial_updates",
             "platform_min_std", "replay_fraction", "random_starts", "terminal_at_end", "act_a_margin",
             "gradient_penalty", "disc_all_rollouts")
PRESETS = {"toy": ("default", "paper", "tiny"), "driver": ("quick", "paper", "tiny")}
#: settings both tasks take, by their config field names
SHARED = ("iterations", "n_generator_steps", "n_envs", "out_dir", "run_name", "workers", *GROUNDING)
TOY_ONLY = ("eval_every", "reward_form", "disc_learning_rate", "sub_sampling_factor", "act_b_margin")
DRIVER_ONLY = ("policy_timesteps", "policy_space", "ensemble_size", "worlds_from", "policy_warm_start")


def _integer(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, found {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, found {value}")
        return value

    return parse


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, found {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, found {text}")
    return value


def _shared_flags() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("reconstruction")
    g.add_argument("--method", default=["all"], nargs="+", choices=("all", "demer", "mail", "gail", "sup"),
                   help="reconstruction method(s); all = DEMER, MAIL, GAIL and SUP (default: all)")
    g.add_argument("--algo", default=None, choices=("trpo", "ppo", "a2c"), help="SB3 algorithm of the agents (trpo)")
    g.add_argument("--iterations", type=_integer(1), default=None,
                   help="iterations per reconstruction (K generator steps of every agent + 1 discriminator step)")
    g.add_argument("--K", type=_integer(1), default=None, dest="n_generator_steps",
                   help="generator steps per discriminator step (3)")
    g.add_argument("--N", type=_integer(1), default=None, dest="n_envs", help="trajectories per generator step")
    g = p.add_argument_group("likelihood grounding (adversarial methods; off by default)")
    g.add_argument("--likelihood-lr", type=_non_negative, default=None, dest="likelihood_lr",
                   help="weight of the likelihood term (0: the paper's algorithm)")
    g.add_argument("--likelihood-steps", type=_integer(1), default=None, dest="likelihood_steps",
                   help="likelihood steps after each policy update (1)")
    g.add_argument("--val-fraction", type=float, default=None, dest="val_fraction",
                   help="held-out share of episodes to keep the best iterate (0: the last iterate)")
    g.add_argument("--bc-warmstart", type=_integer(0), default=None, dest="bc_warmstart_epochs",
                   help="epochs of the marginal-likelihood warm start (0)")
    g.add_argument("--likelihood-only", action="store_const", const=False, default=None, dest="adversarial_updates",
                   help="train by the likelihood term alone, no policy-gradient update (an ablation)")
    g = p.add_argument_group("more training options (adversarial methods; off by default)")
    g.add_argument("--platform-min-std", type=_non_negative, default=None, dest="platform_min_std",
                   help="floor on pi_a's standard deviation in normalised units (0: none)")
    g.add_argument("--replay-fraction", type=float, default=None, dest="replay_fraction",
                   help="share of the response agent's trajectories that replay the logged programs (0)")
    g.add_argument("--random-starts", action="store_const", const=True, default=None, dest="random_starts",
                   help="simulations start at random logged steps, not only at the episodes' first ones")
    g.add_argument("--terminal-at-end", action="store_const", const=True, default=None, dest="terminal_at_end",
                   help="the episodes' last step is terminal (no value bootstrap)")
    g.add_argument("--act-a-margin", type=_non_negative, default=None, dest="act_a_margin",
                   help="widen pi_a's training box by this fraction of the logged range on each side (0)")
    g.add_argument("--gradient-penalty", type=_non_negative, default=None, dest="gradient_penalty",
                   help="weight of the discriminator's gradient penalty (0: none)")
    g.add_argument("--disc-all-rollouts", action="store_const", const=True, default=None, dest="disc_all_rollouts",
                   help="the discriminator learns from all K rollouts since its last step, not only the last")
    g = p.add_argument_group("run")
    g.add_argument("--out", default=None, dest="out_dir", help="output folder (default: logs)")
    g.add_argument("--run-name", default=None, dest="run_name", help="run folder name")
    g.add_argument("--workers", type=_integer(1), default=None, help="trainings at once in separate processes (2)")
    g.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return p


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="task", metavar="{toy,driver}", required=True)
    shared = _shared_flags()

    toy = sub.add_parser("toy", parents=[shared], help="the paper's artificial world (the default task)",
                         description="Reconstruct the paper's artificial world (section 5.1) and compare the "
                                     "methods' policy functions with the known rules.")
    toy.add_argument("--preset", default="default", choices=PRESETS["toy"],
                     help="default (1 seed x 200 iterations), paper (3 seeds), tiny (a smoke run)")
    toy.add_argument("--seed", type=int, nargs="+", default=None, dest="seeds", help="training seed(s)")
    toy.add_argument("--timesteps", type=_integer(1), default=None,
                     help="simulated steps per run, all agents together (overrides --iterations)")
    toy.add_argument("--eval-every", type=_integer(1), default=None, dest="eval_every",
                     help="iterations between evaluations")
    toy.add_argument("--act-b-margin", type=_non_negative, default=None, dest="act_b_margin",
                     help="widen every method's a_d box by this fraction of the logged range on each side (0.1)")
    toy.add_argument("--reward-form", default=None, dest="reward_form", choices=("softplus", "logit"),
                     help="discriminator reward: -log(1 - D) (softplus, the paper's) or log D - log(1 - D) (logit)")
    toy.add_argument("--disc-lr", type=float, default=None, dest="disc_learning_rate",
                     help="Adam learning rate of the discriminator (1e-3)")
    toy.add_argument("--sub-sampling-factor", type=_integer(1), default=None, dest="sub_sampling_factor",
                     help="TRPO: Fisher-vector products on every k-th sample of a batch (1: all)")

    drv = sub.add_parser("driver", parents=[shared], help="the ride-hailing world: worlds, policies, true A/B test",
                         description="Reconstruct a ground-truth ride-hailing world from its logs, train a platform "
                                     "policy in every reconstruction and A/B-test them in the true world.")
    drv.add_argument("--preset", default="quick", choices=PRESETS["driver"],
                     help="quick (the default, under 20 min), paper (larger logs, longer training), tiny")
    drv.add_argument("--seed", type=int, default=None, help="seed of the reconstructions, policies and evaluations")
    drv.add_argument("--policy-timesteps", type=_integer(1), default=None, dest="policy_timesteps",
                     help="steps of every platform policy")
    drv.add_argument("--policy-space", default=None, dest="policy_space", choices=("free", "residual"),
                     help="platform policies adjust the logged program by at most twice its exploration noise "
                          "(residual, the default) or act anywhere in the action box (free)")
    drv.add_argument("--policy-warm-start", action="store_const", const=True, default=None, dest="policy_warm_start",
                     help="start every platform policy as the logged one (its actor fitted to the training logs)")
    drv.add_argument("--policy-algo", default=None, dest="policy_algo", choices=("ppo", "trpo", "a2c"),
                     help="SB3 algorithm of every platform policy (ppo)")
    g = drv.add_argument_group("pessimism (ensembles and penalised policies; off by default)")
    g.add_argument("--ensemble", type=_integer(0), default=None, dest="ensemble_size",
                   help="members of the SUP and DEMER ensembles (0: none)")
    g.add_argument("--penalty-coefs", type=_non_negative, nargs="+", default=None, dest="penalty_coefs",
                   help="penalty weights tried for pessimistic policies (needs --ensemble >= 2); the weight is "
                        "chosen by the lower-bound return over the ensemble's members")
    g.add_argument("--penalties", nargs="+", default=None,
                   choices=("ensemble", "discriminator", "support", "behaviour"),
                   help="uncertainties of the pessimistic policies (all four)")
    g.add_argument("--worlds-from", default=None, dest="worlds_from",
                   help="reuse the logs and reconstructions of this finished run folder (same world settings); "
                        "only the platform policies are trained")
    p.task_parsers = {"toy": toy, "driver": drv}  # type: ignore[attr-defined]
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in (*TASKS, "-h", "--help"):
        argv = ["toy", *argv]  # the toy reconstruction is the default task
    args, extra = parser.parse_known_args(argv)
    subparser = parser.task_parsers[args.task]  # type: ignore[attr-defined]
    if extra:  # reported by the task's own parser, naming the task a flag belongs to
        hints = [f"{flag} is a {task} flag" for flag in extra for task, tp in parser.task_parsers.items()
                 if task != args.task and flag.split("=")[0] in tp._option_string_actions]
        subparser.error(f"unrecognized arguments: {' '.join(extra)}" + (f" ({'; '.join(hints)})" if hints else ""))
    try:
        return run_driver_task(args) if args.task == "driver" else run_toy_task(args)
    except ValueError as err:  # a setting refused before any training: a usage error, not a traceback
        if getattr(err, "during_training", False):
            raise
        subparser.error(str(err))
    return 2


def _overrides(args: argparse.Namespace, names: tuple[str, ...]) -> dict:
    out = {k: getattr(args, k) for k in names}
    out["methods"] = None if "all" in args.method else tuple(m.upper() for m in args.method)
    out["algo"] = args.algo.upper() if args.algo else None
    if args.no_progress:
        out["progress_bar"] = False
    return out


def run_toy_task(args: argparse.Namespace) -> int:
    from sb3_demer import DEMER
    from sb3_demer.experiments import toy as toy_exp
    from sb3_demer.worlds import toy as toy_world

    overrides = _overrides(args, (*SHARED, *TOY_ONLY))
    if args.seeds is not None:
        overrides["seeds"] = tuple(args.seeds)
    cfg = toy_exp.make_config(args.preset, **overrides)
    if args.timesteps is not None:
        per_iter = DEMER.iteration_steps(cfg.n_generator_steps, cfg.n_envs, toy_world.HORIZON)
        cfg.iterations = max(1, -(-args.timesteps // per_iter))
    t0 = time.perf_counter()
    run_dir = _train(toy_exp.run_toy, cfg)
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


def run_driver_task(args: argparse.Namespace) -> int:
    from sb3_demer.experiments import driver as driver_exp

    overrides = _overrides(args, (*SHARED, *DRIVER_ONLY))
    overrides.update(policy_algo=args.policy_algo.upper() if args.policy_algo else None, seed=args.seed,
                     penalty_coefs=tuple(args.penalty_coefs) if args.penalty_coefs else None,
                     penalties=tuple(args.penalties) if args.penalties else None)
    cfg = driver_exp.make_config(args.preset, **overrides)
    t0 = time.perf_counter()
    run_dir = _train(driver_exp.run_driver, cfg)
    with open(os.path.join(run_dir, "metrics.json")) as f:
        metrics = json.load(f)
    print(driver_exp.returns_markdown(metrics["evaluation"]))
    for key, t in {**metrics["targets"], **metrics.get("penalty_targets", {})}.items():
        print(f"target {key} ({t['target']}): {'met' if t['met'] else 'NOT met'} -> {t['value']}")
    print(f"\nrun folder : {run_dir}  ({time.perf_counter() - t0:.0f} s)")
    print(f"report     : {os.path.join(run_dir, 'report.md')}")
    print(f"tensorboard: tensorboard --logdir {os.path.join(run_dir, 'tb')}")
    return 0


def _train(run: object, cfg: object) -> str:
    """Run an experiment; a ValueError from inside training is not a usage error and keeps its traceback."""
    try:
        return run(cfg)  # type: ignore[operator]
    except ValueError as err:
        err.during_training = True  # type: ignore[attr-defined]
        raise


if __name__ == "__main__":
    sys.exit(main())
