"""A ground-truth recommender whose logged policy read what the logs don't: the users' hidden interest.

The world where confounding by the logging policy decides whether a rebuilt world can train a better policy.  One
step is one slate; an episode is one user's session of ``horizon`` slates.

**Hidden user state** (never logged), persistent and evolving over a session:

* ``interest`` in ``0 .. K-1`` (``K = 5`` topics): the topic the user came for; it moves to a random topic with
  probability :data:`SWITCH` per step;
* ``boredom`` in ``[0, 1]``: ``boredom' = 0.8 boredom + 0.2 max(share)``, fatigue from slates that show one topic
  only.

**Platform action** ``a_A`` in ``[-1, 1]^K``: a score per topic; the slate shows topic ``j`` with the share
``share = softmax(TEMPERATURE a_A)`` (a score of ``+1`` on one topic and ``-1`` elsewhere shows that topic 97% of
the slate).  **Response** ``a_B`` in ``{0, 1}^K`` (``MultiBinary(K)``): a click on each topic's items, independently,

.. math::

    P(\\text{click}_j) = \\sigma(-3.5 + 5.5\\, \\text{share}_j\\, \\text{affinity}_j - 1.5\\, \\text{boredom}),
    \\qquad \\text{affinity}_j = 1 \\text{ if } j = \\text{interest else } 0.15 .

A slate focused on the user's topic earns about 0.6 clicks; a slate focused on another topic about 0.04; a uniformly
random one about 0.1.  **Observation** ``o_A = (recent clicks per topic (K), progress)``: clicks decay by
:data:`DECAY` per step, ``recent' = DECAY recent + a_B``; ``progress = step / horizon``.  The transition is exact and
known (:func:`recommender_transition`); the observation reveals the interest only through the clicks it earned.

**Logged policy** (:func:`logged_policy`), the knob ``confounding`` in ``[0, 1]``: with that probability per step it
focuses the slate on the user's *hidden* interest (``+1`` there, ``-1`` elsewhere, a little noise), otherwise it
explores with uniformly random scores.  At ``confounding = 0`` the logs are unconfounded (random actions); above it
the focused slates in the logs were chosen *because* they matched the interest, so a model of
``p(a_B | o_A, a_A)`` learns that focused slates earn clicks, whatever the topic.

**References** (:func:`reference_policies`): the logged policy, uniformly random scores, and a heuristic reading the
observation only (focus on the topic clicked most recently; random scores before the first click).  The platform's
objective is the number of clicks (:func:`platform_reward`).  Logs: a training period and a test period (fresh users,
the same dynamics), see :meth:`RecommenderWorld.generate_logs`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_demer.worlds.rows import RowStates

N_TOPICS = 5
TEMPERATURE = 2.5
SWITCH = 0.02
DECAY = 0.7
BASE, GAIN, BORE, OFF_AFFINITY = -3.5, 5.5, 1.5, 0.15
OBS_NAMES = (*(f"recent_{j}" for j in range(N_TOPICS)), "progress")
ACT_A_NAMES = tuple(f"score_{j}" for j in range(N_TOPICS))
ACT_B_NAMES = tuple(f"click_{j}" for j in range(N_TOPICS))
I_PROGRESS = N_TOPICS
PERIODS = ("train", "test")


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def shares(act_a: np.ndarray) -> np.ndarray:
    """The slate's share of each topic ``(n, K)`` for scores ``(n, K)`` (clipped to ``[-1, 1]``)."""
    z = TEMPERATURE * np.clip(np.asarray(act_a, np.float64), -1.0, 1.0)
    z = np.exp(z - z.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


def slate_shares(act_a: Any) -> Any:
    """:func:`shares` of a torch tensor ``(n, K)``: the platform's own map from its scores to the slate, for a world
    whose response is linear in it (``WorldConfig(action_effect="mapped",
    action_map="sb3_demer.worlds.recommender:slate_shares")``)."""
    import torch

    return torch.softmax(TEMPERATURE * act_a.clamp(-1.0, 1.0), dim=1)


def click_probabilities(act_a: np.ndarray, interest: np.ndarray, boredom: np.ndarray) -> np.ndarray:
    """``P(click_j)`` ``(n, K)`` given the hidden state (see the module docstring)."""
    s = shares(act_a)
    affinity = np.full_like(s, OFF_AFFINITY)
    affinity[np.arange(s.shape[0]), interest] = 1.0
    return _sigmoid(BASE + GAIN * s * affinity - BORE * boredom[:, None])


def platform_reward(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """Clicks per slate."""
    return np.asarray(act_b, np.float64).sum(axis=1)


def recommender_transition(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray, horizon: int = 30) -> np.ndarray:
    """The known dynamics of the observation: recent clicks decay and add this slate's, progress advances."""
    obs = np.asarray(obs, np.float32)
    out = obs.copy()
    out[:, :N_TOPICS] = DECAY * obs[:, :N_TOPICS] + np.asarray(act_b, np.float32)
    out[:, I_PROGRESS] = obs[:, I_PROGRESS] + 1.0 / horizon
    return out


class RecommenderTransition:
    """:func:`recommender_transition` for sessions of ``horizon`` slates (the progress unit)."""

    def __init__(self, horizon: int = 30) -> None:
        self.horizon = int(horizon)

    def __call__(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
        return recommender_transition(obs, act_a, act_b, self.horizon)


def focused(topic: np.ndarray) -> np.ndarray:
    """Scores ``(n, K)`` focusing a slate on ``topic`` ``(n,)``: ``+1`` there, ``-1`` elsewhere."""
    a = -np.ones((np.asarray(topic).shape[0], N_TOPICS), np.float32)
    a[np.arange(a.shape[0]), topic] = 1.0
    return a


def logged_policy(obs: np.ndarray, interest: np.ndarray, confounding: float, rng: np.random.Generator) -> np.ndarray:
    """The logged policy's scores ``(n, K)``: focused on the hidden ``interest`` with probability ``confounding``,
    else uniformly random."""
    n = obs.shape[0]
    target = np.clip(focused(interest) + rng.normal(0.0, 0.1, (n, N_TOPICS)), -1.0, 1.0)
    explore = rng.uniform(-1.0, 1.0, (n, N_TOPICS))
    return np.where((rng.random(n) < confounding)[:, None], target, explore).astype(np.float32)


class RandomPolicy:
    """Uniformly random scores (a seeded batched callable ``obs -> act_a``)."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, (np.asarray(obs).shape[0], N_TOPICS)).astype(np.float32)


class RecentClicksHeuristic:
    """The observation-only heuristic: focus on the topic with the most recent clicks; random scores before any."""

    def __init__(self, seed: int = 0) -> None:
        self.random = RandomPolicy(seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float64)
        recent = obs[:, :N_TOPICS]
        return np.where((recent.max(axis=1) > 0)[:, None], focused(recent.argmax(axis=1)), self.random(obs))


@dataclass
class RecommenderWorld:
    """The true world: users with a hidden, persistent interest and boredom, and their clicks.

    :param n_users: users (one session each per period)
    :param horizon: slates per session
    :param confounding: the logged policy's probability of focusing on the hidden interest, in ``[0, 1]``
    :param seed: seed of the users and of every simulated step
    """

    n_users: int = 1000
    horizon: int = 30
    confounding: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_users < 1 or self.horizon < 1:
            raise ValueError(f"n_users, horizon: expected >= 1, found {self.n_users}, {self.horizon}")
        if not 0.0 <= self.confounding <= 1.0:
            raise ValueError(f"confounding: expected a value in [0, 1], found {self.confounding}")
        self.transition = RecommenderTransition(self.horizon)

    def _users(self, period: str) -> np.random.Generator:
        if period not in PERIODS:
            raise ValueError(f"period: expected one of {list(PERIODS)}, found {period!r}")
        return np.random.default_rng((self.seed, PERIODS.index(period)))

    def initial_state(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Hidden states of ``n`` users at a session's start: a uniformly random interest, no boredom."""
        return {"interest": rng.integers(0, N_TOPICS, n), "boredom": np.zeros(n)}

    def initial_obs(self, n: int) -> np.ndarray:
        """First observations ``(n, K + 1)``: no clicks yet."""
        return np.zeros((n, len(OBS_NAMES)), np.float32)

    @staticmethod
    def step(act_a: np.ndarray, state: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """Clicks ``(n, K)`` on slates ``act_a`` ``(n, K)``; ``state`` moves one step in place."""
        n = act_a.shape[0]
        p = click_probabilities(act_a, state["interest"], state["boredom"])
        clicks = (rng.random(p.shape) < p).astype(np.float32)
        state["boredom"] = 0.8 * state["boredom"] + 0.2 * shares(act_a).max(axis=1)
        switch = rng.random(n) < SWITCH
        state["interest"] = np.where(switch, rng.integers(0, N_TOPICS, n), state["interest"])
        return clicks

    def rollout(self, policy: Any = None, period: str = "train", seed: int = 0, n: int | None = None
                ) -> dict[str, np.ndarray]:
        """Sessions of ``n`` users (default ``n_users``) under ``policy`` ``obs (n, K+1) -> act_a (n, K)`` (``None``:
        the logged policy, which reads the hidden interest): ``obs``, ``act_a``, ``act_b`` ``(n, T, dim)``,
        ``interest`` ``(n, T)`` and ``returns`` ``(n,)``."""
        users = self._users(period)
        n = self.n_users if n is None else int(n)
        state = self.initial_state(n, users)
        rng = np.random.default_rng((self.seed, seed, PERIODS.index(period), 1))
        obs, T = self.initial_obs(n), self.horizon
        out = {k: np.zeros((n, T, d), np.float32) for k, d in (("obs", len(OBS_NAMES)), ("act_a", N_TOPICS),
                                                                ("act_b", N_TOPICS))}
        out["interest"] = np.zeros((n, T), np.int64)
        for t in range(T):
            if policy is None:
                a = logged_policy(obs, state["interest"], self.confounding, rng)
            else:
                a = np.clip(np.asarray(policy(obs), np.float32).reshape(n, N_TOPICS), -1.0, 1.0)
            out["obs"][:, t], out["act_a"][:, t], out["interest"][:, t] = obs, a, state["interest"]
            b = self.step(a, state, rng)
            out["act_b"][:, t] = b
            obs = self.transition(obs, a, b)
        out["returns"] = out["act_b"].sum(axis=(1, 2)).astype(np.float64)
        return out

    def generate_logs(self, period: str = "train", seed: int = 0) -> Any:
        """The logged policy's sessions as a long-format ``pandas.DataFrame`` (no hidden column): ``session_id``,
        ``step``, the observation columns, the scores (float) and the clicks (bool)."""
        import pandas as pd

        run = self.rollout(None, period, seed)
        n, T = run["obs"].shape[:2]
        ep, t = np.divmod(np.arange(n * T), T)
        table: dict[str, Any] = {"session_id": ep + (self.n_users if period == "test" else 0), "step": t}
        for group, names in (("obs", OBS_NAMES), ("act_a", ACT_A_NAMES)):
            for i, name in enumerate(names):
                table[name] = run[group][ep, t, i]
        for i, name in enumerate(ACT_B_NAMES):
            table[name] = run["act_b"][ep, t, i] > 0.5
        return pd.DataFrame(table)


class TrueRecommenderResponse(RowStates):
    """The true world as a response model (a reconstruction's interface): each row is one user whose hidden state
    carries over from call to call until ``start_episodes`` restarts it (:class:`~sb3_demer.worlds.rows.RowStates`).

    ``ReconstructedVecEnv(TrueRecommenderResponse(...), world.transition, platform_reward, ...)`` trains an oracle
    on the same start states as the rebuilt worlds, and :func:`~sb3_demer.evaluation.metrics.policy_return`
    evaluates a policy in it.

    :param world: the :class:`RecommenderWorld`
    :param spec: start states, lengths and units of the sessions to simulate (e.g. ``logs.spec()``)
    :param seed: seed of the users and of the clicks
    """

    def __init__(self, world: RecommenderWorld, spec: Any, seed: int = 0) -> None:
        self.world, self.spec = world, spec
        super().__init__(seed)

    def predict_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = False,
                         generator: Any = None) -> np.ndarray:
        """The users' clicks ``(n, K)`` (always sampled: the true world has no mean response)."""
        act_a = np.asarray(act_a, np.float64)
        state = self.states(act_a.shape[0], lambda rows: self.world.initial_state(rows.size, self.rng))
        return self.world.step(act_a, state, self.rng)

    def __call__(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        return self.predict_action_b(obs, act_a)


def reference_policies(seed: int = 0) -> dict[str, Any]:
    """The observation-only references: ``random`` and ``heuristic`` (the logged policy needs the hidden state:
    :meth:`RecommenderWorld.rollout` with ``policy=None``)."""
    return {"random": RandomPolicy(seed), "heuristic": RecentClicksHeuristic(seed)}
