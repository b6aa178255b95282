"""Command line of sb3-demer: reconstruct a world from logs and measure the reconstruction.

    python train.py                          # the paper's toy reconstruction (DEMER, MAIL, GAIL, SUP; 1 seed)
    python train.py toy --preset paper       # the same on 3 seeds
    python train.py toy --method demer --algo ppo --iterations 50 --seed 3
    python train.py driver                   # ride-hailing world: reconstructions, policies, true A/B test
    python train.py driver --preset paper    # larger logs, longer training
    python train.py sessions                 # click logs, discrete actions, sessions that end when users leave
    python train.py recommender              # a logged policy that read the users' hidden interest (confounding)
    python train.py sweep --method demer --seeds 0 1 2 --param likelihood_lr=0,1e-3   # Ray Tune trials ([ray])
    python train.py fit --config examples/shop.toml      # your own logs: a world, a policy, its certificate, a report

Every run writes <out>/<run>/ with metrics.json, figures, TensorBoard runs (tb/) and models (models/).
"python train.py <task> --help" lists each task's flags.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

TASKS = ("toy", "driver", "sessions", "recommender", "sweep", "fit")
#: the training options beyond the paper both tasks take: sb3_demer.experiments.settings.TRAINING_OPTIONS, copied so
#: that --help imports nothing heavy (tests/test_driver_experiment.py checks the two agree)
GROUNDING = ("likelihood_lr", "likelihood_steps", "val_fraction", "bc_warmstart_epochs", "adversarial_updates",
             "platform_min_std", "replay_fraction", "random_starts", "terminal_at_end", "act_a_margin",
             "gradient_penalty", "disc_all_rollouts", "trainer")
PRESETS = {"toy": ("default", "paper", "tiny"), "driver": ("quick", "paper", "tiny"), "sessions": ("quick", "tiny"),
           "recommender": ("quick", "paper", "tiny")}
#: settings both tasks take, by their config field names
SHARED = ("iterations", "n_generator_steps", "n_envs", "out_dir", "run_name", "workers", "engine", "address",
          *GROUNDING)
TOY_ONLY = ("eval_every", "reward_form", "disc_learning_rate", "sub_sampling_factor", "act_b_margin")
DRIVER_ONLY = ("policy_timesteps", "policy_space", "ensemble_size", "worlds_from", "policy_warm_start", "hidden")
SESSIONS_ONLY = ("policy_timesteps", "n_users", "absorbing")
RECOMMENDER_ONLY = ("policy_timesteps", "n_users", "confounding", "policy_warm_start")


def _light(name: str):
    """``sb3_demer/<name>.py``, whose top level imports only the standard library, loaded without the package, so
    that ``--help`` imports no torch (the options it declares are read from it, not copied here)."""
    import importlib.util

    key = f"_sb3_demer_light_{name}"
    if key not in sys.modules:
        path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "sb3_demer", f"{name}.py")
        spec = importlib.util.spec_from_file_location(key, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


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
    p = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    g = p.add_argument_group("reconstruction")
    g.add_argument("--method", default=["all"], nargs="+",
                   choices=("all", "demer", "mail", "gail", "sup", "demer-mem", "demer-dc"),
                   help="reconstruction method(s); all = the task's default set; demer-mem = DEMER whose hidden "
                        "confounder observes its previous hidden action (hidden_memory); demer-dc = the deconfounding "
                        "DEMER (a persistent hidden state the logged platform policy reads too; with --likelihood-only)")
    g.add_argument("--recipe", default=None, choices=sorted(_light("recipes").RECIPES),
                   help="a named recipe's world settings (sb3_demer/recipes.py; the flags below win over it)")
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
    g.add_argument("--likelihood-only", action="store_const", const="likelihood", default=None, dest="trainer",
                   help="fit DEMER's, MAIL's and GAIL's networks by maximum marginal likelihood of the logs alone: no "
                        "simulation or discriminator, SUP's epoch budget and early stop (the likelihood trainer)")
    g.add_argument("--no-adversarial-updates", action="store_const", const=False, default=None,
                   dest="adversarial_updates",
                   help="inside Algorithm 1, train by the likelihood term alone, no policy-gradient update (the "
                        "ablation --likelihood-only meant before the likelihood trainer)")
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
    g.add_argument("--engine", default=None, choices=("process", "ray"),
                   help="where the trainings run: worker processes (the default) or Ray tasks (the [ray] extra)")
    g.add_argument("--address", default=None, help="with --engine ray: an existing Ray cluster (default: local)")
    g.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return p


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train.py", description=__doc__, allow_abbrev=False,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="task", metavar="{toy,driver,sessions,recommender,sweep,fit}", required=True)
    shared = _shared_flags()

    toy = sub.add_parser("toy", allow_abbrev=False, parents=[shared], help="the paper's artificial world (the default task)",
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

    drv = sub.add_parser("driver", allow_abbrev=False, parents=[shared], help="the ride-hailing world: worlds, policies, true A/B test",
                         description="Reconstruct a ground-truth ride-hailing world from its logs, train a platform "
                                     "policy in every reconstruction and A/B-test them in the true world.")
    drv.add_argument("--preset", default="quick", choices=PRESETS["driver"],
                     help="quick (the default, under 20 min), paper (larger logs, longer training), tiny")
    drv.add_argument("--seed", type=int, default=None, help="seed of the reconstructions, policies and evaluations")
    drv.add_argument("--hidden", default=None, choices=("daily", "persistent"),
                     help="the true world's hidden pressure: drawn afresh every day (daily, the default world) or "
                          "carried from day to day (persistent: multi-day promotions, a lagged reaction)")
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
    ses = sub.add_parser("sessions", allow_abbrev=False, parents=[shared], help="click logs with discrete actions: worlds, policies, A/B test",
                         description="Reconstruct a ground-truth recommendation world from click logs (an item out "
                                     "of five, clicked and left as booleans; sessions end when the user leaves), "
                                     "train a recommender in every reconstruction and A/B-test them in the true world.")
    ses.add_argument("--preset", default="quick", choices=PRESETS["sessions"], help="quick (the default), tiny")
    ses.add_argument("--seed", type=int, default=None, help="seed of the reconstructions, policies and evaluations")
    ses.add_argument("--users", type=_integer(4), default=None, dest="n_users", help="logged users (3000)")
    ses.add_argument("--policy-timesteps", type=_integer(1), default=None, dest="policy_timesteps",
                     help="steps of every platform policy")
    ses.add_argument("--policy-algo", default=None, dest="policy_algo", choices=("ppo", "trpo", "a2c"),
                     help="SB3 algorithm of every platform policy (ppo)")
    ses.add_argument("--absorbing", action="store_const", const=True, default=None,
                     help="adversarial methods: pad the sessions that end with absorbing states (DAC's remedy for the "
                          "survival bias of the discriminator's positive reward)")
    rec = sub.add_parser("recommender", allow_abbrev=False, parents=[shared],
                         help="a logged policy that read the users' hidden interest: worlds, policies, the truth",
                         description="Reconstruct a recommender whose logged policy focused slates on the users' "
                                     "hidden interest part of the time (confounding), train a platform policy in "
                                     "every reconstruction and evaluate it in the true world beside the logged "
                                     "policy, random scores, a heuristic and an oracle.")
    rec.add_argument("--preset", default="quick", choices=PRESETS["recommender"],
                     help="quick (the default), paper (larger logs, longer policy training), tiny")
    rec.add_argument("--seed", type=int, default=None, help="seed of the reconstructions, policies and evaluations")
    rec.add_argument("--confounding", type=float, default=None,
                     help="the logged policy's probability of focusing on the hidden interest, in [0, 1] (0.2)")
    rec.add_argument("--users", type=_integer(1), default=None, dest="n_users", help="logged users (1000)")
    rec.add_argument("--trainer", default=None, choices=("likelihood", "adversarial"), dest="trainer",
                     help="how DEMER, MAIL and GAIL are trained here (likelihood: maximum marginal likelihood)")
    rec.add_argument("--policy-timesteps", type=_integer(1), default=None, dest="policy_timesteps",
                     help="steps of every platform policy")
    rec.add_argument("--policy-warm-start", action="store_const", const=True, default=None, dest="policy_warm_start",
                     help="start every platform policy as the logged one (its actor fitted to the training logs)")
    rec.add_argument("--policy-algo", default=None, dest="policy_algo", choices=("ppo", "trpo", "a2c"),
                     help="SB3 algorithm of every platform policy (ppo)")
    p.task_parsers = {"toy": toy, "driver": drv, "sessions": ses,  # type: ignore[attr-defined]
                      "recommender": rec, "sweep": _sweep_parser(sub), "fit": _fit_parser(sub)}
    return p


def _fit_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """``fit``'s flags, one per field of ``sb3_demer.fit.FitConfig`` (its doc is the help)."""
    import dataclasses

    fit_module = _light("fit")
    fp = sub.add_parser("fit", allow_abbrev=False, help="your own logs: a world, a policy, its certificate, a report",
                        description=fit_module.__doc__.split("\n\n")[0])
    fp.add_argument("--config", default=None, help="a TOML file with the same keys, one table per section ("
                    + ", ".join(f"[{t}]" for t in fit_module.FitConfig.sections()) + "); the flags given win over it")
    for f in dataclasses.fields(fit_module.FitConfig):
        doc, kind = f.metadata["doc"], str(f.type)
        if f.name == "logs":
            fp.add_argument("logs", nargs="?", default=None, help=doc)
        elif kind == "bool":
            fp.add_argument(f"--no-{f.name.split('_')[0]}", action="store_const", const=False, default=None,
                            dest=f.name, help=f"do not {doc}")
        elif kind.startswith("list"):
            fp.add_argument(f"--{f.name.replace('_', '-')}", nargs="+", default=None, metavar="COL", help=doc)
        else:
            typ = int if "int" in kind else float if "float" in kind else str
            extra = {"choices": sorted(_light("recipes").RECIPES)} if f.name == "recipe" else {}
            fp.add_argument(f"--{f.name.replace('_', '-')}", type=typ, default=None, help=doc, **extra)
    return fp


def run_fit_task(args: argparse.Namespace) -> int:
    import dataclasses

    from sb3_demer.fit import FitConfig, check_fit, run_fit

    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(FitConfig)}
    cfg = FitConfig.from_toml(args.config, values) if args.config else FitConfig.from_dict(values)
    job = check_fit(cfg)  # every bad input is a usage error before any training
    t0 = time.perf_counter()
    run_dir = _train(lambda c: run_fit(c, job), cfg)
    with open(os.path.join(run_dir, "metrics.json")) as f:
        metrics = json.load(f)
    cert = metrics["certificate"]
    if cert is not None:
        print(("recommended over the logged policy: " + ("yes" if cert["deploy"] else "no")) + f" ({cert['reason']})")
    print(f"\nrun folder : {run_dir}  ({time.perf_counter() - t0:.0f} s)")
    print(f"report     : {os.path.join(run_dir, 'report.md')}")
    print(f"policy     : {os.path.join(run_dir, 'policy.zip')}")
    print(f"tensorboard: tensorboard --logdir {os.path.join(run_dir, 'tb')}")
    return 0


def _param(text: str) -> tuple[str, object]:
    """``KEY=V1,V2,...`` (a grid or choice) or ``KEY=loguniform:LOW:HIGH`` / ``uniform:`` / ``randint:`` (sampled)."""
    key, sep, values = text.partition("=")
    if not sep or not key or not values:
        raise argparse.ArgumentTypeError(f"expected KEY=V1,V2,... or KEY=loguniform:LOW:HIGH, found {text!r}")
    kind, _, bounds = values.partition(":")
    if kind in ("loguniform", "uniform", "randint"):
        try:
            low, high = (float(b) for b in bounds.split(":"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {key}={kind}:LOW:HIGH, found {text!r}") from None
        return key, (kind, low, high)

    def parse(v: str) -> object:
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v

    return key, [parse(v) for v in values.split(",")]


def _sweep_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    sw = sub.add_parser("sweep", allow_abbrev=False, help="many trainings as Ray Tune trials: seeds, ensembles, searches ([ray] extra)",
                        description="Train one method many times as Ray Tune trials, over seeds, ensemble members "
                                    "and a search space, on this machine or a Ray cluster; every trial reports a "
                                    "held-out fidelity score (val_nll) and checkpoints. Needs the [ray] extra.")
    sw.add_argument("--world", default="toy", choices=("toy", "driver"), help="whose logs to train on (toy)")
    sw.add_argument("--method", default="demer", choices=("demer", "mail", "gail", "sup"), help="method (demer)")
    sw.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds of every configuration (0)")
    sw.add_argument("--iterations", type=_integer(1), default=10, help="iterations (SUP: epochs) per trial (10)")
    sw.add_argument("--N", type=_integer(1), default=100, dest="n_envs", help="trajectories per generator step (100)")
    sw.add_argument("--K", type=_integer(1), default=3, dest="n_generator_steps", help="K (3)")
    sw.add_argument("--param", type=_param, action="append", default=[], metavar="KEY=VALUES",
                    help="a searched constructor argument: KEY=V1,V2 (grid) or KEY=loguniform:LOW:HIGH, "
                         "uniform:LOW:HIGH, randint:LOW:HIGH (with --search optuna); repeatable")
    sw.add_argument("--search", default="grid", choices=("grid", "optuna"), help="grid (default) or optuna")
    sw.add_argument("--num-samples", type=_integer(1), default=1, dest="num_samples",
                    help="configurations Optuna tries (grid: repeats of the grid) (1)")
    sw.add_argument("--scheduler", default="none", choices=("none", "asha", "median"),
                    help="early stopping on val_nll (none)")
    sw.add_argument("--report-every", type=_integer(1), default=2, dest="report_every",
                    help="iterations between reports and checkpoints (2)")
    sw.add_argument("--ensemble", type=_integer(0), default=0, help="members per configuration and seed (0: none)")
    sw.add_argument("--max-concurrent", type=_integer(1), default=None, dest="max_concurrent_trials",
                    help="trials at once (default: as the CPUs allow)")
    sw.add_argument("--cpus-per-trial", type=float, default=1, dest="cpus_per_trial", help="CPUs per trial (1)")
    sw.add_argument("--address", default=None, help="an existing Ray cluster (default: Ray starts locally)")
    sw.add_argument("--max-failures", type=_integer(0), default=1, dest="max_failures",
                    help="retries of a trial whose worker died, from its last checkpoint (1)")
    sw.add_argument("--out", default="logs", dest="out_dir", help="output folder (logs)")
    sw.add_argument("--run-name", default=None, dest="run_name", help="run folder name")
    return sw


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and not argv[0].startswith("-") and argv[0] not in TASKS:
        parser.error(f"task: expected one of {', '.join(TASKS)}, found {argv[0]!r} (no task runs the toy "
                     "reconstruction)")
    if not argv or argv[0] not in (*TASKS, "-h", "--help"):
        argv = ["toy", *argv]  # the toy reconstruction is the default task
    args, extra = parser.parse_known_args(argv)
    subparser = parser.task_parsers[args.task]  # type: ignore[attr-defined]
    if extra:  # reported by the task's own parser, naming the task a flag belongs to
        hints = [f"{flag} is a {task} flag" for flag in extra for task, tp in parser.task_parsers.items()
                 if task != args.task and flag.split("=")[0] in tp._option_string_actions]
        subparser.error(f"unrecognized arguments: {' '.join(extra)}" + (f" ({'; '.join(hints)})" if hints else ""))
    try:
        run = {"driver": run_driver_task, "sessions": run_sessions_task, "recommender": run_recommender_task,
               "sweep": run_sweep_task, "fit": run_fit_task}.get(args.task, run_toy_task)
        return run(args)
    except (ValueError, ImportError) as err:  # refused before any training: a usage error, not a traceback
        if getattr(err, "during_training", False):
            raise
        subparser.error(str(err))
    return 2


def _overrides(args: argparse.Namespace, names: tuple[str, ...]) -> dict:
    out = {k: getattr(args, k) for k in names}
    out["methods"] = None if "all" in args.method else tuple(m.upper() if "-" not in m else
                                                             "DEMER-" + m.split("-", 1)[1] for m in args.method)
    out["algo"] = args.algo.upper() if args.algo else None
    if args.recipe is not None:  # the recipe's world settings where no flag set them
        for key, value in _light("recipes").RECIPES[args.recipe].world.items():
            if out.get(key) is None:
                out[key] = value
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
    from sb3_demer.evaluation.driver_report import returns_markdown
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
    print(returns_markdown(metrics["evaluation"]))
    for key, t in {**metrics["targets"], **metrics.get("penalty_targets", {})}.items():
        print(f"target {key} ({t['target']}): {'met' if t['met'] else 'NOT met'} -> {t['value']}")
    print(f"\nrun folder : {run_dir}  ({time.perf_counter() - t0:.0f} s)")
    print(f"report     : {os.path.join(run_dir, 'report.md')}")
    print(f"tensorboard: tensorboard --logdir {os.path.join(run_dir, 'tb')}")
    return 0


def sweep_data(world: str) -> tuple[object, object]:
    """The training logs and transition of a world, as its experiment generates them (default settings)."""
    if world == "toy":
        from sb3_demer.worlds import toy as toy_world

        return toy_world.generate_toy_data(1000, seed=0)[0], toy_world.toy_transition
    from sb3_demer import TrajectoryDataset
    from sb3_demer.experiments import driver as driver_exp
    from sb3_demer.worlds import driver as W

    cfg = driver_exp.make_config("quick")
    logs = driver_exp.log_world(cfg).generate_logs("train", seed=cfg.data_seed)
    data = TrajectoryDataset.from_dataframe(logs, episode="driver_id", step="day", obs=list(W.OBS_NAMES),
                                            act_a=list(W.ACT_A_NAMES), act_b=list(W.ACT_B_NAMES))
    return data, W.driver_transition


def run_sweep_task(args: argparse.Namespace) -> int:
    from sb3_demer.methods import METHODS
    from sb3_demer.tune import require_ray, run_sweep

    require_ray()
    from ray import tune as ray_tune

    space = {}
    for key, value in args.param:
        if isinstance(value, tuple):
            kind, low, high = value
            space[key] = getattr(ray_tune, kind)(int(low), int(high)) if kind == "randint" else \
                getattr(ray_tune, kind)(low, high)
        else:
            space[key] = value
    method = args.method.upper()
    data, transition = sweep_data(args.world)
    cls = METHODS[method]
    kwargs = {} if method == "SUP" else {"n_envs": args.n_envs, "n_generator_steps": args.n_generator_steps}
    per_iteration = data.n_steps if method == "SUP" else cls.iteration_steps(args.n_generator_steps, args.n_envs,
                                                                            data.horizon)
    t0 = time.perf_counter()
    # settings are checked before any trial starts; a trial's own failure is reported in the results, not raised
    result = run_sweep(method, data, transition, args.iterations * per_iteration, param_space=space,
                       seeds=tuple(args.seeds), ensemble=args.ensemble, method_kwargs=kwargs,
                       report_every=args.report_every, search=args.search, num_samples=args.num_samples,
                       scheduler=None if args.scheduler == "none" else args.scheduler,
                       max_concurrent_trials=args.max_concurrent_trials, cpus_per_trial=args.cpus_per_trial,
                       address=args.address, max_failures=args.max_failures, out_dir=args.out_dir,
                       run_name=args.run_name)
    print(result.markdown())
    print(f"\nrun folder : {result.run_dir}  ({time.perf_counter() - t0:.0f} s)")
    print(f"tables     : {os.path.join(result.run_dir, 'summary.md')}, trials.csv, results.json")
    print(f"tensorboard: tensorboard --logdir {result.run_dir}")
    return 0


def run_sessions_task(args: argparse.Namespace) -> int:
    return _run_report_task(args, "sessions", SESSIONS_ONLY)


def run_recommender_task(args: argparse.Namespace) -> int:
    return _run_report_task(args, "recommender", RECOMMENDER_ONLY)


def _run_report_task(args: argparse.Namespace, task: str, own: tuple[str, ...]) -> int:
    """An experiment of ``sb3_demer.experiments.<task>`` with ``make_config`` and ``run_<task>``; prints its report."""
    import importlib

    exp = importlib.import_module(f"sb3_demer.experiments.{task}")
    overrides = _overrides(args, (*SHARED, *own))
    overrides.update(policy_algo=args.policy_algo.upper() if args.policy_algo else None, seed=args.seed)
    cfg = exp.make_config(args.preset, **overrides)
    t0 = time.perf_counter()
    run_dir = _train(getattr(exp, f"run_{task}"), cfg)
    with open(os.path.join(run_dir, "report.md")) as f:
        print(f.read())
    print(f"run folder : {run_dir}  ({time.perf_counter() - t0:.0f} s)")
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
