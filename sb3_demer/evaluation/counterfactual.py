"""Counterfactual fidelity: how a world's responses move when the program moves, against the truth.

One-step fidelity on the logged programs says little about what a platform policy will do: a residual policy
changes the program by a few units, and its value is decided by how the response follows. :func:`dose_response`
shifts one action dimension of a base program by a grid of offsets at many logged states and records the mean
response and platform reward of each world (each reconstruction and the true world, sampled, not at the mean), per
group of states (e.g. city). :func:`return_errors` measures each world's error in predicting each policy's true
return. Both work with any world that has ``predict_action_b(obs, act_a, deterministic, generator)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th


def dose_response(worlds: dict[str, Any], obs: np.ndarray, base: np.ndarray, offsets: dict[int, np.ndarray],
                  reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                  clip: Callable[[np.ndarray], np.ndarray], groups: np.ndarray | None = None, n_samples: int = 20,
                  seed: int = 0) -> dict[str, Any]:
    """Mean responses and reward of every world as one program dimension is shifted, per group of states.

    :param worlds: ``{name: world}``
    :param obs: states ``(n, obs_dim)`` (raw units)
    :param base: the programs shifted ``(n, act_a_dim)``
    :param offsets: ``{action dimension: offsets (k,)}``
    :param reward_fn: the platform reward ``(obs, act_a, act_b) -> (n,)``
    :param clip: maps shifted programs into the action box
    :param groups: a group label per state ``(n,)`` (``None``: one group); ``"all"`` is added
    :param n_samples: response samples per state and program (one batched call per world and offset)
    :return: ``{"offsets": {dim: [...]}, "worlds": {name: {dim: {group: {"act_b": (k, act_b_dim), "reward": (k,)}}}}}``
        as nested lists
    """
    obs = np.asarray(obs, np.float32)
    groups = np.zeros(obs.shape[0], int) if groups is None else np.asarray(groups)
    labels = [str(g) for g in np.unique(groups)] + ["all"]
    masks = {str(g): np.tile(groups == g, n_samples) for g in np.unique(groups)}
    masks["all"] = np.ones(obs.shape[0] * n_samples, bool)
    tiled_obs = np.tile(obs, (n_samples, 1))
    out: dict[str, Any] = {"offsets": {str(d): np.asarray(o).tolist() for d, o in offsets.items()}, "worlds": {}}
    for name, world in worlds.items():
        per_dim: dict[str, Any] = {}
        for dim, grid in offsets.items():
            rows: dict[str, dict[str, list]] = {g: {"act_b": [], "reward": []} for g in labels}
            for off in np.asarray(grid, np.float32):
                act_a = base.astype(np.float32).copy()
                act_a[:, dim] += off
                act_a = np.tile(clip(act_a).astype(np.float32), (n_samples, 1))
                # common random numbers across offsets (and worlds that sample from a generator)
                if hasattr(world, "reset"):
                    world.reset(seed)
                gen = th.Generator().manual_seed(seed)
                act_b = world.predict_action_b(tiled_obs, act_a, deterministic=False, generator=gen)
                reward = np.asarray(reward_fn(tiled_obs, act_a, act_b), np.float64)
                for g in labels:
                    rows[g]["act_b"].append(act_b[masks[g]].mean(axis=0).tolist())
                    rows[g]["reward"].append(float(reward[masks[g]].mean()))
            per_dim[str(dim)] = rows
        out["worlds"][name] = per_dim
    return out


def slope_errors(result: dict[str, Any], truth: str) -> dict[str, dict[str, dict[str, float]]]:
    """Per world, dimension and group: the least-squares slope of the reward over the offsets, and its error
    against ``truth``'s (the quantity a residual policy's gradient follows)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    true_w = result["worlds"][truth]
    for name, per_dim in result["worlds"].items():
        out[name] = {}
        for dim, rows in per_dim.items():
            x = np.asarray(result["offsets"][dim], np.float64)
            for g, vals in rows.items():
                slope = float(np.polyfit(x, vals["reward"], 1)[0])
                true_slope = float(np.polyfit(x, true_w[dim][g]["reward"], 1)[0])
                out[name][f"{dim}/{g}"] = {"slope": slope, "true_slope": true_slope, "error": slope - true_slope}
    return out


def uncertainty_ranking(result: dict[str, Any], scores: dict[str, tuple[str, Callable[[np.ndarray, np.ndarray],
                                                                             np.ndarray]]],
                        obs: np.ndarray, base: np.ndarray, offsets: dict[int, np.ndarray],
                        clip: Callable[[np.ndarray], np.ndarray], groups: np.ndarray, truth: str) -> dict[str, Any]:
    """Does an uncertainty score rank a world's counterfactual errors?  Per score, over the grid points of a
    :func:`dose_response` result (dimension x offset x group): the mean uncertainty of the shifted programs and the
    absolute error of its world's mean reward against ``truth``'s, and their Spearman correlation.

    :param scores: ``{label: (name of the world in result, score (obs, act_a) -> (n,))}``
    :param obs: ``base``, ``offsets``, ``clip``: as given to :func:`dose_response`; ``groups``: its groups (required)
    """
    from sb3_demer.evaluation.metrics import spearman

    obs, groups = np.asarray(obs, np.float32), np.asarray(groups)
    labels = [str(g) for g in np.unique(groups)]
    out: dict[str, Any] = {}
    for label, (world, score) in scores.items():
        u_pts, e_pts, where = [], [], []
        for dim, grid in offsets.items():
            for k, off in enumerate(np.asarray(grid, np.float32)):
                act_a = base.astype(np.float32).copy()
                act_a[:, dim] += off
                u = np.asarray(score(obs, clip(act_a).astype(np.float32)), np.float64)
                for g in labels:
                    mask = groups.astype(str) == g
                    u_pts.append(float(u[mask].mean()))
                    e_pts.append(abs(result["worlds"][world][str(dim)][g]["reward"][k]
                                     - result["worlds"][truth][str(dim)][g]["reward"][k]))
                    where.append(f"{dim}/{float(off):+g}/{g}")
        out[label] = {"world": world, "spearman": spearman(np.array(u_pts), np.array(e_pts)), "points": where,
                      "uncertainty": u_pts, "abs_error": e_pts}
    return out


def return_errors(sim_returns: dict[str, dict[str, float]], true_returns: dict[str, float]) -> dict[str, Any]:
    """Each world's relative error in predicting each policy's true return, and their mean absolute value.

    :param sim_returns: ``{world: {policy: simulated return}}``
    :param true_returns: ``{policy: true return}``
    """
    out: dict[str, Any] = {}
    for world, returns in sim_returns.items():
        rel = {p: (r - true_returns[p]) / abs(true_returns[p]) for p, r in returns.items() if true_returns[p] != 0}
        out[world] = {"relative_error": rel, "mean_abs_relative_error": float(np.mean(np.abs(list(rel.values()))))}
    return out


def dose_response_markdown(result: dict[str, Any], dim_names: dict[str, str], truth: str) -> str:
    """Reward per offset for every world (rows) and dimension (one table each, all groups together)."""
    lines = []
    for dim, grid in result["offsets"].items():
        lines += [f"Mean platform reward per driver-day, {dim_names.get(dim, dim)} shifted by:", "",
                  "| world | " + " | ".join(f"{o:+g}" for o in grid) + " | slope | slope error |",
                  "|---|" + "---|" * (len(grid) + 2)]
        slopes = slope_errors(result, truth)
        for name, per_dim in result["worlds"].items():
            r = per_dim[dim]["all"]["reward"]
            s = slopes[name][f"{dim}/all"]
            lines.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in r) + f" | {s['slope']:+.4f} | "
                         f"{s['error']:+.4f} |")
        lines.append("")
    return "\n".join(lines)
