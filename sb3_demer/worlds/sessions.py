"""A ground-truth recommendation world with discrete actions: sessions that end when the user leaves.

The counterpart of :mod:`sb3_demer.worlds.driver` for click logs.  One step is one recommendation; an episode is
one user's session of at most ``horizon`` steps, and it ends early when the user leaves, so the logged episodes
have different lengths.

**Users** (static, observed): ``budget`` in ``[0, 1]`` (the price level they are comfortable with) and
``patience`` in ``[0, 1]``.  **Items**: ``K = 5`` items of price level :data:`PRICE` ``= 0.1 .. 0.9``; a click on
item ``i`` earns the platform :data:`MARGIN` ``[i] = 1 + 2 PRICE[i]``, so the dearer items pay more but fit fewer
users.

**Platform action** ``a_A = item`` in ``Discrete(5)``.  **Response** ``a_B = (clicked, left)`` in
``MultiBinary(2)``; ``left = 1`` ends the session (:meth:`SessionTransition.terminal`, the known rule handed to a
reconstruction with the transition).

**Hidden interest** ``h`` in ``[0, 1]`` per step, never logged: the user's mood, distractions, what else is on the
screen.  It reacts to the recommendation (a good fit raises it, repeating the last item lowers it) and to
exogenous distractions::

    fit    = 1 - 2 |PRICE[item] - budget|                      (in [-1, 1])
    repeat = [item == the last recommended item]
    h      = clip(0.35 + 0.3 fit + 0.25 patience - 0.3 repeat + event + N(0, 0.12), 0, 1),
             event ~ B(p_event) U(-0.4, -0.1)

**Response**, both decisions driven by the same ``h`` (so they are correlated given the observation and the item,
which a model of ``(o, a_A) -> a_B`` with independent outputs cannot express)::

    P(clicked) = sigmoid(-0.5 + 4 (h - 0.5) + fit)
    P(left)    = sigmoid(-2.2 - 4 (h - 0.5) - 1.5 patience + 0.08 step)

**Observation** ``o_A = (budget, patience, step / T, last item one-hot (5), last clicked, clicks so far / T)``;
the next observation follows by :class:`SessionTransition`.

**Logged ("existing") policy**: with probability 0.55 the item whose price is nearest the user's budget, with 0.25
the last item again if it was clicked (else a random one), otherwise a uniformly random item.
**Platform objective**: ``MARGIN[item] x clicked`` per step (:func:`platform_reward`), summed over the session:
a policy must trade a dearer item against the click, and a lost user against both.

Logs: a training period and a later test period (``period="test"``: budgets drift down, distractions are more
frequent), in long format, see :meth:`SessionWorld.generate_logs`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

N_ITEMS = 5
PRICE = np.linspace(0.1, 0.9, N_ITEMS)
MARGIN = 1.0 + 2.0 * PRICE
OBS_NAMES = ("budget", "patience", "progress", *(f"last_item_{i}" for i in range(N_ITEMS)), "last_clicked",
             "click_rate")
ACT_A_NAMES = ("item",)
ACT_B_NAMES = ("clicked", "left")
I_PROGRESS, I_LAST_ITEM, I_LAST_CLICKED, I_CLICKS = 2, 3, 3 + N_ITEMS, 4 + N_ITEMS
#: ``progress`` is ``step / HORIZON_SCALE``: the observation's unit of time, the same for every horizon
HORIZON_SCALE = 20.0
#: the test period's drift: budgets shift down, distractions are more frequent
PERIODS = {"train": {"budget_shift": 0.0, "event_rate": 0.25}, "test": {"budget_shift": -0.1, "event_rate": 0.35}}


def item_of(act_a: np.ndarray) -> np.ndarray:
    """The recommended items ``(n,)`` (int) of platform actions ``(n, 1)`` or ``(n,)``, refused unless each is one."""
    item = np.asarray(act_a, np.float64).reshape(-1)
    if not np.isin(item, np.arange(N_ITEMS)).all():
        raise ValueError(f"act_a: expected items 0 .. {N_ITEMS - 1}, found {np.unique(item).tolist()}")
    return item.astype(np.int64)


def fit(obs: np.ndarray, item: np.ndarray) -> np.ndarray:
    """How well each item's price suits the user's budget, in ``[-1, 1]``."""
    return 1.0 - 2.0 * np.abs(PRICE[item] - obs[:, 0])


def repeated(obs: np.ndarray, item: np.ndarray) -> np.ndarray:
    """Whether the item is the one recommended at the previous step (0 at a session's first step)."""
    return obs[np.arange(obs.shape[0]), I_LAST_ITEM + item]


def hidden_interest(obs: np.ndarray, item: np.ndarray, rng: np.random.Generator, event_rate: float) -> np.ndarray:
    """The hidden interest ``h`` ``(n,)`` of users in states ``obs`` shown ``item`` (see the module docstring)."""
    n = obs.shape[0]
    event = (rng.random(n) < event_rate) * rng.uniform(-0.4, -0.1, n)
    h = 0.35 + 0.3 * fit(obs, item) + 0.25 * obs[:, 1] - 0.3 * repeated(obs, item) + event + rng.normal(0, 0.12, n)
    return np.clip(h, 0.0, 1.0)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def response_probabilities(obs: np.ndarray, item: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(P(clicked), P(left))`` per row given the hidden interest."""
    step = obs[:, I_PROGRESS] * HORIZON_SCALE
    clicked = _sigmoid(-0.5 + 4.0 * (h - 0.5) + fit(obs, item))
    left = _sigmoid(-2.2 - 4.0 * (h - 0.5) - 1.5 * obs[:, 1] + 0.08 * step)
    return clicked, left


def platform_reward(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """The platform's revenue per step: the item's margin when it is clicked."""
    return (MARGIN[item_of(act_a)] * (np.asarray(act_b)[:, 0] > 0.5)).astype(np.float64)


class SessionTransition:
    """The known dynamics of a session's observation, and where a session ends (the user leaves).

    ``transition(obs, act_a, act_b) -> next_obs``: one more step, the item just shown becomes the last item, its
    click the last click.  ``terminal(obs, act_a, act_b) -> (n,) bool``: ``left == 1``.
    """

    def __call__(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        item, b = item_of(act_a), np.asarray(act_b, np.float32)
        out = obs.copy()
        out[:, I_PROGRESS] = obs[:, I_PROGRESS] + 1.0 / HORIZON_SCALE
        out[:, I_LAST_ITEM : I_LAST_ITEM + N_ITEMS] = 0.0
        out[np.arange(obs.shape[0]), I_LAST_ITEM + item] = 1.0
        out[:, I_LAST_CLICKED] = b[:, 0]
        out[:, I_CLICKS] = obs[:, I_CLICKS] + b[:, 0] / HORIZON_SCALE
        return out

    def terminal(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
        return np.asarray(act_b)[:, 1] > 0.5


session_transition = SessionTransition()


def logged_policy(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The existing recommender: items ``(n, 1)`` (see the module docstring)."""
    n = obs.shape[0]
    nearest = np.abs(PRICE[None, :] - obs[:, :1]).argmin(axis=1)
    last = obs[:, I_LAST_ITEM : I_LAST_ITEM + N_ITEMS]
    has_last_click = (obs[:, I_LAST_CLICKED] > 0.5) & (last.sum(axis=1) > 0)
    repeat = np.where(has_last_click, last.argmax(axis=1), rng.integers(0, N_ITEMS, n))
    u = rng.random(n)
    item = np.where(u < 0.55, nearest, np.where(u < 0.8, repeat, rng.integers(0, N_ITEMS, n)))
    return item[:, None].astype(np.float32)


@dataclass
class SessionWorld:
    """The true world: users, their hidden interest and their clicks and exits.

    :param n_users: users (one session each per period)
    :param horizon: the longest session, in steps
    :param seed: seed of the users and of every simulated step
    """

    n_users: int = 3000
    horizon: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_users < 1 or self.horizon < 1:
            raise ValueError(f"n_users, horizon: expected >= 1, found {self.n_users}, {self.horizon}")
        rng = np.random.default_rng(self.seed)
        self.budget = rng.beta(2.0, 2.0, self.n_users)
        self.patience = rng.uniform(0.0, 1.0, self.n_users)

    @staticmethod
    def _period(period: str) -> dict[str, float]:
        if period not in PERIODS:
            raise ValueError(f"period: expected one of {list(PERIODS)}, found {period!r}")
        return PERIODS[period]

    def initial_obs(self, period: str = "train", users: np.ndarray | None = None) -> np.ndarray:
        """First observations ``(n, 10)``: no item shown yet."""
        idx = np.arange(self.n_users) if users is None else np.asarray(users)
        obs = np.zeros((idx.size, len(OBS_NAMES)), np.float32)
        obs[:, 0] = np.clip(self.budget[idx] + self._period(period)["budget_shift"], 0.0, 1.0)
        obs[:, 1] = self.patience[idx]
        return obs

    def step(self, obs: np.ndarray, act_a: np.ndarray, rng: np.random.Generator,
             period: str = "train") -> tuple[np.ndarray, np.ndarray]:
        """One recommendation for every row: ``(hidden h (n,), response (n, 2))``."""
        item = item_of(act_a)
        h = hidden_interest(np.asarray(obs, np.float64), item, rng, self._period(period)["event_rate"])
        p_click, p_leave = response_probabilities(np.asarray(obs, np.float64), item, h)
        n = h.shape[0]
        return h, np.stack([rng.random(n) < p_click, rng.random(n) < p_leave], axis=1).astype(np.float32)

    def rollout(self, policy: Any = None, period: str = "train", seed: int = 0,
                users: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Every (or ``users``') session under a platform ``policy`` ``obs (n, 10) -> items (n, 1)`` (default: the
        logged one): padded arrays ``obs``, ``act_a``, ``act_b``, ``h`` ``(n, T, dim)`` and ``lengths`` ``(n,)``."""
        self._period(period)
        rng = np.random.default_rng((self.seed, seed, list(PERIODS).index(period)))
        obs = self.initial_obs(period, users)
        n, T = obs.shape[0], self.horizon
        out = {k: np.zeros((n, T, d), np.float32) for k, d in (("obs", len(OBS_NAMES)), ("act_a", 1), ("act_b", 2),
                                                                ("h", 1))}
        lengths = np.zeros(n, np.int64)
        running = np.ones(n, bool)
        for t in range(T):
            a = logged_policy(obs, rng) if policy is None else np.asarray(policy(obs), np.float32).reshape(n, 1)
            h, b = self.step(obs, a, rng, period)
            keep = running[:, None]
            out["obs"][:, t] = np.where(keep, obs, 0.0)
            out["act_a"][:, t] = np.where(keep, a, 0.0)
            out["act_b"][:, t] = np.where(keep, b, 0.0)
            out["h"][:, t, 0] = np.where(running, h, 0.0)
            lengths += running
            running &= ~session_transition.terminal(obs, a, b)
            obs = session_transition(obs, a, b)
        out["lengths"] = lengths
        return out

    def generate_logs(self, period: str = "train", seed: int = 0) -> Any:
        """The logged policy's sessions as a long-format ``pandas.DataFrame`` (no hidden interest column).

        Columns: ``session_id``, ``step``, the observation columns (float), ``item`` (int), ``clicked`` and
        ``left`` (bool), and ``revenue``; one row per step a session lasted.
        """
        import pandas as pd

        run = self.rollout(None, period, seed)
        mask = np.arange(self.horizon)[None, :] < run["lengths"][:, None]
        ep, t = np.nonzero(mask)
        offset = self.n_users if period == "test" else 0
        table: dict[str, Any] = {"session_id": ep + offset, "step": t}
        for i, name in enumerate(OBS_NAMES):
            table[name] = run["obs"][ep, t, i]
        table["item"] = run["act_a"][ep, t, 0].astype(np.int64)
        table["clicked"] = run["act_b"][ep, t, 0] > 0.5
        table["left"] = run["act_b"][ep, t, 1] > 0.5
        table["revenue"] = platform_reward(run["obs"][ep, t], run["act_a"][ep, t], run["act_b"][ep, t])
        return pd.DataFrame(table)


class TrueSessionResponse:
    """The true world as a response model (a reconstruction's interface), answered by :class:`SessionWorld`.

    ``ReconstructedVecEnv(TrueSessionResponse(...), session_transition, platform_reward, ...)`` trains an oracle on
    the same start states as the simulators; it is also a batched ``(obs, act_a) -> act_b`` callable.

    :param world: the :class:`SessionWorld`
    :param spec: start states, lengths and units of the sessions to simulate (e.g. ``logs.spec()``)
    :param period: ``"train"`` or ``"test"`` dynamics
    :param seed: seed of the world's randomness
    """

    def __init__(self, world: SessionWorld, spec: Any, period: str = "test", seed: int = 0) -> None:
        world._period(period)
        self.world, self.spec, self.period = world, spec, period
        self.rng = np.random.default_rng(seed)

    def predict_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = False,
                         generator: Any = None) -> np.ndarray:
        """The users' responses ``(n, 2)`` (the hidden interest and the decisions always sampled)."""
        return self.world.step(np.asarray(obs, np.float64), act_a, self.rng, self.period)[1]

    def __call__(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        return self.predict_action_b(obs, act_a)
