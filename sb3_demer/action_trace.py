"""Traces of the platform's own past actions as observation columns (``ActionTrace``).

A user's response can depend on what the platform showed before (fatigue from the same kind of item, habituation
to a price), and a logged observation often holds no record of it.  A world that cannot see the action history
cannot represent such an effect, and a policy trained in it exploits the omission: it repeats whatever pays once
as if it paid every time.  The platform knows what it showed, so the history is not hidden: ``ActionTrace`` appends
exponentially decayed traces of the past actions to the observation,

.. math::

    z_{d, 0} = 0, \\qquad z_{d, t+1} = d\\, z_{d, t} + (1 - d)\\, a_{A, t} \\qquad \\text{for each decay } d,

so the traces move with the platform's actions only, by a known rule.  With ``features="sorted"`` the trace is of
the action's coordinates sorted in descending order, ``a_(1) >= ... >= a_(K)``: the *shape* of past actions (one
coordinate far above the rest, or all alike) without *which* coordinate was which.  That is the history to keep
where the coordinates are interchangeable items and the logged policy aimed some actions at a hidden state (the
item a user likes): the history of which items were shown then tells what the user likes, as the aimed action does,
while the history of how concentrated the shown items were does not, when every aimed action has the same shape
(fatigue from showing one kind of item, whichever it is).  The traces widen the logs
(:meth:`ActionTrace.dataset`), wraps the known transition (:meth:`ActionTrace.transition`), and lets a policy that
reads the traces act on the untraced observation of a real system (:meth:`ActionTrace.policy`, which keeps the
traces of its own actions).

.. code-block:: python

    trace = ActionTrace(decays=(0.5, 0.9))
    logs, transition = trace.dataset(logs), trace.transition(transition)
    world = DEMER(logs, transition, ...)            # every network reads the traces beside o_A
    deployed = trace.policy(platform_policy, act_dim=5, low=-1.0, high=1.0)   # on the real system's observation

With ``WorldConfig(response_obs="exogenous")`` the traces are among the columns the response keeps (they do not
move with the responses, :func:`~sb3_demer.exogenous.endogenous_columns`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_demer.data import TrajectoryDataset


#: what a trace follows: each action coordinate as logged, or the coordinates sorted in descending order
FEATURES = ("actions", "sorted")


def _decays(decays: Sequence[float]) -> tuple[float, ...]:
    out = tuple(float(d) for d in decays)
    if not out:
        raise ValueError("decays: expected at least one decay in [0, 1), found none")
    bad = [d for d in out if not 0.0 <= d < 1.0]
    if bad:
        raise ValueError(f"decays: expected values in [0, 1), found {bad}")
    if len(set(out)) != len(out):
        raise ValueError(f"decays: expected distinct values, found {list(out)}")
    return out


@dataclass(frozen=True)
class ActionTrace:
    """Exponentially decayed traces of the platform's past actions, one per decay and action column, appended to the
    observation (module docstring).

    :param decays: each trace's decay ``d`` in ``[0, 1)`` (``0``: the previous action itself); the traces follow the
        observation's columns in this order, each holding every action column
    :param features: what each trace follows (:data:`FEATURES`): ``"actions"``, each action coordinate;
        ``"sorted"``, the coordinates sorted in descending order (the actions' shape, not which coordinate was
        which; module docstring)
    """

    decays: tuple[float, ...] = (0.5, 0.9)
    features: str = "actions"

    def __post_init__(self) -> None:
        object.__setattr__(self, "decays", _decays(self.decays))
        if self.features not in FEATURES:
            raise ValueError(f"features: expected one of {list(FEATURES)}, found {self.features!r}")

    def featurise(self, act_a: np.ndarray) -> np.ndarray:
        """What the traces follow of actions ``act_a`` ``(n, act_dim)``: the actions, or their sorted coordinates."""
        act = np.asarray(act_a, np.float64)
        return act if self.features == "actions" else -np.sort(-act, axis=1)

    def width(self, act_dim: int) -> int:
        """How many columns the traces add for actions of width ``act_dim``."""
        return len(self.decays) * int(act_dim)

    def names(self, act_names: Sequence[str]) -> list[str]:
        """The added columns' names: ``trace<d>_<action column>`` (``trace<d>_rank<j>`` for sorted coordinates)."""
        cols = list(act_names) if self.features == "actions" else [f"rank{j + 1}" for j in range(len(act_names))]
        return [f"trace{d:g}_{a}" for d in self.decays for a in cols]

    def step(self, traces: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        """The traces ``(n, width)`` after actions ``act_a`` ``(n, act_dim)`` from ``traces``."""
        traces = np.asarray(traces, np.float64)
        act = np.asarray(act_a, np.float64).reshape(traces.shape[0], -1)
        k = act.shape[1]
        if traces.shape[1] != self.width(k):
            raise ValueError(f"traces: expected {self.width(k)} columns for actions of width {k}, found "
                             f"{traces.shape[1]}")
        d = np.repeat(np.asarray(self.decays), k)[None]
        return d * traces + (1.0 - d) * np.tile(self.featurise(act), len(self.decays))

    # ------------------------------------------------------------------------------------------ logs
    def dataset(self, data: TrajectoryDataset) -> TrajectoryDataset:
        """The logs with the traces of their own platform actions after the observation's columns (a new dataset;
        ``data`` is not modified).  Each episode's traces start at zero."""
        n, horizon, k = data.act_a.shape
        traces = np.zeros((n, horizon, self.width(k)))
        for t in range(1, horizon):
            traces[:, t] = self.step(traces[:, t - 1], data.act_a[:, t - 1])
        names = None
        if data.feature_names is not None:
            names = dict(data.feature_names)
            if "obs" in names:
                act_names = names.get("act_a", [f"a{j}" for j in range(k)])
                names["obs"] = [*names["obs"], *self.names(act_names)]
        obs = np.concatenate([data.obs, traces.astype(data.obs.dtype)], axis=2)
        return TrajectoryDataset(obs, data.act_a, data.act_b, lengths=data.lengths, episode_ids=data.episode_ids,
                                 feature_names=names, act_a_space=data.act_a_space, act_b_space=data.act_b_space)

    def followed(self, data: TrajectoryDataset) -> TrajectoryDataset:
        """The logs with each platform action replaced by what the traces follow (a new dataset).  Run
        :func:`~sb3_demer.confounding.confounding_test` on it to ask whether the traces can carry the hidden state:
        a feature of the logged actions that predicts the *past* responses beyond the observation was chosen by
        what drove them, and so is its history."""
        n, horizon, k = data.act_a.shape
        feats = self.featurise(data.act_a.reshape(-1, k)).reshape(n, horizon, k).astype(data.act_a.dtype)
        names = None if data.feature_names is None else dict(data.feature_names)
        if names is not None and "act_a" in names and self.features != "actions":
            names["act_a"] = [f"rank{j + 1}" for j in range(k)]
        return TrajectoryDataset(data.obs, feats, data.act_b, lengths=data.lengths, episode_ids=data.episode_ids,
                                 feature_names=names, act_a_space=data.act_a_space, act_b_space=data.act_b_space)

    # ------------------------------------------------------------------------------------------ dynamics
    def transition(self, base: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> TracedTransition:
        """The known transition of the widened observation (``base`` moves the original columns)."""
        return TracedTransition(self, base)

    def policy(self, base: Any, act_dim: int, low: Any = None, high: Any = None) -> TracedPolicy:
        """A policy reading the widened observation, to run on the original one (:class:`TracedPolicy`)."""
        return TracedPolicy(self, base, act_dim, low, high)


class TracedTransition:
    """``(obs, act_a, act_b) -> next obs`` on observations widened by an :class:`ActionTrace`: the original columns
    moved by the base transition, the traces by the actions.  The base's ``terminal`` rule, if any, is kept.

    :param trace: the traces' decays
    :param base: the transition of the original observation
    """

    def __init__(self, trace: ActionTrace, base: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> None:
        if isinstance(base, TracedTransition):
            raise ValueError("base: this transition already moves action traces; wrap the original transition once")
        self.trace, self.base = trace, base
        terminal = getattr(base, "terminal", None)
        if terminal is not None:
            self.terminal = lambda obs, act_a, act_b: terminal(self._split(obs, act_a)[0], act_a, act_b)

    def _split(self, obs: np.ndarray, act_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(obs)
        w = self.trace.width(np.asarray(act_a).reshape(obs.shape[0], -1).shape[1])
        if obs.shape[1] <= w:
            raise ValueError(f"obs: expected the original columns and {w} trace columns, found {obs.shape[1]} columns")
        return obs[:, :-w], obs[:, -w:]

    def __call__(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
        original, traces = self._split(obs, act_a)
        moved = np.asarray(self.base(original, act_a, act_b))
        return np.concatenate([moved, self.trace.step(traces, act_a).astype(moved.dtype)], axis=1)


class TracedPolicy:
    """A policy trained on observations widened by an :class:`ActionTrace`, run on the original observation: it keeps
    the traces of its own actions, from zero at the first call, each call one step of the same rows (a batched
    callable ``obs -> act_a``; :meth:`reset` starts new episodes).

    :param trace: the traces' decays
    :param base: the policy, a callable or an object with SB3's ``predict`` (its deterministic action)
    :param act_dim: the width of its actions
    :param low: where the system clips the actions it takes (the traces hold the clipped ones): the lower bound
        (``None``: not clipped)
    :param high: the upper bound
    """

    def __init__(self, trace: ActionTrace, base: Any, act_dim: int, low: Any = None, high: Any = None) -> None:
        self.trace, self.base, self.act_dim, self.low, self.high = trace, base, int(act_dim), low, high
        self._traces: np.ndarray | None = None

    def reset(self) -> None:
        """Every row starts a new episode at the next call."""
        self._traces = None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        if self._traces is None or self._traces.shape[0] != obs.shape[0]:
            self._traces = np.zeros((obs.shape[0], self.trace.width(self.act_dim)))
        wide = np.concatenate([obs, self._traces.astype(np.float32)], axis=1)
        act = self.base(wide) if callable(self.base) else self.base.predict(wide, deterministic=True)[0]
        act = np.asarray(act, np.float32).reshape(obs.shape[0], self.act_dim)
        if self.low is not None or self.high is not None:
            act = np.clip(act, self.low, self.high)
        self._traces = self.trace.step(self._traces, act)
        return act
