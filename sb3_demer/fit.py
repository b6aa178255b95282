"""Your own logs in one command: rebuild a world from long-format logs with a named recipe, train a platform policy
in it, certify that policy against the logged one and write a report.

``python train.py fit`` runs :func:`run_fit`:

.. code-block:: bash

    python train.py fit logs.parquet --episode user_id --step day --obs loyalty last_spend --act-a discount \\
        --act-b spend --transition my_shop.py:transition --reward my_shop.py:reward --recipe recommended
    python train.py fit --config examples/shop.toml          # the same keys in a file, one TOML table per section

It writes ``<out>/<run>/``: ``world.zip`` (``ensemble.zip`` for a recipe with an ensemble), ``policy.zip``
(:meth:`~sb3_demer.platform.PlatformPolicy.load`; SB3's ``evaluate_policy`` takes it), ``report.md`` with figures
(the world's held-out fidelity; the policy's value in every world beside the logged policy's, and whether it is
recommended over the logged one: :mod:`sb3_demer.certificate`), ``metrics.json``, ``config.toml`` (the resolved
configuration: ``--config`` on it reruns the job) and TensorBoard runs (``tb/``).

Every option is declared once, as a field of :class:`FitConfig` with its TOML section and its doc; the command
line, the configuration file and the written configuration are derived from those fields.  This module imports no
torch at its top (only :mod:`sb3_demer.config` and :mod:`sb3_demer.options`), so ``train.py --help`` stays fast.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from typing import Any

from sb3_demer.config import AdversarialConfig
from sb3_demer.options import derive, load_callable, option


def _opt(section: str, doc: str, default: Any = dataclasses.MISSING) -> Any:
    """A :class:`FitConfig` field: its TOML section and its one-line doc (the command line's help)."""
    return option(default, doc, section=section)


@dataclass
class FitConfig:
    """The settings of ``train.py fit``; each field's metadata holds its TOML section and doc."""

    logs: str = _opt("data", "the logs: a parquet or CSV file in long format, one row per episode and step")
    episode: str = _opt("data", "column of the episode id (a user, a driver, a session)")
    step: str = _opt("data", "column of the step within an episode (sortable)")
    obs: list[str] = _opt("data", "columns of the platform's observation o_A")
    act_a: list[str] = _opt("data", "columns of the platform's action a_A")
    act_b: list[str] = _opt("data", "columns of the response a_B")
    transition: str = _opt("model", "the known transition (obs, act_a, act_b) -> next obs, batched: MODULE:NAME, a "
                                    "module path or a .py file, a colon and the callable's name (it may carry a "
                                    "terminal rule)")
    reward: str = _opt("model", "the platform's reward (obs, act_a, act_b) -> (n,), batched: MODULE:NAME")
    recipe: str = _opt("recipe", "the named recipe (sb3_demer/recipes.py)", "recommended")
    members: int | None = _opt("recipe", "worlds in the ensemble (default: the recipe's; 1: one world)", None)
    epochs: int = _opt("recipe", "epoch budget of the likelihood trainer and SUP (they stop early)", 200)
    iterations: int = _opt("recipe", "iterations of the adversarial trainer (the paper and grounded recipes)", 100)
    n_envs: int = derive(AdversarialConfig, "n_envs", 100, section="recipe")
    policy_timesteps: int | None = _opt("recipe", "environment steps of the platform policy (default: the "
                                                  "recipe's)", None)
    out: str = _opt("run", "output folder", "logs")
    run_name: str | None = _opt("run", "run folder name (default fit__<recipe>__<time>)", None)
    seed: int = _opt("run", "seed of the split, the worlds, the policy and the certificate", 0)
    test_fraction: float = _opt("run", "share of the episodes held out for the report and the certificate", 0.2)
    progress_bar: bool = _opt("run", "show progress bars", True)

    @classmethod
    def sections(cls) -> dict[str, list[str]]:
        """The TOML tables and the fields each holds."""
        out: dict[str, list[str]] = {}
        for f in dataclasses.fields(cls):
            out.setdefault(f.metadata["section"], []).append(f.name)
        return out

    @classmethod
    def from_toml(cls, path: str, overrides: dict[str, Any] | None = None) -> FitConfig:
        """Read a configuration file (one table per section), then apply ``overrides`` (``None`` values ignored).
        Relative paths in it (``logs``, a ``.py`` in ``transition`` / ``reward``) are read from the file's folder."""
        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            import tomli as tomllib

        if not os.path.exists(path):
            raise ValueError(f"config: no such file {path!r}")
        try:
            with open(path, "rb") as f:
                raw = tomllib.load(f)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"config: {path} is not valid TOML ({err})") from None
        sections, values = cls.sections(), {}
        for table, entries in raw.items():
            if table not in sections or not isinstance(entries, dict):
                raise ValueError(f"config: expected the tables {sorted(sections)}, found [{table}] in {path}")
            unknown = sorted(set(entries) - set(sections[table]))
            if unknown:
                raise ValueError(f"config: unknown key(s) {unknown} in [{table}] of {path} (expected some of "
                                 f"{sections[table]})")
            values.update(entries)
        base = os.path.dirname(os.path.abspath(path))
        for key in ("logs",):
            if key in values and not os.path.isabs(values[key]):
                values[key] = os.path.join(base, values[key])
        for key in ("transition", "reward"):
            if key in values and ".py:" in values[key] and not os.path.isabs(values[key]):
                values[key] = os.path.join(base, values[key])
        values.update({k: v for k, v in (overrides or {}).items() if v is not None})
        return cls.from_dict(values, path)

    @classmethod
    def from_dict(cls, values: dict[str, Any], where: str = "the command line") -> FitConfig:
        """A configuration from field values, naming every missing one."""
        required = [f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        missing = [name for name in required if values.get(name) is None]
        if missing:
            raise ValueError(f"{', '.join(missing)}: required, missing from {where}")
        cfg = cls(**{k: v for k, v in values.items() if v is not None})
        for name in ("obs", "act_a", "act_b"):
            cols = getattr(cfg, name)
            if isinstance(cols, str):
                setattr(cfg, name, [cols])
        return cfg

    def to_toml(self) -> str:
        """The configuration as TOML, one table per section (what ``config.toml`` in the run folder holds)."""
        lines: list[str] = []
        for table, names in self.sections().items():
            lines.append(f"[{table}]")
            for name in names:
                value = getattr(self, name)
                if value is not None:
                    lines.append(f"{name} = {_toml_value(value)}")
            lines.append("")
        return "\n".join(lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))  # a basic TOML string: JSON's escapes are TOML's


# ---------------------------------------------------------------------------------------------------- checks
def read_logs(cfg: FitConfig) -> Any:
    """The logs as a :class:`~sb3_demer.data.TrajectoryDataset`, every column checked by name first."""
    import pandas as pd

    from sb3_demer.data import TrajectoryDataset

    if not os.path.exists(cfg.logs):
        raise ValueError(f"logs: no such file {cfg.logs!r}")
    kind = os.path.splitext(cfg.logs)[1].lower()
    if kind not in (".parquet", ".pq", ".csv"):
        raise ValueError(f"logs: expected a .parquet or .csv file, found {cfg.logs!r}")
    try:
        df = pd.read_csv(cfg.logs) if kind == ".csv" else pd.read_parquet(cfg.logs)
    except Exception as err:  # noqa: BLE001 - an unreadable file is a usage error
        raise ValueError(f"logs: cannot read {cfg.logs!r} ({err})") from None
    for flag, cols in (("episode", [cfg.episode]), ("step", [cfg.step]), ("obs", cfg.obs), ("act_a", cfg.act_a),
                       ("act_b", cfg.act_b)):
        for col in cols:
            if col not in df.columns:
                raise ValueError(f"--{flag.replace('_', '-')}: column {col!r} is not in {cfg.logs} (its columns: "
                                 f"{list(df.columns)})")
    return TrajectoryDataset.from_dataframe(df, episode=cfg.episode, step=cfg.step, obs=cfg.obs, act_a=cfg.act_a,
                                            act_b=cfg.act_b)


def check_on_logs(data: Any, transition: Any, reward: Any, cfg: FitConfig) -> None:
    """Run the transition and the reward on the logs' first rows; a failure or a wrong shape is a usage error."""
    import numpy as np

    obs, act_a, act_b = (x[:8] for x in data.flat())
    n = obs.shape[0]
    for what, fn, expected in (("transition", transition, (n, obs.shape[1])), ("reward", reward, (n,))):
        try:
            out = np.asarray(fn(obs.copy(), act_a.copy(), act_b.copy()), np.float64)
        except Exception as err:  # noqa: BLE001 - the user's function failing on their logs is a usage error
            raise ValueError(f"{what}: {getattr(cfg, what)} fails on the logs' first {n} rows "
                             f"({type(err).__name__}: {err})") from None
        if out.shape != expected or not np.isfinite(out).all():
            raise ValueError(f"{what}: {getattr(cfg, what)} on the logs' first {n} rows: expected finite values of "
                             f"shape {expected}, found shape {out.shape}")


# ---------------------------------------------------------------------------------------------------- the job
@dataclass
class CheckedJob:
    """What :func:`check_fit` read and verified: the recipe, the callables, the logs and their two parts."""

    recipe: Any
    members: int
    transition: Any
    reward: Any
    data: Any
    train: Any
    test: Any


def check_fit(cfg: FitConfig) -> CheckedJob:
    """Every input of the job checked before any training: settings, the two callables, the logs' columns, the
    callables on the logs' first rows (a ``ValueError`` naming the culprit)."""
    from sb3_demer.recipes import get_recipe

    recipe = get_recipe(cfg.recipe)
    members = recipe.ensemble if cfg.members is None else int(cfg.members)
    if members < 1 or cfg.epochs < 1 or cfg.iterations < 1 or cfg.n_envs < 1:
        raise ValueError(f"members, epochs, iterations, n_envs: expected >= 1, found {members}, {cfg.epochs}, "
                         f"{cfg.iterations}, {cfg.n_envs}")
    if not 0.0 < cfg.test_fraction < 1.0:
        raise ValueError(f"test_fraction: expected a share in (0, 1), found {cfg.test_fraction}")
    transition, reward = load_callable(cfg.transition, "transition"), load_callable(cfg.reward, "reward")
    data = read_logs(cfg)
    check_on_logs(data, transition, reward, cfg)
    train, test = data.split(test_fraction=cfg.test_fraction, seed=cfg.seed)
    return CheckedJob(recipe, members, transition, reward, data, train, test)


def run_fit(cfg: FitConfig, job: CheckedJob | None = None) -> str:
    """The whole job (the module docstring); returns the run folder.

    :param job: the inputs :func:`check_fit` verified (``None``: checked here first)
    """
    import numpy as np
    import torch as th

    from sb3_demer.certificate import Certifier
    from sb3_demer.confounding import confounding_test
    from sb3_demer.ensemble import Ensemble
    from sb3_demer.evaluation.metrics import episode_outcomes, fidelity_report
    from sb3_demer.methods import METHODS
    from sb3_demer.platform import train_platform_policy

    job = check_fit(cfg) if job is None else job
    recipe, members, transition, reward, train, test = (job.recipe, job.members, job.transition, job.reward,
                                                        job.train, job.test)
    run_name = cfg.run_name or f"fit__{recipe.name}__{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = os.path.join(cfg.out, run_name)
    tb = os.path.join(run_dir, "tb")
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.toml"), "w") as f:
        f.write(cfg.to_toml())
    th.set_num_threads(1)
    t0 = time.perf_counter()

    # the world (or the ensemble of worlds)
    cls = METHODS[recipe.method]
    kwargs = recipe.world_kwargs(cls)
    likelihood = recipe.method == "SUP" or kwargs.get("trainer") == "likelihood"
    if not likelihood:
        kwargs["n_envs"] = cfg.n_envs
    per_epoch = train.n_steps if likelihood else cls.iteration_steps(3, cfg.n_envs, train.horizon)
    budget = (cfg.epochs if likelihood else cfg.iterations) * per_epoch
    if members > 1:
        world: Any = Ensemble(recipe.method, train, transition, n_members=members, seed=cfg.seed,
                              tensorboard_log=tb, **kwargs)
        world.learn(budget, progress_bar=cfg.progress_bar)
        world.save(os.path.join(run_dir, "ensemble.zip"))
        worlds = list(world.members)
    else:
        world = cls(train, transition, seed=cfg.seed, tensorboard_log=tb, **kwargs)
        world.learn(budget, progress_bar=cfg.progress_bar)
        world.save(os.path.join(run_dir, "world.zip"))
        worlds = [world]
    world_seconds = time.perf_counter() - t0

    # how good is the world, on the held-out episodes
    indicators = {col: i for i, col in enumerate(cfg.act_b)}
    named = {f"member {i}": w for i, w in enumerate(worlds)} if members > 1 else {"world": world}
    fidelity = fidelity_report(named, train, test, transition, indicators,
                               os.path.join(run_dir, "fidelity"), n_samples=32, seed=cfg.seed)

    # a policy trained in it, and the certificate
    policy_cfg = {**recipe.policy}
    if cfg.policy_timesteps is not None:
        policy_cfg["total_timesteps"] = int(cfg.policy_timesteps)
    obs, act_a, _ = train.flat()
    # the confounding test needs no held-out data (it cross-fits itself): all the logs, for its power
    confounding = confounding_test(job.data, seed=cfg.seed)
    certifier = Certifier(test, worlds, reward, transition, confounding=confounding, seed=cfg.seed)
    candidates = {}
    for coef in policy_cfg.get("support_coefs", (0.0,)):  # one policy per weight of the support penalty
        venv = world.make_vec_env(64, reward, transition, seed=cfg.seed,
                                  penalty=certifier.behaviour if coef else None, penalty_coef=float(coef))
        candidates[float(coef)] = train_platform_policy(
            venv, policy_cfg.get("algo", "PPO"), policy_cfg.get("total_timesteps", 100_000), seed=cfg.seed,
            tensorboard_log=tb, tb_log_name=f"policy_support{coef:g}", progress_bar=cfg.progress_bar,
            warm_start=(obs, act_a) if policy_cfg.get("warm_start") else None,
            certify=certifier if recipe.certify else None)
    # the weight is chosen without any truth: the highest certified return (the first weight without a certificate)
    chosen = max(candidates, key=lambda c: -np.inf if candidates[c].certificate is None or
                 candidates[c].certificate["certified_value"] is None else candidates[c].certificate["certified_value"])
    policy = candidates[chosen]
    selection = {f"{c:g}": None if p.certificate is None else
                 {k: p.certificate[k] for k in ("deploy", "certified_value")} for c, p in candidates.items()}
    policy.save(os.path.join(run_dir, "policy.zip"))

    # the policy's value in every world beside the logged policy's (replayed) and the logs' own
    logged = certifier.logged_value  # the logged return from the held-out logs
    values = []
    for i, (w, replayed) in enumerate(zip(worlds, certifier.replayed, strict=True)):  # the certifier's replays
        out = episode_outcomes(w, policy, reward, test.obs[:, 0], test.lengths, transition, seed=cfg.seed)
        values.append({"world": f"member {i}" if members > 1 else "world", "policy": float(out["returns"].mean()),
                       "logged_replayed": float(replayed.mean())})
    metrics = {"config": dataclasses.asdict(cfg), "recipe": dataclasses.asdict(recipe),
               "data": {"train": repr(train), "test": repr(test)}, "world_seconds": world_seconds,
               "fidelity": fidelity, "logged_value": logged, "values": values,
               "certificate": policy.certificate, "support_coef": chosen, "candidates": selection,
               "wall_seconds": time.perf_counter() - t0}
    with open(os.path.join(run_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2, default=float)
    figure = _value_figure(values, logged, run_dir)
    with open(os.path.join(run_dir, "report.md"), "w") as f:
        f.write(report_markdown(metrics, figure))
    return run_dir


def _value_figure(values: list[dict[str, Any]], logged: dict[str, float], run_dir: str) -> str:
    """The policy's and the replayed logged policy's value per world, the logs' own value as a band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 3.2))
    x = np.arange(len(values))
    ax.bar(x - 0.2, [v["policy"] for v in values], 0.4, label="new policy")
    ax.bar(x + 0.2, [v["logged_replayed"] for v in values], 0.4, label="logged actions replayed")
    ax.axhspan(logged["ci_low"], logged["ci_high"], color="k", alpha=0.15, label="logged return (logs, 95%)")
    ax.set_xticks(x, [v["world"] for v in values])
    ax.set_ylabel("return per episode")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = os.path.join(run_dir, "policy_values.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return os.path.basename(path)


def _selection_line(metrics: dict[str, Any]) -> str:
    """How the policy was chosen among the support penalty's weights."""
    cells = []
    for coef, v in metrics["candidates"].items():
        value = None if v is None else v["certified_value"]
        cells.append(f"weight {coef}: {'—' if value is None else f'{value:.4g}'}")
    return (f"One policy per weight of the support penalty (the certificate's model of the logged policy); the one "
            f"with the highest certified return is chosen, without any truth: weight {metrics['support_coef']:g} "
            f"({', '.join(cells)}).")


def report_markdown(metrics: dict[str, Any], figure: str) -> str:
    """The run's ``report.md``."""
    from sb3_demer.confounding import ConfoundingTest
    from sb3_demer.evaluation.metrics import fidelity_markdown
    from sb3_demer.recipes import Recipe

    cfg, cert, logged = metrics["config"], metrics["certificate"], metrics["logged_value"]
    recipe = Recipe(**metrics["recipe"])
    verdict = "no certificate (the recipe has none)" if cert is None else \
        ("**yes**" if cert["deploy"] else "**no**: keep the logged policy") + f". {cert['reason']}"
    lines = [f"# fit: {os.path.basename(cfg['logs'])} with the {recipe.name} recipe", "",
             recipe.describe(), "", f"Training logs: {metrics['data']['train']}; held out: {metrics['data']['test']}. "
             f"World fitted in {metrics['world_seconds']:.0f} s, whole run {metrics['wall_seconds']:.0f} s.", "",
             "## Is the new policy recommended over the logged one?", "", verdict, "",
             *([] if cert is None else [f"The logs' confounding test: {ConfoundingTest(**cert['confounding'])}.", ""]),
             _selection_line(metrics), "",
             f"Logged return per episode, from the held-out logs: {logged['mean']:.4g} "
             f"[{logged['ci_low']:.4g}, {logged['ci_high']:.4g}].", "",
             "| world | new policy | logged actions replayed |", "|---|---|---|"]
    lines += [f"| {v['world']} | {v['policy']:.4g} | {v['logged_replayed']:.4g} |" for v in metrics["values"]]
    spread = [v["policy"] for v in metrics["values"]]
    lines += ["", f"The new policy's predicted return over the worlds: {min(spread):.4g} to {max(spread):.4g}.", "",
              f"![policy values]({figure})", "", "## How good is the world (held-out episodes)", "",
              fidelity_markdown(metrics["fidelity"], list(cfg["act_b"])).replace("### ", "### World: "),
              "Figures: [fidelity/](fidelity/report.md)."]
    return "\n".join(lines) + "\n"


__all__ = ["CheckedJob", "FitConfig", "check_fit", "check_on_logs", "load_callable", "read_logs",
           "report_markdown", "run_fit"]
