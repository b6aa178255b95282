"""Figures of the toy reconstruction: policy function maps (paper Fig. "Visualization ... of policy functions"
and its supplement) and learning curves of the fidelity metrics."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from sb3_demer.worlds import toy

R_VALUES = (0.7, 1.0, 1.3)
#: ``tw`` at which pi_h and pi_d are drawn over (v, a_p): ``tw = 6`` has no intrinsic trend and a strong effect
TW_FIXED = 6
V_GRID = np.linspace(6.0, 12.0, 61)
AP_GRID = np.linspace(0.0, 1.0, 41)
TW_GRID = np.arange(1, 8)


def _grid_obs(tw: np.ndarray, r: float, v: np.ndarray) -> np.ndarray:
    return np.stack([tw, np.full_like(v, r), v], axis=1).astype(np.float32)


def policy_maps(models: dict[str, Any], hidden_ref: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
                r_values: tuple[float, ...] = R_VALUES) -> dict[str, dict[str, list[np.ndarray]]]:
    """Function maps ``{function: {row: [map per r]}}`` for ``pi_p`` (tw x v), ``pi_h`` and ``pi_d`` (a_p x v).

    Rows are ``"truth"`` and each model name.  Learned hidden actions are shown after the best affine map onto the
    true ``a_h`` fitted on ``hidden_ref[name] = (obs, act_a, a_h)`` (held-out states).
    """
    maps: dict[str, dict[str, list[np.ndarray]]] = {"pi_p": {}, "pi_h": {}, "pi_d": {}}
    vv, tt = np.meshgrid(V_GRID, TW_GRID)
    vv2, aa = np.meshgrid(V_GRID, AP_GRID)
    for r in r_values:
        obs_p = _grid_obs(tt.ravel().astype(np.float32), r, vv.ravel())
        obs_h = _grid_obs(np.full(vv2.size, TW_FIXED, np.float32), r, vv2.ravel())
        act = aa.ravel()[:, None].astype(np.float32)
        true_h, true_d = toy.true_response(obs_h, act)
        maps["pi_p"].setdefault("truth", []).append(toy.pi_p(obs_p[:, 0], r, obs_p[:, 2]).reshape(tt.shape))
        maps["pi_h"].setdefault("truth", []).append(true_h.reshape(aa.shape))
        maps["pi_d"].setdefault("truth", []).append(true_d.reshape(aa.shape))
        for name, model in models.items():
            if getattr(model, "learns_platform", False):
                maps["pi_p"].setdefault(name, []).append(model.predict_action_a(obs_p)[:, 0].reshape(tt.shape))
            maps["pi_d"].setdefault(name, []).append(model.predict_action_b(obs_h, act)[:, 0].reshape(aa.shape))
            if getattr(model, "hidden_dim", 0) > 0 and hidden_ref is not None and name in hidden_ref:
                ref_obs, ref_act, ref_h = hidden_ref[name]
                design = model.predict_hidden(ref_obs, ref_act)
                x = np.concatenate([design, np.ones((design.shape[0], 1))], axis=1)
                coef, *_ = np.linalg.lstsq(x, ref_h, rcond=None)
                grid_h = model.predict_hidden(obs_h, act)
                mapped = np.concatenate([grid_h, np.ones((grid_h.shape[0], 1))], axis=1) @ coef
                maps["pi_h"].setdefault(name, []).append(mapped.reshape(aa.shape))
    return maps


def save_policy_maps(maps: dict[str, dict[str, list[np.ndarray]]], out_dir: str,
                     r_values: tuple[float, ...] = R_VALUES) -> list[str]:
    """One PNG per function (rows: truth and models; columns: r), plus ``policy_maps.png`` at the largest r."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extents = {"pi_p": [V_GRID[0], V_GRID[-1], TW_GRID[0], TW_GRID[-1]],
               "pi_h": [V_GRID[0], V_GRID[-1], AP_GRID[0], AP_GRID[-1]],
               "pi_d": [V_GRID[0], V_GRID[-1], AP_GRID[0], AP_GRID[-1]]}
    ylabels = {"pi_p": "tw", "pi_h": "a_p", "pi_d": "a_p"}
    paths = []
    for fn, rows in maps.items():
        truth = np.stack(rows["truth"])
        vmin, vmax = float(truth.min()), float(truth.max())
        fig, axes = plt.subplots(len(rows), len(r_values), figsize=(3.4 * len(r_values), 2.7 * len(rows)),
                                 squeeze=False, layout="constrained")
        for i, (row, images) in enumerate(rows.items()):
            for j, img in enumerate(images):
                ax = axes[i, j]
                im = ax.imshow(img, origin="lower", aspect="auto", extent=extents[fn], vmin=vmin, vmax=vmax,
                               cmap="viridis")
                ax.set_title(f"{row}  r={r_values[j]}", fontsize=9)
                ax.set_xlabel("v")
                ax.set_ylabel(ylabels[fn])
        fig.colorbar(im, ax=axes, shrink=0.8)
        suffix = f" (tw={TW_FIXED})" if fn != "pi_p" else ""
        fig.suptitle(f"{fn}{suffix}: ground truth and reconstructions")
        path = os.path.join(out_dir, f"{fn}.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)

    # Main figure: the three functions at the largest r (paper: r = 1.3).
    row_names = list(maps["pi_d"].keys())
    fig, axes = plt.subplots(len(row_names), 3, figsize=(11, 2.6 * len(row_names)), squeeze=False,
                             layout="constrained")
    not_learned = {"pi_p": "learns no platform policy", "pi_h": "no hidden confounder"}
    for j, fn in enumerate(("pi_p", "pi_h", "pi_d")):
        truth = maps[fn]["truth"][-1]
        im = None
        for i, row in enumerate(row_names):
            ax = axes[i, j]
            if row in maps[fn]:
                im = ax.imshow(maps[fn][row][-1], origin="lower", aspect="auto", extent=extents[fn],
                               vmin=float(truth.min()), vmax=float(truth.max()), cmap="viridis")
                ax.set_xlabel("v")
                ax.set_ylabel(ylabels[fn])
            else:  # a method without this function: say why, no empty axes
                ax.set_axis_off()
                ax.text(0.5, 0.5, f"{row}\n{not_learned.get(fn, 'not learned')}", ha="center", va="center",
                        transform=ax.transAxes, fontsize=9, color="0.35")
            ax.set_title(f"{row}: {fn}", fontsize=9)
        if im is not None:  # one colour scale per function (the truth's range), shared down the column
            fig.colorbar(im, ax=axes[:, j], shrink=0.6, location="bottom", label=fn)
    fig.suptitle(f"Policy functions at r={r_values[-1]} (pi_h, pi_d at tw={TW_FIXED}; learned a_H affinely mapped)")
    path = os.path.join(out_dir, "policy_maps.png")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    paths.append(path)
    return paths


def save_learning_curves(curves: dict[str, list[list[dict[str, float]]]], out_dir: str) -> str:
    """Errors against wall-clock seconds, one line per method and seed: ``curves[method][seed] = [point, ...]``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("pi_p_error", "pi_p error"), ("pi_d_error", "pi_d error"), ("hidden_corr", "|corr(a_H, a_h)|")]
    fig, axes = plt.subplots(1, len(keys), figsize=(13, 3.6))
    colors = {"DEMER": "tab:blue", "MAIL": "tab:orange", "GAIL": "tab:green", "SUP": "tab:red"}
    for ax, (key, label) in zip(axes, keys, strict=True):
        for method, runs in curves.items():
            for k, run in enumerate(runs):
                pts = [(p["seconds"], abs(p[key])) for p in run if key in p]
                if pts:
                    x, y = zip(*pts, strict=True)
                    ax.plot(x, y, color=colors.get(method), alpha=0.8, label=method if k == 0 else None)
        ax.set_xlabel("training seconds")
        ax.set_title(label)
        if key != "hidden_corr":
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    path = os.path.join(out_dir, "learning_curves.png")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
