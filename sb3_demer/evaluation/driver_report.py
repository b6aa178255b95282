"""The driver experiment's ``report.md``: its tables in markdown, from the run's ``metrics.json`` alone."""

from __future__ import annotations

from typing import Any

from sb3_demer.evaluation.ab_test import ab_markdown
from sb3_demer.evaluation.counterfactual import dose_response_markdown
from sb3_demer.evaluation.metrics import fidelity_markdown


def returns_markdown(evaluation: dict[str, Any]) -> str:
    """Policies (columns) x worlds (rows): mean 14-day platform return, then oracle share and ranking agreement."""
    pols = list(evaluation["true_returns"])
    lines = ["| world \\ policy trained in | " + " | ".join(pols) + " | Spearman vs true |",
             "|---|" + "---|" * (len(pols) + 1)]
    for ev, r in evaluation["sim_returns"].items():
        lines.append(f"| {ev} | " + " | ".join(f"{r[p]:.2f}" for p in pols) +
                     f" | {evaluation['ranking_spearman'][ev]:.3f} |")
    lines.append("| **true world (A/B population)** | " + " | ".join(f"**{evaluation['true_returns'][p]:.2f}**"
                                                                     for p in pols) + " | 1 |")
    lines += ["", "| policy trained in | share of the oracle's true gain over the logged policy |", "|---|---|"]
    lines += [f"| {p} | {'undefined (the oracle does not beat the logged policy)' if s is None else f'{s:.1%}'} |"
              for p, s in evaluation["oracle_share"].items()]
    return "\n".join(lines) + "\n"


def report_markdown(metrics: dict[str, Any], dim_names: dict[str, str], truth: str) -> str:
    """The run's ``report.md``: fidelity tables, policy returns, A/B tests, targets and figures.

    :param dim_names: names of the program dimensions in the dose-response table
    :param truth: the true world's name among the dose-response worlds
    """
    ev = metrics["evaluation"]
    cfg = metrics["config"]
    lines = [f"# Driver program recommendation: {cfg['preset']} preset", "",
             f"Logs: train {metrics['data']['train']}; test {metrics['data']['test']}. Reconstructions: "
             f"{cfg['iterations']} iterations of {cfg['algo']} (N={cfg['n_envs']}, K={cfg['n_generator_steps']}); "
             f"platform policies: {cfg['policy_algo']}, {cfg['policy_timesteps']} steps in every world, "
             f"{cfg['policy_space']} actions. "
             f"Wall time {metrics['wall_seconds'] / 60:.1f} min.", "",
             "## Fidelity of the reconstructions (training logs -> test logs)", "",
             fidelity_markdown(metrics["fidelity"], ["fos", "hours", "tdi"]),
             "## Platform policies: mean 14-day platform return (FOs - 0.1 x bonus paid) per driver", "",
             returns_markdown(ev),
             "Mean absolute relative error of each world's predicted returns (the six policies): "
             + ", ".join(f"{w} {100 * e['mean_abs_relative_error']:.1f}%" for w, e in ev["return_errors"].items()),
             "",
             "## Counterfactual fidelity: the logged program shifted across the residual range (test-log states)", "",
             dose_response_markdown(metrics["counterfactual"], dim_names, truth),
             f"## A/B tests in the true world ({ev['n_true_drivers']} drivers, test period)", "",
             ab_markdown(ev["ab_test"]),
             ]
    if metrics.get("penalty_selection"):
        lines += ["## Pessimistic policies: the penalty weight chosen on the ensemble's members", "",
                  penalty_markdown(metrics["penalty_selection"], ev), ""]
    if metrics.get("counterfactual", {}).get("uncertainty_ranking"):
        lines += ["Spearman between each uncertainty and its world's absolute reward error over the dose-response "
                  "grid (dimension x offset x city): " + ", ".join(
                      f"{k} {v['spearman']:.3f}" for k, v in metrics["counterfactual"]["uncertainty_ranking"].items()),
                  ""]
    lines += _targets_markdown("Targets (DEMER)", metrics["targets"])
    if metrics.get("penalty_targets"):
        lines += _targets_markdown("Targets (pessimism)", metrics["penalty_targets"])
    lines += ["## Figures", ""] + [f"![{f}]({f})" for f in metrics["figures"]]
    return "\n".join(lines) + "\n"


def _targets_markdown(title: str, targets: dict[str, Any]) -> list[str]:
    lines = [f"## {title}", "", "| target | goal | measured | met |", "|---|---|---|---|"]
    for key, t in targets.items():
        value = t["value"]
        shown = (f"{value:.3f}" if isinstance(value, float) else
                 ", ".join(f"{k} {'n/a' if v is None else f'{v:.3f}'}" for k, v in value.items())
                 if isinstance(value, dict) else str(value))
        lines.append(f"| {key} | {t['target']} | {shown} | {'yes' if t['met'] else 'no'} |")
    return lines + [""]


def penalty_markdown(selection: dict[str, Any], evaluation: dict[str, Any]) -> str:
    """Per penalised world: every candidate weight's lower-bound return over the members (what chose it) and its
    true return (measured afterwards, not used to choose), and the overrating of each policy by its own world."""
    lines = ["| policy | weight | lower bound over members | members' returns | true return | chosen |",
             "|---|---|---|---|---|---|"]
    for name, rec in selection.items():
        for coef, c in rec["candidates"].items():
            mark = "**yes**" if float(coef) == rec["chosen_coef"] else ""
            lines.append(f"| {name} | {coef} | {c['lower_bound']:.2f} | "
                         + " / ".join(f"{v:.2f}" for v in c["returns"]) + f" | {c['true_return']:.2f} | {mark} |")
    lines += ["", "| policy | its own world | simulated return | true return | overrating |", "|---|---|---|---|---|"]
    lines += [f"| {p} | {o['world']} | {o['simulated']:.2f} | {o['true']:.2f} | {o['relative']:+.1%} |"
              for p, o in evaluation.get("overrating", {}).items()]
    return "\n".join(lines)
