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
#: the experiment behind each experiment task: its module under sb3_demer.experiments and its settings class, whose
#: fields with a command-line group become the task's flags (sb3_demer.options.add_flags)
EXPERIMENTS = {"toy": "ToyConfig", "driver": "DriverConfig", "sessions": "SessionsConfig",
               "recommender": "RecommenderConfig"}
#: each task's line in the task list, and the description of its --help
TASK_HELP = {
    "toy": ("the paper's artificial world (the default task)",
            "Reconstruct the paper's artificial world (section 5.1) and compare the methods' policy functions with the "
            "known rules."),
    "driver": ("the ride-hailing world: worlds, policies, true A/B test",
               "Reconstruct a ground-truth ride-hailing world from its logs, train a platform policy in every "
               "reconstruction and A/B-test them in the true world."),
    "sessions": ("click logs with discrete actions: worlds, policies, A/B test",
                 "Reconstruct a ground-truth recommendation world from click logs (an item out of five, clicked and "
                 "left as booleans; sessions end when the user leaves), train a recommender in every reconstruction "
                 "and A/B-test them in the true world."),
    "recommender": ("a logged policy that read the users' hidden interest: worlds, policies, the truth",
                    "Reconstruct a recommender whose logged policy focused slates on the users' hidden interest part "
                    "of the time (confounding), train a platform policy in every reconstruction and evaluate it in "
                    "the true world beside the logged policy, random scores, a heuristic and an oracle."),
    "sweep": ("many trainings as Ray Tune trials: seeds, ensembles, searches ([ray] extra)",
              "Train one method many times as Ray Tune trials, over seeds, ensemble members and a search space, on "
              "this machine or a Ray cluster; every trial reports a held-out fidelity score (val_nll) and "
              "checkpoints. Needs the [ray] extra."),
    "fit": ("your own logs: a world, a policy, its certificate, a report", None),
}
def _settings(task: str) -> tuple[object, type]:
    """An experiment task's module and settings class (imports the experiment: torch)."""
    import importlib

    exp = importlib.import_module(f"sb3_demer.experiments.{task}")
    return exp, getattr(exp, EXPERIMENTS[task])


def _experiment_parser(sub: argparse._SubParsersAction, task: str) -> argparse.ArgumentParser:
    """An experiment task's flags: one per field of its settings with a command-line group, the field's doc as its
    help, and the method, recipe and preset choices."""
    import dataclasses

    from sb3_demer.experiments.settings import VARIANTS, experiment_methods
    from sb3_demer.options import add_flags, cli_help, field_of
    from sb3_demer.recipes import RECIPES

    exp, cls = _settings(task)
    help_, description = TASK_HELP[task]
    tp = sub.add_parser(task, allow_abbrev=False, help=help_, description=description)
    groups = {"reconstruction": tp.add_argument_group("reconstruction")}
    g = groups["reconstruction"]
    methods = [m.lower() for m in experiment_methods()]
    g.add_argument("--method", default=["all"], nargs="+", choices=("all", *methods),
                   help=cli_help(field_of(cls, "methods").metadata["doc"]) + "; all: the task's default set ("
                   + " ".join(m.lower() for m in field_of(cls, "methods").default) + "); "
                   + "; ".join(f"{name.lower()}: {v.doc}" for name, v in VARIANTS.items()))
    g.add_argument("--recipe", default=None, choices=sorted(RECIPES),
                   help="a named recipe's world settings (sb3_demer/recipes.py; the flags below win over it)")
    add_flags(tp, cls, groups)  # the other groups in the order of the fields
    experiment = groups.get("experiment") or tp.add_argument_group("experiment")
    preset = field_of(cls, "preset")
    experiment.add_argument("--preset", default=preset.default, choices=tuple(exp.PRESETS),
                            help=f"{cli_help(preset.metadata['doc'])} (default {preset.default})")
    if task == "toy":
        experiment.add_argument("--timesteps", type=_integer(1), default=None,
                                help="simulated steps per run, all agents together (overrides --iterations)")
    tp._action_groups.append(tp._action_groups.pop(tp._action_groups.index(groups["run"])))  # "run" shown last
    tp.set_defaults(settings_fields=[f.name for f in dataclasses.fields(cls) if f.name != "preset"])
    return tp


def _integer(low: int):
    from sb3_demer.options import integer

    return integer(low)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line: every task's flags, or with ``only``, that task's flags alone (the other tasks are listed
    without flags, so that ``--help`` imports no torch: ``only=""``)."""
    p = argparse.ArgumentParser(prog="train.py", description=__doc__, allow_abbrev=False,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="task", metavar="{" + ",".join(TASKS) + "}", required=True)
    parsers = {}
    for task in TASKS:
        if only is not None and task != only:
            parsers[task] = sub.add_parser(task, help=TASK_HELP[task][0], add_help=False)
        elif task in EXPERIMENTS:
            parsers[task] = _experiment_parser(sub, task)
        else:
            parsers[task] = {"sweep": _sweep_parser, "fit": _fit_parser}[task](sub)
    p.task_parsers = parsers  # type: ignore[attr-defined]
    return p


def _fit_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """``fit``'s flags, one per field of ``sb3_demer.fit.FitConfig`` (its doc is the help)."""
    import dataclasses

    from sb3_demer import fit as fit_module
    from sb3_demer.options import cli_help
    from sb3_demer.recipes import RECIPES

    fp = sub.add_parser("fit", allow_abbrev=False, help=TASK_HELP["fit"][0],
                        description=fit_module.__doc__.split("\n\n")[0])
    fp.add_argument("--config", default=None, help="a TOML file with the same keys, one table per section ("
                    + ", ".join(f"[{t}]" for t in fit_module.FitConfig.sections()) + "); the flags given win over it")
    for f in dataclasses.fields(fit_module.FitConfig):
        doc, kind = cli_help(f.metadata["doc"]), str(f.type)
        if f.name == "logs":
            fp.add_argument("logs", nargs="?", default=None, help=doc)
        elif kind == "bool":
            fp.add_argument(f"--no-{f.name.split('_')[0]}", action="store_const", const=False, default=None,
                            dest=f.name, help=f"do not {doc}")
        elif kind.startswith("list"):
            fp.add_argument(f"--{f.name.replace('_', '-')}", nargs="+", default=None, metavar="COL", help=doc)
        else:
            typ = int if "int" in kind else float if "float" in kind else str
            extra = {"choices": sorted(RECIPES)} if f.name == "recipe" else {}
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
    sw = sub.add_parser("sweep", allow_abbrev=False, help=TASK_HELP["sweep"][0], description=TASK_HELP["sweep"][1])
    sw.add_argument("--world", default="toy", choices=("toy", "driver"), help="whose logs to train on (toy)")
    sw.add_argument("--method", default="demer", choices=("demer", "mail", "gail", "sup"), help="method (demer)")
    sw.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds of every configuration (0)")
    sw.add_argument("--iterations", type=_integer(1), default=10, help="iterations (SUP: epochs) per trial (10)")
    from sb3_demer.config import AdversarialConfig
    from sb3_demer.options import cli_help, field_of

    for flag, name, default in (("--N", "n_envs", 100), ("--K", "n_generator_steps", 3)):
        sw.add_argument(flag, type=_integer(1), default=default, dest=name,
                        help=cli_help(field_of(AdversarialConfig, name).metadata["doc"]) + f" ({default})")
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
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and not argv[0].startswith("-") and argv[0] not in TASKS:
        build_parser(only="").error(f"task: expected one of {', '.join(TASKS)}, found {argv[0]!r} (no task runs "
                                    "the toy reconstruction)")
    if not argv or argv[0] not in (*TASKS, "-h", "--help"):
        argv = ["toy", *argv]  # the toy reconstruction is the default task
    parser = build_parser(only=argv[0] if argv[0] in TASKS else "")  # only the task's flags: a fast --help
    args, extra = parser.parse_known_args(argv)
    subparser = parser.task_parsers[args.task]  # type: ignore[attr-defined]
    if extra:  # reported by the task's own parser, naming the task a flag belongs to
        others = build_parser().task_parsers  # type: ignore[attr-defined]
        hints = [f"{flag} is a {task} flag" for flag in extra for task, tp in others.items()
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


def _overrides(args: argparse.Namespace) -> dict:
    """The settings the flags gave (``None``: unset, the preset's), by field name; lists as tuples."""
    from sb3_demer.recipes import RECIPES

    out = {k: tuple(v) if isinstance(v, list) else v for k, v in vars(args).items() if k in args.settings_fields}
    from sb3_demer.experiments.settings import experiment_methods

    canonical = {m.lower(): m for m in experiment_methods()}  # the flag takes them in lower case
    out["methods"] = None if "all" in args.method else tuple(canonical[m] for m in args.method)
    if args.recipe is not None:  # the recipe's world settings where no flag set them
        for key, value in RECIPES[args.recipe].world.items():
            if out.get(key) is None:
                out[key] = value
    return out


def run_toy_task(args: argparse.Namespace) -> int:
    from sb3_demer import DEMER
    from sb3_demer.experiments import toy as toy_exp
    from sb3_demer.worlds import toy as toy_world

    cfg = toy_exp.make_config(args.preset, **_overrides(args))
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

    cfg = driver_exp.make_config(args.preset, **_overrides(args))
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
    return _run_report_task(args, "sessions")


def run_recommender_task(args: argparse.Namespace) -> int:
    return _run_report_task(args, "recommender")


def _run_report_task(args: argparse.Namespace, task: str) -> int:
    """An experiment of ``sb3_demer.experiments.<task>`` with ``make_config`` and ``run_<task>``; prints its report."""
    import importlib

    exp = importlib.import_module(f"sb3_demer.experiments.{task}")
    cfg = exp.make_config(args.preset, **_overrides(args))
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
