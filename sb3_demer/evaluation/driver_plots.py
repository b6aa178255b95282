"""Figures of the driver experiment: FOs/TDIs trend lines and per-city A/B changes."""

from __future__ import annotations

import os
from typing import Any

import numpy as np


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_trend_figure(fidelity: dict[str, Any], run_dir: str, name: str = "trends.png") -> str:
    """Per-day mean FOs and TDIs of the test logs and of each reconstruction (logged programs replayed)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for ax, key, label in zip(axes, ("fos", "tdi"), ("finished orders (FOs)", "drivers' income (TDIs)"), strict=True):
        first = next(iter(fidelity.values()))["trend"][key]
        days = np.arange(len(first["real_trend"]))
        ax.plot(days, first["real_trend"], "k-o", lw=2, label="test logs")
        for method, res in fidelity.items():
            tr = res["trend"][key]
            ax.plot(days, tr["sim_trend"], "--", label=f"{method} (r={tr['pearson']:.2f})")
        ax.set_xlabel("day of the test period")
        ax.set_ylabel(f"mean {label} per driver")
        ax.legend(fontsize=8)
    path = os.path.join(run_dir, name)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return name


def save_ab_figure(ab: dict[str, Any], run_dir: str, name: str = "ab_test.png") -> str:
    """ΔFOs, ΔTDIs and Δbonus cost (%) with 95% CIs per city and in total, one bar per policy."""
    plt = _plt()
    keys = (("fos", "ΔFOs %"), ("tdi", "ΔTDIs %"), ("bonus", "Δbonus cost %"))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)
    policies = list(ab)
    groups = [*next(iter(ab.values()))["cities"], "Total"]
    width = 0.8 / max(1, len(policies))
    for ax, (key, label) in zip(axes, keys, strict=True):
        for i, p in enumerate(policies):
            rows = [ab[p]["cities"][g][key] if g != "Total" else ab[p]["total"][key] for g in groups]
            y = np.array([r["delta_pct"] for r in rows])
            err = np.array([[r["delta_pct"] - r["ci_low"] for r in rows], [r["ci_high"] - r["delta_pct"] for r in rows]])
            ax.bar(np.arange(len(groups)) + (i - (len(policies) - 1) / 2) * width, y, width, yerr=err, capsize=2,
                   label=p)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(np.arange(len(groups)), groups)
        ax.set_ylabel(label)
        ax.set_title(f"{label} vs the logged policy")
    axes[0].legend(fontsize=8, title="policy trained in")
    path = os.path.join(run_dir, name)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return name


def save_original_distribution(train: Any, test: Any, tdi: Any, run_dir: str, name: str = "original_distribution.png",
                               bins: int = 30) -> str:
    """Histograms of the logged FOs and TDIs per driver-day, training vs test period (the data itself)."""
    from sb3_demer.evaluation.metrics import indicator_values

    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for ax, (label, ind) in zip(axes, (("finished orders (FOs)", 0), ("drivers' income (TDIs)", tdi)), strict=True):
        values = {p: indicator_values(d, ind)[d.mask] for p, d in (("train period", train), ("test period", test))}
        edges = np.histogram_bin_edges(np.concatenate(list(values.values())), bins=bins)
        for period, v in values.items():
            ax.hist(v, bins=edges, density=True, histtype="step", lw=1.5, label=f"{period} (mean {v.mean():.1f})")
        ax.set_xlabel(f"{label} per driver-day")
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
    path = os.path.join(run_dir, name)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return name


def save_dose_response_figure(result: dict[str, Any], dim_names: dict[str, str], resp_names: list[str], truth: str,
                              run_dir: str, name: str = "dose_response.png") -> str:
    """Mean responses and reward (columns) against each program dimension's offset (rows), every world a line."""
    plt = _plt()
    dims = list(result["offsets"])
    cols = [*resp_names, "platform reward"]
    fig, axes = plt.subplots(len(dims), len(cols), figsize=(3.4 * len(cols), 2.8 * len(dims)),
                             constrained_layout=True, squeeze=False)
    for r, dim in enumerate(dims):
        x = result["offsets"][dim]
        for c, col in enumerate(cols):
            ax = axes[r][c]
            for world, per_dim in result["worlds"].items():
                rows = per_dim[dim]["all"]
                y = rows["reward"] if c == len(resp_names) else [v[c] for v in rows["act_b"]]
                ax.plot(x, y, "k-o" if world == truth else "--", lw=2 if world == truth else 1, label=world)
            ax.set_xlabel(f"{dim_names.get(dim, dim)} offset")
            ax.set_ylabel(f"mean {col}")
    axes[0][0].legend(fontsize=7)
    path = os.path.join(run_dir, name)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return name
