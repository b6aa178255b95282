"""Did the logged platform policy read something the logs don't hold?  A placebo test on the logs alone.

Every reconstruction trusts that the logged actions carry no information about the users beyond the observation the
logs hold: otherwise the response model learns what the logged policy *knew* as an effect of what it *did*, and a
new policy that takes the same actions anywhere is promised what they earned where they were aimed
(docs/deconfounding.md).  That assumption can be tested with data the logs already have, because an action cannot
cause the past:

    if ``a_A,t`` depends on ``o_A,t`` and on noise of its own only, it is independent of the previous response
    ``a_B,t-1`` given ``o_A,t``.

So wherever the logged actions predict the past responses beyond what the observation predicts, the logged policy
read a state that also drove them (a hidden interest, a mood, a history the observation lost).
:func:`confounding_test` pairs every logged step with the nearest observation (and step) in another episode of the
same half of the episodes, removes a smooth function of the observation (to second order around the pair's
midpoint) from the pairs' differences, predicts the differences of the past responses (``a_B,t-1`` and the
episode's running mean of them) from the differences of the actions on one half and scores the prediction on the
other.  The statistic's null distribution comes from actions drawn from a model of the logged policy given the
observation alone (a conditional randomisation test: valid whatever the regression, as far as that model is right),
and the one-sided z-score is the statistic's distance from that null.  It needs episodes of at least two steps; it
says nothing about confounders that leave no trace in the past responses (a hidden state drawn afresh every step),
and its power falls where the observation already reveals the hidden state (docs/deconfounding.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sb3_demer.data import TrajectoryDataset
from sb3_demer.uncertainty import fit_behaviour
from wrappers.common import to_features


#: below this :attr:`ConfoundingTest.exploration` the logged policy is taken as a function of the observation
MIN_EXPLORATION = 0.01


@dataclass(frozen=True)
class ConfoundingTest:
    """What :func:`confounding_test` found.

    :param confounded: whether the logged actions predict the previous response beyond the observation
        (``p_value < alpha``)
    :param z: the one-sided statistic: the held-out prediction score of the logged actions, in standard deviations
        of its null distribution above that distribution's mean
    :param p_value: its one-sided normal p-value
    :param explained: the held-out correlation between the past responses and their prediction from the logged
        actions, beyond the observation (about 0 when the actions know nothing more)
    :param alpha: the test's level
    :param n_pairs: the ``(t-1, t)`` step pairs tested
    :param exploration: how much the logged actions vary beyond the observation, by the behaviour model: the mean
        share of their variance it leaves unexplained (a ``Box``), or the mean probability of not taking its most
        likely category (a discrete platform).  Below ``MIN_EXPLORATION`` the actions are a function of the
        observation: they cannot carry information beyond it (``confounded`` is False, nothing is tested), and the
        logs show no other action anywhere
    :param n_splits: the random splits of the episodes the statistic was averaged over
    """

    confounded: bool
    z: float
    p_value: float
    explained: float
    alpha: float
    n_pairs: int
    exploration: float
    n_splits: int = 1

    @property
    def deterministic(self) -> bool:
        """Whether the logged actions are (nearly) a function of the observation."""
        return self.exploration < MIN_EXPLORATION

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def __str__(self) -> str:
        if self.deterministic:
            return (f"the logged actions are a function of the observation ({100 * self.exploration:.2f}% of their "
                    f"variation unexplained by it): they carry nothing beyond it, and the logs show no other action")
        verdict = "the logged actions carry information beyond the observation" if self.confounded else \
            "no sign that the logged policy read more than the observation"
        return (f"{verdict} (they predict the past responses beyond the observation with held-out correlation "
                f"{self.explained:.3f} on held-out episodes; z = {self.z:.1f}, p = {self.p_value:.2g}, {self.n_pairs} "
                f"step pairs{f', {self.n_splits} splits' if self.n_splits > 1 else ''})")


def _ridge(x: np.ndarray, y: np.ndarray, ridge: float) -> np.ndarray:
    """Ridge coefficients ``(d, k)`` of ``y`` on ``x``, the penalty relative to the mean feature variance."""
    gram = x.T @ x
    return np.linalg.solve(gram + ridge * np.trace(gram) / gram.shape[0] * np.eye(gram.shape[0]), x.T @ y)


def nearest_other_episode(x: np.ndarray, ep: np.ndarray, rng: np.random.Generator, cells: int = 2048 * 40_000
                           ) -> np.ndarray:
    """For every row of ``x`` the index of its nearest row (Euclidean) in another episode, ties broken at random
    (2,048 rows' distances at a time, fewer beyond 40,000 rows: at most ``cells`` distances in memory)."""
    sq = (x ** 2).sum(1)
    out = np.empty(x.shape[0], np.int64)
    chunk = min(2048, max(1, cells // max(x.shape[0], 1)))
    for i in range(0, x.shape[0], chunk):
        d = sq[i : i + chunk, None] + sq[None, :] - 2.0 * x[i : i + chunk] @ x.T
        d = np.maximum(d, 0.0) + rng.uniform(0.0, 1e-9, d.shape)
        d[ep[i : i + chunk, None] == ep[None, :]] = np.inf
        out[i : i + chunk] = d.argmin(1)
    return out


def action_features(space: Any, x: np.ndarray) -> np.ndarray:
    """Logged actions as regression features: the values, or one-hot categories for a discrete space."""
    return np.asarray(x if space is None else to_features(space, x), np.float64)


def _standardise(x: np.ndarray) -> np.ndarray:
    return (x - x.mean(0)) / np.maximum(x.std(0), 1e-8)


def _pairs(obs: np.ndarray, ep: np.ndarray, fold: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Each row's partner: its nearest observation in another episode of the same half."""
    partner = np.empty(ep.size, np.int64)
    for rows in (np.flatnonzero(fold), np.flatnonzero(~fold)):  # no row is in both halves' regressions
        partner[rows] = rows[nearest_other_episode(obs[rows], ep[rows], rng)]
    return partner


def _statistic(act: np.ndarray, y_res: list[np.ndarray], null: np.ndarray, partner: np.ndarray, ep: np.ndarray,
               fold: np.ndarray, episodes: np.ndarray, ridge: float) -> tuple[float, float]:
    """How well the pairs' action differences predict their past differences on held-out episodes: the z-score of
    the episodes' summed held-out inner products of prediction and target, and their correlation."""
    act = _standardise(act)
    d_act = act - act[partner]
    scores, y_sq, p_sq = np.zeros(ep.size), np.zeros(ep.size), np.zeros(ep.size)
    for k, fit in enumerate((fold, ~fold)):  # cross-fitted: coefficients from one half, scored on the other
        score = ~fit
        a_res = d_act - null @ _ridge(null[fit], d_act[fit], ridge)
        pred = a_res[score] @ _ridge(a_res[fit], y_res[k][fit], ridge)
        scores[score] = (y_res[k][score] * pred).sum(1)
        y_sq[score], p_sq[score] = (y_res[k][score] ** 2).sum(1), (pred ** 2).sum(1)
    per_episode = np.bincount(ep, scores)[episodes]
    se = per_episode.std(ddof=1) / math.sqrt(episodes.size)
    return (float(per_episode.mean() / se) if se > 0 else 0.0,
            float(scores.sum() / math.sqrt(max(y_sq.sum() * p_sq.sum(), 1e-300))))


def _exploration(model: Any, obs_n: np.ndarray) -> float:
    """:attr:`ConfoundingTest.exploration` of a fitted behaviour model at normalised observations."""
    import torch as th

    with th.no_grad():
        dist = model.policy.get_distribution(th.as_tensor(obs_n)).distribution
        if isinstance(dist, list):  # MultiDiscrete: one categorical per dimension
            return float(th.stack([1.0 - d.probs.max(dim=-1).values for d in dist]).mean())
        if isinstance(dist, th.distributions.Bernoulli):  # MultiBinary
            return float(th.minimum(dist.probs, 1.0 - dist.probs).mean())
        if isinstance(dist, th.distributions.Categorical):
            return float((1.0 - dist.probs.max(dim=-1).values).mean())
        return float(dist.stddev.pow(2).mean())  # normalised actions: unit variance in the logs


def confounding_test(data: TrajectoryDataset, alpha: float = 0.01, n_draws: int = 50, behaviour: Any = None,
                     ridge: float = 1e-3, seed: int = 0, n_splits: int = 1) -> ConfoundingTest:
    """Test whether the logged platform actions carry information about the users beyond the logged observation
    (the module docstring says how, and why an action predicting the *past* is the sign).

    :param data: logged episodes (at least 4 with two or more steps)
    :param alpha: the level of the one-sided test
    :param n_draws: draws of the actions from the behaviour model, which give the statistic's null distribution
    :param behaviour: a :class:`~sb3_demer.uncertainty.BehaviourSupport` fitted to ``data`` (``None``:
        :func:`fit_behaviour`, seconds)
    :param ridge: the ridge regularisation of the regressions, relative to the mean feature variance
    :param seed: the halves, the pairs' ties, the behaviour model and its draws
    :param n_splits: random splits of the episodes into halves (each with its own pairs) whose z-scores are
        averaged, the same null draws scored on each.  One split's z moves with the split: on the recommender's logs
        by 1.15 from one seed to the next with the behaviour model held fixed (docs/deconfounding.md), so a verdict
        that compares two z's (the certificate's check) depends on the seeds; the mean of ``n_splits`` moves less.
        Under no confounding each split's z is standard normal, and their mean's spread is at most 1, so the p-value
        stays valid (conservative).  The cost grows with it
    """
    import torch as th

    from wrappers.common import PolicySampler

    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha: expected a level in (0, 1), found {alpha}")
    if n_draws < 2:
        raise ValueError(f"n_draws: expected >= 2, found {n_draws}")
    if int(n_splits) != n_splits or n_splits < 1:
        raise ValueError(f"n_splits: expected a whole number >= 1, found {n_splits!r}")
    spec = data.spec()
    ep, t = np.nonzero(data.mask[:, 1:] & data.mask[:, :-1])  # pairs (t-1, t) within an episode
    t = t + 1
    episodes = np.unique(ep)
    if episodes.size < 4:
        raise ValueError(f"data: the confounding test needs at least 4 episodes of two or more steps, found "
                         f"{episodes.size}")
    obs_n = spec.obs_norm.normalize(data.obs[ep, t]).astype(np.float32)
    obs = _standardise(np.concatenate([obs_n, (t / max(data.horizon - 1, 1))[:, None]], axis=1))
    obs = obs[:, obs.std(0) > 1e-8]
    b = action_features(spec.act_b_space, data.act_b.reshape(-1, data.act_b.shape[2])).reshape(*data.act_b.shape[:2], -1)
    a = action_features(spec.act_a_space, data.act_a.reshape(-1, data.act_a.shape[2])).reshape(*data.act_a.shape[:2], -1)
    run_b, run_a = (np.cumsum(x * data.mask[:, :, None], axis=1) / np.arange(1, data.horizon + 1)[None, :, None]
                    for x in (b, a))
    past = _standardise(np.concatenate([b[ep, t - 1], run_b[ep, t - 1]], axis=1))
    past = past[:, past.std(0) > 1e-8]
    if a[ep, t].std(0).max() <= 1e-8 or past.shape[1] == 0:
        raise ValueError("data: the logged platform actions or responses never vary, so nothing can be tested")
    model = fit_behaviour(data, seed) if behaviour is None else behaviour
    explore = _exploration(model, obs_n)
    if explore < MIN_EXPLORATION:
        return ConfoundingTest(False, float("nan"), float("nan"), float("nan"), alpha, int(ep.size), explore)
    # the statistic's null distribution: actions drawn from a model of the logged policy given the observation only
    draw = PolicySampler(model.policy, model.policy.action_space)
    gen = th.Generator().manual_seed(seed)
    draws = [draw(obs_n, gen) for _ in range(n_draws)]  # the same draws scored on every split
    z, r = 0.0, 0.0
    i, j = np.triu_indices(obs.shape[1])  # the null model's second-order terms, the same on every split
    for k in range(int(n_splits)):  # the first split is seeded as a single split is
        split = seed + 7919 * k
        fold = np.isin(ep, np.random.default_rng(split).permutation(episodes)[: episodes.size // 2])
        partner = _pairs(obs, ep, fold, np.random.default_rng(split + 1))
        d_obs, mid = obs - obs[partner], 0.5 * (obs + obs[partner])
        # the null model: a smooth function of the observation, to second order around the pair's midpoint
        null = np.concatenate([np.ones((ep.size, 1)), d_obs,
                               (d_obs[:, :, None] * mid[:, None, :]).reshape(ep.size, -1), d_obs[:, i] * d_obs[:, j]],
                              axis=1)
        d_past = past - past[partner]
        y_res = [d_past - null @ _ridge(null[fit], d_past[fit], ridge) for fit in (fold, ~fold)]
        z_obs, r_k = _statistic(a[ep, t], y_res, null, partner, ep, fold, episodes, ridge)
        null_z = np.array([_statistic(d, y_res, null, partner, ep, fold, episodes, ridge)[0] for d in draws])
        z += float((z_obs - null_z.mean()) / max(null_z.std(ddof=1), 1e-12)) / n_splits
        r += r_k / n_splits
    p = 0.5 * math.erfc(z / math.sqrt(2.0))
    return ConfoundingTest(bool(p < alpha), z, float(p), r, alpha, int(ep.size), explore, int(n_splits))


__all__ = ["MIN_EXPLORATION", "ConfoundingTest", "confounding_test", "fit_behaviour"]
