"""The fidelity-metric suite every reconstruction is judged by (paper §5.2), for any reconstruction and data.

* :func:`log_likelihood` -- mean log-likelihood of real ``a_B`` (and ``a_A``) per state-action pair;
* :func:`simulate_open_loop` + :func:`trend_correlation` -- the reconstruction driven by the logged platform
  actions from the episodes' start states; Pearson correlation of per-step mean indicator lines;
* :func:`distribution_error` -- per-bin absolute histogram error, total variation and Wasserstein-1 distance (a
  discrete response column: one bin per category); :func:`rate_trend_correlation` -- for a discrete column, the
  per-step rate of every category;
* :func:`policy_return` + :func:`spearman` -- a platform policy's mean return inside a world, and whether a
  reconstruction ranks policies as the true world does;
* :func:`fidelity_report` -- all of them for several reconstructions side by side (``report.md``,
  ``metrics.json``, PNG figures).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch as th

from sb3_demer.data import TrajectoryDataset
from wrappers.common import category_counts, check_reward_output, check_terminal_output, terminal_of

#: an indicator of the response: a column index of ``a_B`` or ``f(obs, act_a, act_b) -> (n,)``
Indicator = int | Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: a world's response ``(obs, act_a) -> act_b``, batched
Response = Callable[[np.ndarray, np.ndarray], np.ndarray]


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson correlation of two equal-length series (0.0 when either is constant)."""
    x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"series: expected two equal-length series of >= 2 values, found {x.shape} and {y.shape}")
    if x.std() == 0 or y.std() == 0:
        return 0.0
    return float(np.corrcoef(x, y)[0, 1])


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks with ties averaged (1-based)."""
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x), np.float64)
    ranks[order] = np.arange(1, len(x) + 1)
    for value in np.unique(x):
        tie = x == value
        if tie.sum() > 1:
            ranks[tie] = ranks[tie].mean()
    return ranks


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (Pearson of tie-averaged ranks)."""
    x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
    return pearson(_ranks(x), _ranks(y))


def wasserstein1(x: np.ndarray, y: np.ndarray) -> float:
    """Wasserstein-1 distance between two 1-d samples: the integral of ``|F_x - F_y|``."""
    x, y = np.sort(np.asarray(x, np.float64).ravel()), np.sort(np.asarray(y, np.float64).ravel())
    if x.size == 0 or y.size == 0:
        raise ValueError("samples: expected two non-empty samples")
    grid = np.concatenate([x, y])
    grid.sort()
    fx = np.searchsorted(x, grid[:-1], side="right") / x.size
    fy = np.searchsorted(y, grid[:-1], side="right") / y.size
    return float(np.sum(np.abs(fx - fy) * np.diff(grid)))


def distribution_error(sim: np.ndarray, real: np.ndarray, bins: int | np.ndarray = 20) -> dict[str, Any]:
    """Histogram error between simulated and real values of an indicator (paper Fig. "Error of FOs distribution").

    Both histograms use the same bins (from the real values' range unless ``bins`` gives edges) and are shares
    of their sample (summing to 1 over the bins; values outside the edges fall into the end bins).

    :return: ``bin_edges``, ``sim_share``, ``real_share``, ``abs_error`` per bin, ``total_abs_error``,
        ``total_variation`` (half of it: the largest difference in probability of any set of bins) and
        ``wasserstein1``
    """
    sim, real = np.asarray(sim, np.float64).ravel(), np.asarray(real, np.float64).ravel()
    edges = np.histogram_bin_edges(real, bins=bins) if np.isscalar(bins) else np.asarray(bins, np.float64)
    clip = lambda v: np.clip(v, edges[0], edges[-1])  # noqa: E731
    sim_h = np.histogram(clip(sim), bins=edges)[0] / sim.size
    real_h = np.histogram(clip(real), bins=edges)[0] / real.size
    err = np.abs(sim_h - real_h)
    return {"bin_edges": edges.tolist(), "sim_share": sim_h.tolist(), "real_share": real_h.tolist(),
            "abs_error": err.tolist(), "total_abs_error": float(err.sum()), "total_variation": 0.5 * float(err.sum()),
            "wasserstein1": wasserstein1(sim, real)}


def category_bins(n_categories: int) -> np.ndarray:
    """Histogram edges with one bin per category ``0 .. n - 1``."""
    return np.arange(n_categories + 1, dtype=np.float64) - 0.5


def discrete_columns(data: TrajectoryDataset) -> dict[int, int]:
    """``{column of a_B: its number of categories}`` for a discrete ``a_B`` (empty for a continuous one)."""
    space = data.act_b_space
    return {} if space is None else {j: int(n) for j, n in enumerate(category_counts(space))}


def joint_distribution_error(model: Any, data: TrajectoryDataset, seed: int = 0) -> dict[str, Any] | None:
    """How a world ties a discrete response's columns together: the shares of every joint outcome of ``a_B`` (e.g.
    clicked and left) sampled once at each logged ``(o_A, a_A)`` of ``data``, against the logged outcomes, and their
    total-variation distance.  Independent outputs given ``(o_A, a_A)`` get the marginals right and the joint wrong
    where a hidden state drives several columns at once.  ``None`` unless ``a_B`` is discrete with >= 2 columns.

    :return: ``{"outcomes": [codes, ...], "sim_share", "real_share", "total_variation"}``
    """
    counts = list(discrete_columns(data).values())
    if len(counts) < 2:
        return None
    obs, act_a, act_b = data.flat()
    start = getattr(model, "start_episodes", None)
    if start is not None:
        start(None)
    sim = np.asarray(model.predict_action_b(obs, act_a, deterministic=False,
                                            generator=th.Generator().manual_seed(seed)))
    code = lambda b: np.ravel_multi_index(np.round(b).astype(np.int64).T, counts)  # noqa: E731
    n = int(np.prod(counts))
    sim_h = np.bincount(code(sim), minlength=n) / sim.shape[0]
    real_h = np.bincount(code(act_b), minlength=n) / act_b.shape[0]
    return {"outcomes": [list(map(int, np.unravel_index(i, counts))) for i in range(n)], "sim_share": sim_h.tolist(),
            "real_share": real_h.tolist(), "total_variation": 0.5 * float(np.abs(sim_h - real_h).sum())}


def rate_trend_correlation(sim: TrajectoryDataset, real: TrajectoryDataset, column: int,
                           n_categories: int) -> dict[str, Any]:
    """The trend of a discrete response column: for each category the Pearson correlation of its per-step rate
    (share of the episodes still running) in simulated and real episodes; ``pearson`` is their mean over the
    categories whose real rate varies (for a binary column: the rate of 1 and of 0 alike, the same value)."""
    per, sim_rates, real_rates = [], [], []
    for c in range(n_categories):
        ind = lambda o, a, b, c=c: (b[:, column] == c).astype(np.float64)  # noqa: E731
        t = trend_correlation(sim, real, ind)
        sim_rates.append(t["sim_trend"])
        real_rates.append(t["real_trend"])
        per.append(t["pearson"] if np.nanstd(t["real_trend"]) > 0 else float("nan"))
    ok = [p for p in per if np.isfinite(p)]
    return {"pearson": float(np.mean(ok)) if ok else 0.0, "per_category": per, "sim_rates": sim_rates,
            "real_rates": real_rates}


def log_likelihood(model: Any, data: TrajectoryDataset, n_samples: int = 64, seed: int = 0) -> dict[str, Any]:
    """Mean log-likelihood per state-action pair of the logged responses (and platform actions) in ``data``.

    ``response``: ``mean log p(a_B | o_A, a_A)`` (hidden action marginalised with ``n_samples`` Monte-Carlo
    draws for DEMER; with a hidden memory ``mean log p(a_B_t | o_A, a_A, a_B before t)``, the episodes'
    log-likelihood per step, by a particle filter of ``n_samples`` particles); ``platform``:
    ``mean log pi_a(a_A | o_A)`` where a platform policy is learned, else ``None``.
    """
    obs, act_a, act_b = data.flat()
    if getattr(model, "hidden_memory", False):
        response = float(np.nanmean(model.sequence_log_prob_b(data, n_samples=n_samples, seed=seed)))
    else:
        response = float(np.mean(model.log_prob_b(obs, act_a, act_b, n_samples=n_samples, seed=seed)))
    out: dict[str, Any] = {
        "response": response,
        "n_samples": int(n_samples) if getattr(model, "hidden_dim", 0) > 0 else 1,
        "n_pairs": int(obs.shape[0]),
    }
    try:
        out["platform"] = float(np.mean(model.log_prob_a(obs, act_a)))
    except NotImplementedError:
        out["platform"] = None
    return out


def _batched_response(response: Response | Any, deterministic: bool, seed: int) -> Response:
    """``(obs, act_a) -> act_b`` of a reconstruction (``predict_action_b``, seeded) or of a batched callable; a
    response with a state per row (``start_episodes``) starts every row anew: the rows are new episodes."""
    start = getattr(response, "start_episodes", None)
    if start is not None:
        start(None)
    if not hasattr(response, "predict_action_b"):
        return response
    gen = th.Generator().manual_seed(seed)
    model = response
    return lambda o, a: model.predict_action_b(o, a, deterministic=deterministic, generator=gen)  # noqa: E731


def simulate_open_loop(response: Response | Any, data: TrajectoryDataset,
                       transition: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                       deterministic: bool = False, seed: int = 0) -> TrajectoryDataset:
    """Drive a world with the logged platform actions from ``data``'s start states (one call per time step).

    :param response: a reconstruction (its ``predict_action_b`` is used) or a batched ``(obs, act_a) -> act_b``
    :return: the simulated episodes (same lengths as ``data``; ``act_a`` is the logged one)
    """
    response = _batched_response(response, deterministic, seed)
    n, horizon = data.n_episodes, data.horizon
    obs = np.zeros_like(data.obs)
    act_b = np.zeros_like(data.act_b)
    o = data.obs[:, 0].copy()
    for t in range(horizon):
        obs[:, t] = o
        a = data.act_a[:, t]
        b = np.asarray(response(o, a), np.float32).reshape(n, -1)
        act_b[:, t] = b
        if t + 1 < horizon:
            o = np.asarray(transition(o.copy(), a.copy(), b.copy()), np.float32)
    return TrajectoryDataset(obs, data.act_a, act_b, lengths=data.lengths, episode_ids=data.episode_ids,
                             feature_names=data.feature_names, act_a_space=data.act_a_space,
                             act_b_space=data.act_b_space)


def indicator_values(data: TrajectoryDataset, indicator: Indicator) -> np.ndarray:
    """Indicator values ``(n_episodes, T)`` (NaN at padded steps)."""
    if isinstance(indicator, int | np.integer):
        values = data.act_b[..., int(indicator)].astype(np.float64)
    else:
        n, horizon = data.n_episodes, data.horizon
        flat = [x.reshape(n * horizon, -1) for x in (data.obs, data.act_a, data.act_b)]
        values = np.asarray(indicator(*flat), np.float64).reshape(n, horizon)
    return np.where(data.mask, values, np.nan)


def trend_correlation(sim: TrajectoryDataset, real: TrajectoryDataset, indicator: Indicator) -> dict[str, Any]:
    """Pearson correlation between the per-step means of an indicator in simulated and real episodes."""
    sim_line = np.nanmean(indicator_values(sim, indicator), axis=0)
    real_line = np.nanmean(indicator_values(real, indicator), axis=0)
    return {"pearson": pearson(sim_line, real_line), "sim_trend": sim_line.tolist(), "real_trend": real_line.tolist()}


def autocorrelation(data: TrajectoryDataset, indicator: Indicator, lags: tuple[int, ...] = (1, 2, 3),
                    within: bool = True) -> list[float]:
    """Pooled autocorrelation of an indicator at each lag: Pearson of ``(x_t, x_{t+k})`` over every episode's valid
    steps.

    :param within: subtract each episode's mean first, so that the value measures how a day carries over to the
        next days of the same episode (a persistent hidden state) rather than how episodes differ
    """
    x = indicator_values(data, indicator)
    if within:
        x = x - np.nanmean(x, axis=1, keepdims=True)
    out = []
    for k in lags:
        a, b = x[:, :-k].ravel(), x[:, k:].ravel()
        ok = np.isfinite(a) & np.isfinite(b)
        out.append(pearson(a[ok], b[ok]) if ok.sum() > 2 else float("nan"))
    return out


def episode_totals(data: TrajectoryDataset, indicator: Indicator) -> np.ndarray:
    """The indicator summed over each episode's steps ``(n_episodes,)`` (e.g. a driver's 14-day orders)."""
    return np.nansum(indicator_values(data, indicator), axis=1)


def dynamics_fidelity(sim: TrajectoryDataset, real: TrajectoryDataset, indicator: Indicator,
                      lags: tuple[int, ...] = (1, 2, 3)) -> dict[str, Any]:
    """What a one-step metric misses: the within-episode autocorrelation at ``lags`` (simulated, real, error) and
    the distribution error of the per-episode totals."""
    sim_ac, real_ac = autocorrelation(sim, indicator, lags), autocorrelation(real, indicator, lags)
    return {"lags": list(lags), "autocorr_sim": sim_ac, "autocorr_real": real_ac,
            "autocorr_error": [s - r for s, r in zip(sim_ac, real_ac, strict=True)],
            "totals": distribution_error(episode_totals(sim, indicator), episode_totals(real, indicator))}


def policy_return(response: Response | Any, policy: Callable[[np.ndarray], np.ndarray],
                  reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                  init_obs: np.ndarray, lengths: np.ndarray,
                  transition: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                  deterministic: bool = False, seed: int = 0) -> float:
    """Mean undiscounted return of a platform ``policy`` (batched ``obs -> act_a``) inside a world.

    The world is a reconstruction (its ``predict_action_b``) or any batched response ``(obs, act_a) -> act_b``
    (e.g. a ground-truth world); every episode ``i`` starts at ``init_obs[i]`` and lasts ``lengths[i]`` steps, or
    less where the transition's ``terminal`` rule ends it (a user who leaves).
    This is the paper's EvalEnv-MAIL / EvalEnv-DEMER evaluation.
    """
    return float(episode_outcomes(response, policy, reward_fn, init_obs, lengths, transition, deterministic,
                                  seed)["returns"].mean())


def episode_outcomes(response: Response | Any, policy: Callable[[np.ndarray], np.ndarray],
                     reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                     init_obs: np.ndarray, lengths: np.ndarray,
                     transition: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                     deterministic: bool = False, seed: int = 0,
                     adjust: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None
                     ) -> dict[str, np.ndarray]:
    """Each episode's undiscounted return and length ``(n,)`` under ``policy`` inside a world (see
    :func:`policy_return`): ``{"returns", "lengths"}``.

    :param adjust: ``adjust(obs, act_a, rewards, alive) -> rewards``, applied to every step's rewards before they
        are summed (``alive``: the rows whose episode is still running) (a certificate's pessimism where the logs give no support: :mod:`sb3_demer.certificate`)
    """
    response = _batched_response(response, deterministic, seed)
    terminal = terminal_of(transition)
    o = np.asarray(init_obs, np.float32).copy()
    total, steps = np.zeros(o.shape[0]), np.zeros(o.shape[0], np.int64)
    running = np.ones(o.shape[0], bool)
    for t in range(int(np.max(lengths))):
        alive = running & (t < lengths)
        a = np.asarray(policy(o), np.float32).reshape(o.shape[0], -1)
        b = np.asarray(response(o, a), np.float32).reshape(o.shape[0], -1)
        r = check_reward_output(reward_fn(o, a, b), o.shape[0], f" at step {t}")
        if adjust is not None:
            r = adjust(o, a, r, alive)
        total += np.where(alive, r, 0.0)
        steps += alive
        if terminal is not None:
            running &= ~check_terminal_output(terminal(o.copy(), a.copy(), b.copy()), o.shape[0])
        o = np.asarray(transition(o, a, b), np.float32)
    return {"returns": total, "lengths": steps}


def fidelity_report(models: Mapping[str, Any], train: TrajectoryDataset, test: TrajectoryDataset,
                    transition: Callable, indicators: Mapping[str, Indicator], out_dir: str,
                    n_samples: int = 64, bins: int = 20, seed: int = 0) -> dict[str, Any]:
    """Log-likelihoods, trend correlations and distribution errors of several reconstructions, side by side.

    An indicator that is a column of a discrete ``a_B`` is judged as categories: its distribution error has one
    bin per category (``total_variation`` is the TV distance of the category shares) and its trend is
    :func:`rate_trend_correlation` (the per-step rate of each category); a discrete ``a_B`` of several columns also
    gets :func:`joint_distribution_error` (``"joint"``; not for a world with a hidden memory, whose rows are not
    independent steps).

    Writes ``report.md``, ``fidelity.json`` and ``distribution_<indicator>.png`` / ``distribution_error_<indicator>.png``
    to ``out_dir`` and returns the numbers.
    """
    os.makedirs(out_dir, exist_ok=True)
    results: dict[str, Any] = {}
    sims = {}
    categories = discrete_columns(test)
    for name, model in models.items():
        sims[name] = simulate_open_loop(model, test, transition, seed=seed)
        res: dict[str, Any] = {"log_likelihood": {"train": log_likelihood(model, train, n_samples, seed),
                                                  "test": log_likelihood(model, test, n_samples, seed)}}
        res["trend"] = {k: rate_trend_correlation(sims[name], test, ind, categories[ind]) if _is_cat(ind, categories)
                        else trend_correlation(sims[name], test, ind) for k, ind in indicators.items()}
        res["dynamics"] = {k: dynamics_fidelity(sims[name], test, ind) for k, ind in indicators.items()}
        joint = None if getattr(model, "hidden_memory", False) else joint_distribution_error(model, test, seed)
        if joint is not None:
            res["joint"] = joint
        res["distribution"] = {}
        for k, ind in indicators.items():
            real_v = indicator_values(test, ind)[test.mask]
            sim_v = indicator_values(sims[name], ind)[test.mask]
            edges = category_bins(categories[ind]) if _is_cat(ind, categories) else bins
            res["distribution"][k] = distribution_error(sim_v, real_v, bins=edges)
        results[name] = res
    figures = _distribution_figures(results, out_dir, list(indicators))
    with open(os.path.join(out_dir, "fidelity.json"), "w") as f:
        json.dump(results, f, indent=2)
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write(fidelity_markdown(results, list(indicators)))
        f.write("\n" + "\n".join(f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in figures) + "\n")
    return results


def _is_cat(indicator: Indicator, categories: dict[int, int]) -> bool:
    return isinstance(indicator, int | np.integer) and int(indicator) in categories


def fidelity_markdown(results: Mapping[str, Any], indicators: list[str]) -> str:
    """Markdown tables: log-likelihood (train/test), trend Pearson and distribution errors per method."""
    lines = ["### Log-likelihood of real data (mean per state-action pair)", "",
             "| method | response, train | response, test | platform, train | platform, test | MC samples |",
             "|---|---|---|---|---|---|"]
    fmt = lambda v: "—" if v is None else f"{v:.3f}"  # noqa: E731
    for name, r in results.items():
        ll = r["log_likelihood"]
        lines.append(f"| {name} | {fmt(ll['train']['response'])} | {fmt(ll['test']['response'])} | "
                     f"{fmt(ll['train']['platform'])} | {fmt(ll['test']['platform'])} | {ll['test']['n_samples']} |")
    lines += ["", "### Open-loop fidelity on test episodes (logged platform actions replayed)", "",
              "| method | " + " | ".join(f"trend Pearson {k} | hist. abs. error {k} | TV {k} | W1 {k}"
                                       for k in indicators) + " |",
              "|---|" + "---|---|---|---|" * len(indicators)]
    for name, r in results.items():
        cells = []
        for k in indicators:
            d = r["distribution"][k]
            cells.append(f"{r['trend'][k]['pearson']:.3f} | {d['total_abs_error']:.3f} | "
                         f"{d.get('total_variation', 0.5 * d['total_abs_error']):.3f} | {d['wasserstein1']:.4f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if all("joint" in r for r in results.values()):
        first = next(iter(results.values()))["joint"]
        lines += ["", "### Joint outcomes of the discrete response (one sample at every logged test step)", "",
                  "| method | " + " | ".join(f"share {tuple(o)}" for o in first["outcomes"]) + " | TV |",
                  "|---|" + "---|" * (len(first["outcomes"]) + 1),
                  "| (real) | " + " | ".join(f"{v:.4f}" for v in first["real_share"]) + " | — |"]
        for name, r in results.items():
            lines.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in r["joint"]["sim_share"])
                         + f" | {r['joint']['total_variation']:.4f} |")
    if all("dynamics" in r for r in results.values()):
        lines += ["", "### Multi-step fidelity on test episodes: within-episode autocorrelation at lags 1 / 2 / 3 "
                  "(simulated - real) and the W1 error of the episode totals", "",
                  "| method | " + " | ".join(f"autocorr. {k} error | W1 totals {k}" for k in indicators) + " |",
                  "|---|" + "---|---|" * len(indicators)]
        real = next(iter(results.values()))["dynamics"]
        lines.append("| (real) | " + " | ".join(
            f"{' / '.join(f'{v:.3f}' for v in real[k]['autocorr_real'])} | —" for k in indicators) + " |")
        for name, r in results.items():
            cells = [f"{' / '.join(f'{v:+.3f}' for v in r['dynamics'][k]['autocorr_error'])} | "
                     f"{r['dynamics'][k]['totals']['wasserstein1']:.3f}" for k in indicators]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _distribution_figures(results: Mapping[str, Any], out_dir: str, indicators: list[str]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for k in indicators:
        for kind in ("share", "error"):
            fig, ax = plt.subplots(figsize=(7, 3.5))
            first = next(iter(results.values()))["distribution"][k]
            edges = np.asarray(first["bin_edges"])
            centers = 0.5 * (edges[1:] + edges[:-1])
            width = (edges[1] - edges[0]) / (len(results) + 1)
            if kind == "share":
                ax.bar(centers - width * len(results) / 2, first["real_share"], width=width, label="real", color="k")
            for i, (name, r) in enumerate(results.items()):
                d = r["distribution"][k]
                y = d["sim_share"] if kind == "share" else d["abs_error"]
                ax.bar(centers + width * (i + 1 - len(results) / 2), y, width=width, label=name)
            ax.set_xlabel(k)
            ax.set_ylabel("share of steps" if kind == "share" else "|simulated - real| share")
            ax.set_title(f"{k}: {'distribution' if kind == 'share' else 'distribution error'} on test episodes")
            ax.legend()
            fig.tight_layout()
            path = os.path.join(out_dir, f"distribution{'_error' if kind == 'error' else ''}_{k}.png")
            fig.savefig(path, dpi=90)
            plt.close(fig)
            paths.append(path)
    return paths
