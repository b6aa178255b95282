"""Which logged platform actions were aimed at what the logs don't hold: the steps a response must not learn from.

Where the logged policy read a hidden state (a user's interest) at some steps and explored at the others, the
explored steps are the logs' natural experiment: there the action is independent of the hidden state given the
observation, so the response the logs show there is the response to the action itself, ``p(a_B | o_A, do(a_A))``
(the back-door criterion, the observation the adjustment set).  At the aimed steps the same action also says what
the user is, and any model of the response learns that as the action's effect.

:func:`find_aimed_actions` finds them from the logs alone, by what an aimed action *is*: one that tells what the
episode's users did at their other steps beyond what the observation tells.

* Each logged step's target is its episode's mean response over the episode's other steps (standardised) less the
  mean of that target over the ``k`` steps of *other* episodes nearest in ``o_A``: what the episode shows beyond
  its observation (a residual).
* A step's score is the squared norm of the mean residual of the ``k`` logged steps of other episodes whose actions
  are nearest to its action.  It is a function of the action alone: a *region* of actions is aimed, whatever the
  observation, and selecting steps by their action leaves the response given them unbiased.  (A region of ``<o_A,
  a_A>`` misses the aimed actions wherever the observation already shows what they were aimed at, and those still
  teach the response that the aim pays: on the recommender it found 47% of the aimed steps, the action alone 92%,
  with 50 neighbours each.)
* The threshold is the ``quantile`` of the same score on logs whose actions carry nothing about their episode: each
  step's action swapped with that of the step nearest in observation in another episode.  A step above it is aimed.

``LikelihoodConfig(response_steps="unaimed")`` (and SUP's ``BCConfig``) fits the response on the other steps only.  It
needs a logged policy that explores at some steps: where every action is aimed, no step is left to learn from, and
a response fitted on the unaimed steps must extrapolate to the aimed region (``WorldConfig(action_effect="linear")``
makes that extrapolation linear in the action; docs/deconfounding.md).  ``response_steps="pinned"`` keeps every step's
response as evidence, but lets the aimed ones move only the hidden state: the unaimed steps alone fix what the action
does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sb3_demer.data import TrajectoryDataset


def _standardise(x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    return (x - mean) / std


def _neighbour_mean(query: np.ndarray, ref: np.ndarray, values: np.ndarray, k: int, q_ep: np.ndarray | None,
                    r_ep: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """The mean of ``values`` over each query row's ``k`` nearest reference rows (Euclidean), rows of the query's
    own episode excluded where ``q_ep`` is given."""
    sq = (ref ** 2).sum(1)
    out = np.empty((query.shape[0], values.shape[1]))
    for i in range(0, query.shape[0], chunk):
        q = query[i : i + chunk]
        d = sq[None, :] - 2.0 * q @ ref.T
        if q_ep is not None:
            d[q_ep[i : i + chunk, None] == r_ep[None, :]] = np.inf
        idx = np.argpartition(d, k - 1, axis=1)[:, :k]
        out[i : i + chunk] = values[idx].mean(1)
    return out


@dataclass(frozen=True)
class AimedActions:
    """Where the logged platform actions carry information about the hidden state (:func:`find_aimed_actions`).

    :param threshold: the score above which a step's action is aimed
    :param share: the share of the logged steps found aimed
    :param null_share: the share of the swapped logs' steps above the threshold (``1 - quantile``)
    :param n_neighbours: neighbours of each prediction
    :param logged: which steps of the logs it was found on are aimed, ``(n_episodes, horizon)`` (False at padding)
    """

    threshold: float
    share: float
    null_share: float
    n_neighbours: int
    logged: np.ndarray = field(repr=False)
    _ref_act: np.ndarray = field(repr=False)  # the neighbours' standardised actions, residuals and episodes
    _ref_residual: np.ndarray = field(repr=False)
    _ref_ep: np.ndarray = field(repr=False)
    _scale: tuple[np.ndarray, np.ndarray] = field(repr=False)  # the actions' mean and spread

    def scores(self, act_a: np.ndarray, episode: np.ndarray | None = None) -> np.ndarray:
        """Scores ``(n,)`` of actions ``act_a`` ``(n, act_a width)`` (as features); with ``episode``, ids of the
        logged episodes the rows come from, whose steps are not their neighbours."""
        x = _standardise(np.asarray(act_a, np.float64), *self._scale)
        beyond = _neighbour_mean(x, self._ref_act, self._ref_residual, self.n_neighbours, episode, self._ref_ep)
        return (beyond ** 2).sum(1)

    def aimed(self, data: TrajectoryDataset) -> np.ndarray:
        """Which steps of other logs ``data`` are aimed: ``(n_episodes, horizon)`` booleans, False at padding (for the
        logs it was found on: :attr:`logged`)."""
        _, act, ep, t = _rows(data)
        out = np.zeros(data.mask.shape, bool)
        out[ep, t] = self.scores(act) > self.threshold
        return out

    def __str__(self) -> str:
        return (f"{100 * self.share:.1f}% of the logged steps' actions are aimed: they tell the episode's other "
                f"responses beyond the observation more than {100 * (1 - self.null_share):.0f}% of the actions of logs "
                f"whose actions carry nothing about their episode ({self.n_neighbours} neighbours)")


def _rows(data: TrajectoryDataset) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The valid steps' observations (with the step's position), action features, episodes and steps."""
    from sb3_demer.confounding import action_features

    ep, t = np.nonzero(data.mask)
    obs = np.concatenate([data.obs[ep, t], (t / max(data.horizon - 1, 1))[:, None]], axis=1)
    act = action_features(data.act_a_space, data.act_a[ep, t])
    return np.asarray(obs, np.float64), np.asarray(act, np.float64), ep, t


def find_aimed_actions(data: TrajectoryDataset, n_neighbours: int | None = None, quantile: float = 0.99,
                       max_reference: int = 20_000, seed: int = 0) -> AimedActions:
    """Find the logged steps whose platform action was aimed at what the logs don't hold (the module docstring
    says how).

    :param data: logged episodes (at least ``2 n_neighbours + 2`` steps, two episodes or more)
    :param n_neighbours: logged steps averaged in each prediction (``None``: 200, or a 50th of the logged steps where
        that is fewer, at least 10).  More neighbours lower the noise of a score, and so the threshold, below the
        aimed actions' scores (on the recommender 50 neighbours found 92% of the aimed steps, 200 found 98%, each
        with 95-98% of the steps found aimed); fewer resolve smaller regions
    :param quantile: the threshold's quantile of the scores on the swapped logs: about ``1 - quantile`` of the steps
        of logs whose actions carry nothing beyond the observation are called aimed
    :param max_reference: at most this many logged steps (drawn at random) serve as neighbours, bounding the cost
    :param seed: the reference's draw and the swap's ties
    """
    from sb3_demer.confounding import action_features, nearest_other_episode

    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile: expected a value in (0, 1), found {quantile}")
    obs, act, ep, t = _rows(data)
    if n_neighbours is None:
        n_neighbours = min(200, max(10, ep.size // 50))
    if n_neighbours < 1:
        raise ValueError(f"n_neighbours: expected >= 1, found {n_neighbours}")
    if np.unique(ep).size < 2 or ep.size < 2 * n_neighbours + 2:
        raise ValueError(f"data: finding aimed actions needs two episodes or more and at least {2 * n_neighbours + 2} "
                         f"steps ({n_neighbours} neighbours), found {np.unique(ep).size} and {ep.size}")
    b = action_features(data.act_b_space, data.act_b[ep, t])
    counts = np.bincount(ep, minlength=data.mask.shape[0]).astype(np.float64)
    sums = np.zeros((data.mask.shape[0], b.shape[1]))
    np.add.at(sums, ep, b)
    z = (sums[ep] - b) / np.maximum(counts[ep] - 1, 1)[:, None]  # the episode's mean response over its other steps
    z = (z - z.mean(0)) / np.maximum(z.std(0), 1e-8)
    mean, std = act.mean(0), np.maximum(act.std(0), 1e-8)
    rng = np.random.default_rng(seed)
    ref = np.sort(rng.permutation(ep.size)[:max_reference])
    o = _standardise(obs, obs.mean(0), np.maximum(obs.std(0), 1e-8))
    residual = z[ref] - _neighbour_mean(o[ref], o[ref], z[ref], n_neighbours, ep[ref], ep[ref])

    def detector(acts: np.ndarray, threshold: float = np.inf, share: float = 0.0, null_share: float = 0.0,
                 logged: np.ndarray | None = None) -> AimedActions:
        return AimedActions(threshold, share, null_share, n_neighbours, logged, _standardise(acts[ref], mean, std),
                            residual, ep[ref], (mean, std))

    # the null: each step's action swapped with that of the step nearest in observation in another episode
    swapped = act[nearest_other_episode(o, ep, rng)]
    null = detector(swapped).scores(swapped, ep)
    threshold = float(np.quantile(null, quantile))
    flags = detector(act).scores(act, ep) > threshold
    logged = np.zeros(data.mask.shape, bool)
    logged[ep, t] = flags
    return detector(act, threshold, float(flags.mean()), float((null > threshold).mean()), logged)


__all__ = ["AimedActions", "find_aimed_actions"]
