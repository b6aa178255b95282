"""A ground-truth ride-hailing world for driver program recommendation (paper §4), with a hidden confounder.

The paper's real data is private; this world plays its role and, unlike the real one, can be asked what really
happens under any program.  One step is one day; an episode is ``horizon`` days of one driver.

**Drivers** (static, observed): ``tenure`` (years), ``premium`` (vehicle class, 0/1), ``home_demand`` (order rate
of the home area, relative), ``activity`` (share of a full working day the driver usually drives) and
``bonus_sens`` (how much bonuses move the driver), drawn per city.  Three cities of different scale and demand
(:data:`CITIES`).

**Program** ``a_P = (target, bonus)``: a daily order target in ``[5, 40]`` and a bonus in ``[0, 40]`` paid when
the target is met.

**Hidden confounder** ``h`` in ``[0, 1]`` per driver-day, never logged: competitor pressure and local events.  It
reacts to the driver (active drivers are courted more) and to the program (an attractive, reachable bonus lowers
it), and it is stochastic (city events, noise)::

    feasible = exp(-max(0, target - usual) / 5)         usual = 0.6 last_fos + 0.4 typical_fos
    appeal   = bonus_sens * bonus / 40 * feasible
    h        = clip(event + 0.3 activity + 0.4 (1 - 2 appeal) + N(0, 0.1), 0, 1),  event ~ B(p_city) U(0.2, 0.6)

**Response** ``a_D = (fos, hours)``::

    rate  = home_demand * city_demand * (1 + 0.25 premium) * (1.15 on weekends)       orders per hour
    hours = clip(10 activity (1 + 0.5 appeal) (1 - 0.6 h) + N(0, 0.5), 0, 14)
    fos   = max(0, hours rate (1 + 0.2 appeal) + N(0, 1)), then drivers within 20% of the target with
            appeal > 0.2 push to it
    income (TDIs) = fare (1 + 0.3 premium) fos + bonus * [fos >= target]

**Persistent variant** (``DriverWorld(hidden="persistent")``; the default ``"daily"`` world above is unchanged):
the hidden pressure is a per-driver state carried from day to day, which a one-day model of ``(o, a_P) -> a_D``
cannot see.  A competitor promotion is a two-state Markov chain per driver that lasts
``1 / (1 - PROMO_STAY) = 5`` days on average (its strength ``U(0.2, 0.6)`` drawn at its start, its daily start
probability set so that the share of driver-days under a promotion equals the city's event rate), and the pressure
is an AR(1) process that reacts to the programs with a lag::

    level = 0.3 activity + 0.4 (1 - 2 appeal)
    p_t   = PERSISTENCE p_{t-1} + (1 - PERSISTENCE) level + N(0, 0.1 sqrt(1 - PERSISTENCE^2))
    h_t   = clip(p_t + promotion_t, 0, 1)

so a bonus today lowers the pressure of the next days too, and a promotion depresses hours for several days in a
row.  An episode starts from ``p = 0.3 activity + 0.4`` (no program yet) and the chain's stationary state.

**Observation** ``o_P`` = static features, city one-hot, day of week, last day's ``fos`` and ``hours``; the next
observation follows from the response by :func:`driver_transition` (the known rule handed to a reconstruction).

**Logged ("existing") policy**: ``target = 1.1 last_fos + N(0, 2)``, ``bonus = 8 + 20 bonus_sens + 10 (1 -
activity) + N(0, 4)``, clipped.  **Platform objective**: ``fos - 0.1 * bonus paid`` per driver-day
(:func:`platform_reward`), so a maximal bonus for everyone is not optimal.

Logs: a training period and a later test period (``period="test"``: demand and event rates drift), in long
format (driver id, city, day, columns), see :func:`generate_logs`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_demer.worlds.rows import RowStates

STATIC = ("tenure", "premium", "home_demand", "activity", "bonus_sens")
OBS_NAMES = (*STATIC, "city_a", "city_b", "city_c", "dow", "last_fos", "last_hours")
ACT_A_NAMES = ("target", "bonus")
ACT_B_NAMES = ("fos", "hours")
TARGET_RANGE = (5.0, 40.0)
BONUS_RANGE = (0.0, 40.0)
FARE = 2.5
BONUS_COST = 0.1
I_DOW, I_LAST_FOS, I_LAST_HOURS = 8, 9, 10


@dataclass(frozen=True)
class City:
    """A city: its default driver count, demand level and daily event probability."""

    name: str
    n_drivers: int
    demand: float
    event_rate: float


CITIES = (City("A", 3000, 1.2, 0.15), City("B", 2000, 1.0, 0.25), City("C", 1000, 0.8, 0.35))
#: test-period drift: demand and event rates move
DRIFT = {"demand": 1.05, "event_rate": 1.2}


def sample_drivers(n_per_city: tuple[int, ...], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Static features ``(n, 5)`` and city index ``(n,)`` of the drivers of each city."""
    feats, cities = [], []
    for c, n in enumerate(n_per_city):
        tenure = np.clip(rng.gamma(2.0, 1.5, n), 0.0, 10.0)
        premium = (rng.random(n) < 0.2 + 0.1 * c).astype(np.float64)
        home = np.exp(rng.normal(0.0, 0.25, n))
        activity = rng.beta(2.0 + 0.5 * c, 2.0, n)
        sens = rng.beta(2.0, 3.0, n)
        feats.append(np.stack([tenure, premium, home, activity, sens], axis=1))
        cities.append(np.full(n, c))
    return np.concatenate(feats), np.concatenate(cities)


def _typical_fos(obs: np.ndarray, demand: np.ndarray) -> np.ndarray:
    return 10.0 * obs[:, 3] * obs[:, 2] * demand * (1 + 0.25 * obs[:, 1])


def _city_index(obs: np.ndarray) -> np.ndarray:
    return np.argmax(obs[:, 5:8], axis=1)


def appeal(obs: np.ndarray, act_a: np.ndarray, demand: np.ndarray) -> np.ndarray:
    """How attractive and reachable the program is to each driver, in ``[0, 1]``."""
    usual = 0.6 * obs[:, I_LAST_FOS] + 0.4 * _typical_fos(obs, demand)
    feasible = np.exp(-np.maximum(0.0, act_a[:, 0] - usual) / 5.0)
    return obs[:, 4] * act_a[:, 1] / BONUS_RANGE[1] * feasible


def hidden_confounder(obs: np.ndarray, act_a: np.ndarray, rng: np.random.Generator, event_rate: np.ndarray,
                      demand: np.ndarray) -> np.ndarray:
    """The hidden ``h`` ``(n,)``: competitor pressure and events, reacting to the driver and the program."""
    n = obs.shape[0]
    event = (rng.random(n) < event_rate) * rng.uniform(0.2, 0.6, n)
    h = event + 0.3 * obs[:, 3] + 0.4 * (1.0 - 2.0 * appeal(obs, act_a, demand)) + rng.normal(0.0, 0.1, n)
    return np.clip(h, 0.0, 1.0)


#: the persistent variant: AR(1) coefficient of the pressure and the daily probability that a promotion goes on
PERSISTENCE, PROMO_STAY = 0.7, 0.8
HIDDEN_PROCESSES = ("daily", "persistent")


def initial_hidden_state(obs: np.ndarray, rng: np.random.Generator, event_rate: np.ndarray) -> dict[str, np.ndarray]:
    """The persistent variant's per-driver state at an episode's start: pressure, promotion on, its strength."""
    n = obs.shape[0]
    return {"pressure": 0.3 * obs[:, 3] + 0.4, "promo": rng.random(n) < event_rate,
            "strength": rng.uniform(0.2, 0.6, n)}


def persistent_confounder(obs: np.ndarray, act_a: np.ndarray, rng: np.random.Generator, event_rate: np.ndarray,
                          demand: np.ndarray, state: dict[str, np.ndarray]) -> np.ndarray:
    """The persistent variant's hidden ``h`` ``(n,)``; ``state`` (see :func:`initial_hidden_state`) moves one day."""
    n = obs.shape[0]
    start = event_rate * (1.0 - PROMO_STAY) / (1.0 - event_rate)  # stationary share of promotion days = event_rate
    u = rng.random(n)
    onset = ~state["promo"] & (u < start)
    state["promo"] = np.where(state["promo"], u < PROMO_STAY, onset)
    state["strength"] = np.where(onset, rng.uniform(0.2, 0.6, n), state["strength"])
    level = 0.3 * obs[:, 3] + 0.4 * (1.0 - 2.0 * appeal(obs, act_a, demand))
    noise = rng.normal(0.0, 0.1 * np.sqrt(1.0 - PERSISTENCE**2), n)
    state["pressure"] = PERSISTENCE * state["pressure"] + (1.0 - PERSISTENCE) * level + noise
    return np.clip(state["pressure"] + state["promo"] * state["strength"], 0.0, 1.0)


def response(obs: np.ndarray, act_a: np.ndarray, h: np.ndarray, rng: np.random.Generator | None,
             demand: np.ndarray) -> np.ndarray:
    """The driver's ``(fos, hours)`` ``(n, 2)``; ``rng=None`` gives the noise-free response."""
    n = obs.shape[0]
    noise = (lambda s: rng.normal(0.0, s, n)) if rng is not None else (lambda s: np.zeros(n))
    ap = appeal(obs, act_a, demand)
    weekend = (obs[:, I_DOW] >= 5).astype(np.float64)
    rate = obs[:, 2] * demand * (1 + 0.25 * obs[:, 1]) * (1 + 0.15 * weekend)
    hours = np.clip(10.0 * obs[:, 3] * (1 + 0.5 * ap) * (1 - 0.6 * h) + noise(0.5), 0.0, 14.0)
    fos = np.maximum(0.0, hours * rate * (1 + 0.2 * ap) + noise(1.0))
    target = act_a[:, 0]
    push = (fos < target) & (fos >= 0.8 * target) & (ap > 0.2)
    fos = np.where(push, target, fos)
    return np.stack([fos, hours], axis=1)


def income(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """Total driver income (TDIs) ``(n,)``: fares plus the bonus when the target is met."""
    met = act_b[:, 0] >= act_a[:, 0]
    return FARE * (1 + 0.3 * obs[:, 1]) * act_b[:, 0] + act_a[:, 1] * met


def platform_reward(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """The platform's objective per driver-day: finished orders minus 0.1 x the bonus it pays."""
    met = act_b[:, 0] >= act_a[:, 0]
    return act_b[:, 0] - BONUS_COST * act_a[:, 1] * met


def driver_transition(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """The known rule from a day's response to the next observation: static features stay, the day advances."""
    out = np.array(obs, dtype=np.float32, copy=True)
    out[:, I_DOW] = np.mod(np.rint(obs[:, I_DOW]) + 1, 7)
    out[:, I_LAST_FOS] = act_b[:, 0]
    out[:, I_LAST_HOURS] = act_b[:, 1]
    return out


#: standard deviations of the logged policy's exploration noise on ``(target, bonus)``
LOGGED_NOISE = (2.0, 4.0)


def clip_program(act_a: np.ndarray) -> np.ndarray:
    """Programs ``(n, 2)`` clipped to the target and bonus ranges (float64)."""
    act_a = np.asarray(act_a, np.float64)
    return np.stack([np.clip(act_a[:, 0], *TARGET_RANGE), np.clip(act_a[:, 1], *BONUS_RANGE)], axis=1)


def logged_program(obs: np.ndarray) -> np.ndarray:
    """The logged heuristic without its exploration noise: ``(target, bonus)`` ``(n, 2)``, clipped."""
    obs = np.asarray(obs, np.float64)
    return clip_program(np.stack([1.1 * obs[:, I_LAST_FOS], 8 + 20 * obs[:, 4] + 10 * (1 - obs[:, 3])], axis=1))


def logged_policy(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The existing recommendation heuristic with exploration noise: ``(target, bonus)`` ``(n, 2)``."""
    n = obs.shape[0]
    target = np.clip(1.1 * obs[:, I_LAST_FOS] + rng.normal(0.0, LOGGED_NOISE[0], n), *TARGET_RANGE)
    bonus = np.clip(8 + 20 * obs[:, 4] + 10 * (1 - obs[:, 3]) + rng.normal(0.0, LOGGED_NOISE[1], n), *BONUS_RANGE)
    return np.stack([target, bonus], axis=1)


@dataclass
class DriverWorld:
    """The true world: drivers of three cities, their hidden confounders and responses.

    :param scale: multiplies every city's driver count (``1e-2`` for tests, ``~170`` for 10^6 drivers)
    :param horizon: days per episode
    :param seed: seed of the drivers and of every simulated day
    :param hidden: ``"daily"`` (the hidden pressure drawn afresh every day, the default) or ``"persistent"`` (a
        per-driver state carried from day to day: multi-day promotions and a lagged reaction to the programs)
    """

    scale: float = 1.0
    horizon: int = 14
    seed: int = 0
    hidden: str = "daily"

    def __post_init__(self) -> None:
        if self.hidden not in HIDDEN_PROCESSES:
            raise ValueError(f"hidden: expected one of {HIDDEN_PROCESSES}, found {self.hidden!r}")
        rng = np.random.default_rng(self.seed)
        counts = tuple(max(1, int(round(c.n_drivers * self.scale))) for c in CITIES)
        self.static, self.city = sample_drivers(counts, rng)
        self.n_drivers = len(self.city)

    def city_params(self, city: np.ndarray, period: str) -> tuple[np.ndarray, np.ndarray]:
        """``(demand, event_rate)`` per row for ``period`` ``"train"`` or ``"test"`` (drifted)."""
        if period not in ("train", "test"):
            raise ValueError(f"period: expected 'train' or 'test', found {period!r}")
        d = DRIFT if period == "test" else {"demand": 1.0, "event_rate": 1.0}
        demand = np.array([c.demand for c in CITIES])[city] * d["demand"]
        events = np.array([c.event_rate for c in CITIES])[city] * d["event_rate"]
        return demand, events

    def initial_obs(self, period: str = "train", drivers: np.ndarray | None = None) -> np.ndarray:
        """First observations ``(n, 11)``: day 0, last day's response at the driver's noise-free usual level."""
        idx = np.arange(self.n_drivers) if drivers is None else np.asarray(drivers)
        demand, _ = self.city_params(self.city[idx], period)
        obs = np.zeros((idx.size, len(OBS_NAMES)), np.float32)
        obs[:, :5] = self.static[idx]
        obs[np.arange(idx.size), 5 + self.city[idx]] = 1.0
        obs[:, I_LAST_FOS] = _typical_fos(obs, demand)
        obs[:, I_LAST_HOURS] = 10.0 * obs[:, 3]
        return obs

    @property
    def persistent(self) -> bool:
        """Whether the hidden pressure carries over from day to day (``hidden="persistent"``)."""
        return self.hidden == "persistent"

    def initial_state(self, obs: np.ndarray, rng: np.random.Generator,
                      period: str = "train") -> dict[str, np.ndarray] | None:
        """The hidden state of drivers starting an episode in states ``obs`` (``None`` in the daily world)."""
        if not self.persistent:
            return None
        _, events = self.city_params(_city_index(obs), period)
        return initial_hidden_state(obs, rng, events)

    def step(self, obs: np.ndarray, act_a: np.ndarray, rng: np.random.Generator, period: str = "train",
             state: dict[str, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One day for every row: ``(hidden h (n,), response (n, 2))`` under programs ``act_a`` ``(n, 2)``.

        :param state: the persistent variant's per-row hidden state (:meth:`initial_state`), moved one day in place
        """
        act_a = clip_program(act_a)
        demand, events = self.city_params(_city_index(obs), period)
        if self.persistent:
            if state is None:
                raise ValueError("state: the persistent world needs each row's hidden state (initial_state(...))")
            h = persistent_confounder(obs, act_a, rng, events, demand, state)
        else:
            h = hidden_confounder(obs, act_a, rng, events, demand)
        return h, response(obs, act_a, h, rng, demand)

    def rollout(self, policy: Any = None, period: str = "train", seed: int = 0,
                drivers: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """All (or ``drivers``') episodes under a platform ``policy`` ``obs (n, 11) -> (n, 2)`` (default: logged)."""
        rng = np.random.default_rng((self.seed, seed, 0 if period == "train" else 1))
        obs = self.initial_obs(period, drivers)
        n, T = obs.shape[0], self.horizon
        out = {k: np.zeros((n, T, d), np.float32) for k, d in (("obs", 11), ("act_a", 2), ("act_b", 2), ("h", 1))}
        state = self.initial_state(obs, rng, period)
        for t in range(T):
            a = logged_policy(obs, rng) if policy is None else np.asarray(policy(obs), np.float64)
            a = clip_program(a)
            h, b = self.step(obs, a, rng, period, state)
            out["obs"][:, t], out["act_a"][:, t], out["act_b"][:, t], out["h"][:, t, 0] = obs, a, b, h
            obs = driver_transition(obs, a, b)
        return out

    def generate_logs(self, period: str = "train", seed: int = 0) -> Any:
        """The logged policy's episodes as a long-format ``pandas.DataFrame`` (no hidden confounder column).

        Columns: ``driver_id``, ``city``, ``day`` (test-period days continue after the training period),
        the observation, program and response columns, and ``tdi`` (driver income).
        """
        import pandas as pd

        run = self.rollout(None, period, seed)
        n, T = run["obs"].shape[:2]
        ep, t = np.meshgrid(np.arange(n), np.arange(T), indexing="ij")
        table: dict[str, Any] = {"driver_id": ep.ravel(), "city": np.array([c.name for c in CITIES])[self.city][ep.ravel()],
                                 "day": t.ravel() + (self.horizon if period == "test" else 0)}
        for group, names in (("obs", OBS_NAMES), ("act_a", ACT_A_NAMES), ("act_b", ACT_B_NAMES)):
            flat = run[group].reshape(n * T, -1)
            for i, name in enumerate(names):
                table[name] = flat[:, i]
        obs, a, b = (run[g].reshape(n * T, -1) for g in ("obs", "act_a", "act_b"))
        table["tdi"] = income(obs, a, b)
        return pd.DataFrame(table)


class DriverWorldEnv(gym.Env):
    """One driver of the true world for a platform policy: observe ``o_P``, recommend ``(target, bonus)``.

    Reward: :func:`platform_reward`; episodes of ``horizon`` days end with ``truncated=True``; ``info`` holds the
    hidden ``h``, the response and the driver's income.

    :param world: the :class:`DriverWorld`
    :param period: ``"train"`` or ``"test"`` dynamics
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, world: DriverWorld, period: str = "train") -> None:
        world.city_params(np.zeros(1, int), period)  # validates period
        self.world, self.period = world, period
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(len(OBS_NAMES),), dtype=np.float32)
        self.action_space = spaces.Box(np.array([TARGET_RANGE[0], BONUS_RANGE[0]], np.float32),
                                       np.array([TARGET_RANGE[1], BONUS_RANGE[1]], np.float32), dtype=np.float32)
        self._obs = np.zeros(len(OBS_NAMES), np.float32)
        self._state: dict[str, np.ndarray] | None = None
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        driver = int(self.np_random.integers(self.world.n_drivers))
        self._obs = self.world.initial_obs(self.period, np.array([driver]))[0]
        self._state = self.world.initial_state(self._obs[None], self.np_random, self.period)
        self._t = 0
        return self._obs.copy(), {"driver": driver}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs = self._obs[None]
        a = np.asarray(action, np.float64).reshape(1, 2)
        a = clip_program(a)
        h, b = self.world.step(obs, a, self.np_random, self.period, self._state)
        reward = float(platform_reward(obs, a, b)[0])
        info = {"h": float(h[0]), "fos": float(b[0, 0]), "hours": float(b[0, 1]), "tdi": float(income(obs, a, b)[0])}
        self._obs = driver_transition(obs, a, b)[0]
        self._t += 1
        return self._obs.copy(), reward, False, self._t >= self.world.horizon, info


class TrueResponse(RowStates):
    """The true world as a response model: the same interface as a reconstruction, answered by :class:`DriverWorld`.

    It lets the true world stand wherever a reconstruction does: ``ReconstructedVecEnv(TrueResponse(...), ...)``
    trains an oracle platform policy on the same start states and episode lengths as a simulator, and
    :func:`~sb3_demer.evaluation.metrics.policy_return` evaluates a policy in it (``TrueResponse`` is also a plain
    batched ``(obs, act_a) -> act_b`` callable).  The hidden confounder and the noise are always sampled
    (``deterministic`` is accepted for compatibility and ignored: the true world has no mean response to use).
    In the persistent world each row is one driver whose hidden state carries over until ``start_episodes``
    restarts it (:class:`~sb3_demer.worlds.rows.RowStates`; ``reset(seed)`` restarts the randomness too).

    :param world: the :class:`DriverWorld`
    :param spec: start states, lengths and units of the episodes to simulate (e.g. ``logs.spec()``)
    :param period: ``"train"`` or ``"test"`` dynamics
    :param seed: seed of the world's randomness
    """

    def __init__(self, world: DriverWorld, spec: Any, period: str = "test", seed: int = 0) -> None:
        world.city_params(np.zeros(1, int), period)  # validates period
        self.world, self.spec, self.period = world, spec, period
        super().__init__(seed)

    def predict_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = False,
                         generator: Any = None) -> np.ndarray:
        """The drivers' responses ``(n, 2)`` to programs ``act_a`` ``(n, 2)`` in states ``obs`` ``(n, 11)``.

        In the persistent world row ``i`` is one driver from call to call (its hidden state carries over) until
        :meth:`start_episodes` restarts it; the first call, or a call with another number of rows, starts all.
        """
        obs = np.asarray(obs, np.float64)
        if self.world.persistent:
            self.states(obs.shape[0], lambda rows: self.world.initial_state(obs[rows], self.rng, self.period))
        return self.world.step(obs, np.asarray(act_a, np.float64), self.rng, self.period,
                               self.state)[1].astype(np.float32)

    def __call__(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        return self.predict_action_b(obs, act_a)
