"""Deploy only what the logs can vouch for: a certificate that compares a candidate platform policy with the logged one.

A world rebuilt from logs promises what it learned, and where it learned something wrong every world rebuilt from
the same logs promises it alike (an ensemble's lower bound then certifies the worst policy: docs/deconfounding.md).
:class:`Certifier` therefore trusts the worlds only as far as the logs themselves can check them:

1. **The logged policy's value comes from the logs**, not from a model: the mean logged return per episode and its
   95% interval.
2. **Confounded logs certify nothing a world cannot account for.**  If the logged actions carry information about
   the users beyond the observation (:func:`~sb3_demer.confounding.confounding_test`: they predict the *past*
   responses, which no action can cause), a world that models the response given the action mistakes what the
   logged policy knew for what its actions did; by default (``on_confounded="refuse"``) the verdict is to keep the
   policy in production, whatever the worlds promise.  With ``on_confounded="check"`` a world may still judge if it
   accounts for the confounding the logs show (:func:`logged_process_check`): a deconfounding world
   (``DEMER(deconfound=True)``), whose own model of the logged policy reads its hidden state, writes logs from the
   same start states; they must show at least the real logs' confounding (the same test, its z scaled to their
   size, one-sided at 1%), earn the logged return (two-sided at 5%) and return what the logged episodes return
   (their returns' distributions alike, a two-sample Kolmogorov-Smirnov test at 1%: a world whose mean matches
   because a few of its sessions run away, while most fall short, does not account for the logs).  Such a world
   is then asked what its logged-policy model earns instead of replaying the logged actions (which, aimed at a
   hidden state the world draws afresh, would miss it).  Worlds that fail are left out, with their numbers; if none
   is left, nothing is certified.  With ``on_confounded="counterfactual"`` a world with an episode latent judges per
   logged user instead (:func:`logged_users_check`): each held-out episode's posterior hidden state is inferred,
   that episode's logged actions are replayed from it (they must earn the episode's return, paired, at the aimed
   steps and at the others apart, and the logs' distribution), and the candidate runs from the same states: no model
   of the logged policy enters the verdict.
3. **Where the logs are silent, assume the worst** (SPIBB's principle).  The candidate runs in each world from the
   logs' start states; at every step whose action the logs do not support (its score under a model of the logged
   policy, :class:`~sb3_demer.uncertainty.BehaviourSupport`, beyond the 99% quantile (``1 - support_quantile``) of the
   logged actions' own scores) the world's reward is replaced by the lowest reward of a logged step.  Where the
   logs are confounded and a world judges through the hidden state it inferred, a step whose *observation* lies
   outside the logs is unsupported too (``state_support``): farther from every logged observation than 99% of the
   logged steps lie from another logged episode (:class:`~sb3_demer.uncertainty.StateSupport`; ``state_region``).
   The logs cannot vouch for what a world does in states they never held.  With ``state_columns="network"`` the
   test reads, per world, only the columns a network of its response reads: past the logs in a column the world
   reads linearly (``linear_obs``), its fitted slope is trusted to carry the effect, an assumption the docs measure.
4. **Each world judges the change, not the level**: per logged episode, the candidate's (pessimistic) return in a
   world less that world's return when it replays the episode's logged actions from the same start.  A world that
   overrates (or underrates) the logs does so on both sides, and the pairing removes the spread of the start states
   from the comparison.
5. The **certified improvement** is the smallest, over the worlds, lower 95% bound of the episodes' mean difference;
   the candidate is deployed only if it exceeds ``margin`` (0).  The **certified value** is the logged return plus
   the certified improvement.  Where several candidates are compared and the best certified one is deployed
   (:meth:`Certifier.best`), each bound is at ``1 - 0.05 / m`` for ``m`` candidates (Bonferroni), so that the chance
   that any of them is certified above its value stays within that of one.  A candidate trained in one of the
   worlds may be judged by the others only (``trained_in``): a policy search finds where its own world errs in its
   favour.

.. code-block:: python

    certifier = Certifier(train, worlds=ensemble, reward_fn=reward, transition=transition)
    cert = certifier(candidate)            # a Certificate: cert.deploy, cert.reason, cert.certified_value, ...
    policy = cert.choose(candidate, production)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.stats import ks_2samp, norm

from sb3_demer.aimed import AimedActions, find_aimed_actions
from sb3_demer.confounding import ConfoundingTest, confounding_test, fit_behaviour
from sb3_demer.data import TrajectoryDataset
from sb3_demer.episodes import simulate_logged
from sb3_demer.interfaces import MemberWorlds, World
from sb3_demer.start_latents import logged_users
from sb3_demer.uncertainty import STATE_REGIONS, LogSupport
from sb3_demer.world import network_columns
from wrappers.common import Transition, check_reward_output


def interval(x: np.ndarray, level: float = 0.95) -> dict[str, float]:
    """Mean of ``x`` and its two-sided normal interval at ``level`` (95%): ``{"mean", "ci_low", "ci_high"}``."""
    x = np.asarray(x, np.float64)
    z = 1.96 if level == 0.95 else float(norm.ppf(0.5 + level / 2))  # 95%: the rounded quantile, as ever
    half = z * float(np.std(x, ddof=1)) / math.sqrt(x.size) if x.size > 1 else 0.0
    mean = float(np.mean(x))
    return {"mean": mean, "ci_low": mean - half, "ci_high": mean + half}


def logged_rewards(data: TrajectoryDataset, reward_fn: Callable) -> np.ndarray:
    """Every logged step's reward ``(n_episodes, T)``, 0 at padding."""
    n, T = data.n_episodes, data.horizon
    flat = [x.reshape(n * T, -1) for x in (data.obs, data.act_a, data.act_b)]
    r = check_reward_output(reward_fn(*flat), n * T, " on the logs").reshape(n, T)
    return np.where(data.mask, r, 0.0)


@dataclass
class Certificate:
    """A verdict on one candidate (what :class:`Certifier` returns).

    :param deploy: whether the candidate is certified to beat the logged policy
    :param reason: why, in one sentence with the numbers
    :param logged_value: the logged return per episode from the logs, ``{"mean", "ci_low", "ci_high"}``
    :param certified_value: the logged return plus the certified improvement (the smallest over the worlds); ``None``
        where nothing was certified because the logs are confounded, or no world but the candidate's own may judge it
    :param worlds: per judging world: ``world`` (its index among the certifier's worlds), ``promised`` (its plain
        value of the candidate), ``pessimistic`` (unsupported steps at the floor), ``replayed`` (its value of the
        logged actions replayed), ``optimism`` (that, less the logged return), ``improvement`` (the lower 95% bound of
        the paired difference), ``unsupported`` (the share of the candidate's steps outside the logs' support),
        ``outside_states`` (the share whose observation lies outside the logged observations' range, where
        ``state_support`` applies; 0 elsewhere) and ``trusted`` (with ``state_columns="network"``, the share outside
        the logs in every column yet inside in those a network of the world reads: where the certificate trusted the
        world's linear law past the logs; 0 elsewhere)
    :param confounding: the logs' confounding test
    :param checks: on confounded logs with ``on_confounded="check"``, every world's :func:`logged_process_check`
        (with ``"counterfactual"``, its :func:`logged_users_check`)
    """

    deploy: bool
    reason: str
    logged_value: dict[str, float]
    certified_value: float | None
    worlds: list[dict[str, float]] = field(default_factory=list)
    confounding: dict[str, Any] = field(default_factory=dict)
    checks: list[dict[str, Any]] = field(default_factory=list)

    def __bool__(self) -> bool:
        return self.deploy

    def choose(self, candidate: Any, production: Any) -> Any:
        """The policy to run: ``candidate`` if certified, else ``production`` (the policy the logs came from)."""
        return candidate if self.deploy else production

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def __str__(self) -> str:
        return f"{'deploy' if self.deploy else 'keep the policy in production'}: {self.reason}"


#: what an unsupported step earns: the lowest logged reward (a bound), or at most the logs' mean reward at that step
UNSUPPORTED = ("floor", "logged_mean")
#: what confounded logs allow: nothing, the worlds that pass :func:`logged_process_check`, or those that pass
#: :func:`logged_users_check`, judging per logged user
ON_CONFOUNDED = ("refuse", "check", "counterfactual")
#: where a step's observation must lie within the logs to be supported: on confounded logs, always, never
STATE_SUPPORT = ("confounded", "always", "never")
#: which observation columns the state test reads: all, or per world those a network of its response reads
STATE_COLUMNS = ("all", "network")
#: one-sided normal quantile of the confounding check (1%) and two-sided one of the value check (5%)
_Z_CONFOUNDING, _Z_VALUE = 2.326, 1.96


def logged_process_check(world: World, data: TrajectoryDataset, confounding: ConfoundingTest, logged: dict[str, float],
                         reward_fn: Callable, transition: Transition, alpha: float = 0.01, seed: int = 0,
                         aimed: AimedActions | None = None) -> dict[str, Any]:
    """Does ``world`` account for the confounding of the logs?  Its own model of the logged policy writes logs from
    ``data``'s start states (:func:`~sb3_demer.episodes.simulate_logged`; in a deconfounding world it reads the
    hidden state the response reads), and the logs' own checks are asked of them:

    * **confounding**: the simulated logs' confounding test must show at least the real logs' (``confounding``, run
      on ``n_pairs`` step pairs): ``z_sim >= z_real sqrt(n_sim / n_real) - 2.326 sqrt(2)``, the real z scaled to
      the simulated logs' size, each z with unit spread (one-sided, 1%), the simulated logs tested over as many
      splits as ``confounding`` was (its ``n_splits``).  A world whose logged-policy model carries less about its
      hidden state than the logs show takes the rest of the targeting for an effect of the actions;
    * **value**: the simulated logs' mean return must match the logged return (``logged``, from the logs) within
      ``1.96`` standard errors of their difference;
    * **distribution**: the simulated episodes' returns and the logged ones' must be alike (two-sample
      Kolmogorov-Smirnov, ``p >= alpha``).  Measured on the recommender, a world whose mean return matched the logs'
      (8.58 against 8.26) did so because 2% of its sessions clicked nearly everything while its median was 5
      against 8, and a candidate it certified was worse than the logged policy (docs/deconfounding.md).

    Where it fails, ``aimed`` says how (not a test: the simulated logs' aimed steps are not the logs'): which share
    of the steps carry an action that looks aimed (:meth:`~sb3_demer.aimed.AimedActions.aimed`, the detector found on
    ``data``, on both logs) and what a step earns there and elsewhere.

    :param aimed: the aimed actions found on ``data`` (:func:`~sb3_demer.aimed.find_aimed_actions`; ``None``: no
        ``parts``)
    :return: ``{"passed", "reason", "z", "z_needed", "value" (the simulated return's interval), "ks" (the
        statistic), "ks_p" (its p-value), "parts", "returns"}`` (``parts``, with ``aimed``: ``{"logs",
        "simulated"}``, each ``{"aimed_share", "aimed_reward", "other_reward"}``, rewards per step; else ``None``); a
        world without a deconfounding hidden state (its ``pi_a`` reads the observation only) cannot carry the
        confounding and fails without simulating
    """
    inner = getattr(world, "world", world)
    if not getattr(getattr(inner, "config", None), "deconfound", False):
        return {"passed": False, "z": None, "z_needed": None, "value": None, "ks": None, "ks_p": None,
                "parts": None, "returns": None,
                "reason": "its model of the logged policy reads the observation only, so it cannot carry what the "
                          "logged policy knew (not a deconfounding world)"}
    sim = simulate_logged(inner, data, transition, seed=seed)
    test = confounding_test(sim, alpha, seed=seed, n_splits=confounding.n_splits)  # as the real logs were tested
    sim_rewards, logged_steps = logged_rewards(sim, reward_fn), logged_rewards(data, reward_fn)
    returns = sim_rewards.sum(1)
    needed = confounding.z * math.sqrt(test.n_pairs / max(confounding.n_pairs, 1)) - _Z_CONFOUNDING * math.sqrt(2.0)
    shows = bool(test.z >= needed)
    match = _returns_match(returns, logged_steps.sum(1), logged, alpha, paired=False)
    reason = (f"its logged-policy model's logs show confounding z = {test.z:.1f} ({'>=' if shows else '<'} "
              f"{needed:.1f} needed), {match.pop('reason')}")
    parts = None
    if aimed is not None:
        parts = {"logs": _aimed_part(aimed.logged, logged_steps, data.mask),
                 "simulated": _aimed_part(aimed.aimed(sim), sim_rewards, sim.mask)}
        real, own = parts["logs"], parts["simulated"]
        reason += (f"; {100 * own['aimed_share']:.1f}% of its steps look aimed (the logs: "
                   f"{100 * real['aimed_share']:.1f}%), earning {own['aimed_reward']:.3g} a step there (the logs: "
                   f"{real['aimed_reward']:.3g}) and {own['other_reward']:.3g} elsewhere ({real['other_reward']:.3g})")
    return {**match, "passed": shows and match["passed"], "reason": reason, "z": test.z, "z_needed": needed,
            "parts": parts, "returns": returns}


def _aimed_part(aimed: np.ndarray, rewards: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """The share of the steps ``aimed`` and the mean reward of a step there and elsewhere
    (:func:`logged_process_check`)."""
    aimed, other = aimed & mask, mask & ~aimed
    return {"aimed_share": float(aimed.sum() / max(mask.sum(), 1)),
            "aimed_reward": float(rewards[aimed].mean()) if aimed.any() else float("nan"),
            "other_reward": float(rewards[other].mean()) if other.any() else float("nan")}


def _returns_match(returns: np.ndarray, logged_returns: np.ndarray, logged: dict[str, float], alpha: float,
                   paired: bool) -> dict[str, Any]:
    """The value and distribution tests of a world's returns for the logged process against the logs' (see
    :func:`logged_process_check`); ``paired``: ``returns[i]`` replays logged episode ``i``, and the value test is on
    the per-episode differences."""
    value = interval(returns)
    if paired:
        diff = returns - logged_returns
        gap, se = float(diff.mean()), float(diff.std(ddof=1) / math.sqrt(max(len(diff), 1)))
    else:
        gap = value["mean"] - logged["mean"]
        se = math.hypot((value["ci_high"] - value["mean"]) / 1.96, (logged["ci_high"] - logged["mean"]) / 1.96)
    earns = bool(abs(gap) <= _Z_VALUE * se)
    ks = ks_2samp(returns, logged_returns)
    alike = bool(ks.pvalue >= alpha)
    reason = (f"earn {value['mean']:.4g} against the logged {logged['mean']:.4g} "
              f"({'within' if earns else 'beyond'} {_Z_VALUE * se:.2g}{', paired by episode' if paired else ''}) "
              f"and return {'as' if alike else 'otherwise than'} the logged episodes do (KS D = {ks.statistic:.2f}, "
              f"p = {ks.pvalue:.2g})")
    return {"passed": earns and alike, "reason": reason, "value": value, "ks": float(ks.statistic),
            "ks_p": float(ks.pvalue)}


def logged_users_check(world: World, data: TrajectoryDataset, logged: dict[str, float], reward_fn: Callable,
                       transition: Transition, alpha: float = 0.01, seed: int = 0,
                       aimed: np.ndarray | None = None) -> dict[str, Any]:
    """Does ``world`` explain each logged user?  Its posterior hidden state given each episode of ``data``
    (:func:`~sb3_demer.start_latents.posterior_paths`: the abduction step of a counterfactual; with a switching state
    its switches too) is pinned to that episode's row (:func:`~sb3_demer.start_latents.logged_users`), the
    episode's own logged actions are replayed from it, and the replays must

    * earn the logged return (per episode, paired: within ``1.96`` standard errors of the mean difference);
    * earn it at the aimed steps and at the others alike (:func:`~sb3_demer.aimed.find_aimed_actions`: the steps
      whose action tells what the logs don't hold), each part paired and within ``1.96`` standard errors.  A candidate
      mixes the two kinds of action otherwise than the logged policy did, so errors of opposite sign that cancel in
      the logged mix do not cancel for it.  Measured on the recommender, a world whose replays matched the logged
      return gave the aimed steps 0.37-0.48 clicks a session too few and the others 0.29-0.41 too many, and it
      overrated every candidate by 0.5-3.0 clicks (docs/deconfounding.md);
    * return what the logged episodes return (two-sample Kolmogorov-Smirnov, ``p >= alpha``).

    Unlike :func:`logged_process_check` no model of the logged policy is run: the actions are the logs'.

    :param aimed: which steps of ``data`` are aimed, ``(n_episodes, horizon)`` booleans (``None``: found on ``data``)
    :return: ``{"passed", "reason", "value", "ks", "ks_p", "parts", "returns", "users"}`` (``parts``: per kind of
        step, ``{"steps", "logged", "replayed", "gap", "allowed", "passed"}``, means over the episodes of each one's
        reward summed over those steps; ``users``: the pinned :class:`~sb3_demer.start_latents.LoggedUsers`); a world
        without a Gaussian hidden state kept for the episode (``deconfound``, ``episode_latent``, no ``hidden_types``)
        has no user to infer and fails without simulating
    """
    from sb3_demer.evaluation.metrics import simulate_open_loop
    from sb3_demer.start_latents import keeps_episode_state, posterior_paths

    inner = getattr(world, "world", world)
    cfg = getattr(inner, "config", None)
    if not (getattr(cfg, "deconfound", False) and keeps_episode_state(cfg)):
        return {"passed": False, "value": None, "ks": None, "ks_p": None, "parts": None, "returns": None,
                "users": None,
                "reason": "it keeps no Gaussian hidden state per episode that the logged policy's model reads, so it "
                          "has no logged user to infer (needs deconfound, episode_latent and no hidden_types)"}
    if aimed is None:
        aimed = find_aimed_actions(data, seed=seed).logged
    aimed = np.asarray(aimed, bool)
    if aimed.shape != data.mask.shape:
        raise ValueError(f"aimed: expected one flag per logged step, shape {data.mask.shape}, found {aimed.shape}")
    users = posterior_paths(inner, data, seed=seed)  # with a switching state, its switches too
    with logged_users(inner, users.noise, users.switches, users.states):
        replay = simulate_open_loop(world, data, transition, seed=seed)
    rewards, logged_steps = logged_rewards(replay, reward_fn), logged_rewards(data, reward_fn)
    returns = rewards.sum(1)
    match = _returns_match(returns, logged_steps.sum(1), logged, alpha, paired=True)
    parts = {name: _part_match(rewards, logged_steps, where & data.mask)
             for name, where in (("aimed", aimed), ("unaimed", ~aimed))}
    said = "; ".join(f"at the {name} steps ({p['steps']}) {p['replayed']:.3g} against {p['logged']:.3g} "
                     f"({'within' if p['passed'] else 'beyond'} {p['allowed']:.2g})" for name, p in parts.items())
    return {**match, "passed": match["passed"] and all(p["passed"] for p in parts.values()), "parts": parts,
            "reason": f"its replays of the logged actions from each logged user's posterior hidden state "
                      f"{match['reason']}; per episode, {said}", "returns": returns, "users": users}


def _part_match(rewards: np.ndarray, logged: np.ndarray, where: np.ndarray) -> dict[str, Any]:
    """The paired value test of :func:`logged_users_check` on the steps ``where`` only: each episode's reward summed
    over them, replayed (``rewards``) against logged."""
    diff = np.where(where, rewards - logged, 0.0).sum(1)
    gap = float(diff.mean())
    allowed = _Z_VALUE * float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 else 0.0
    return {"steps": int(where.sum()), "logged": float(np.where(where, logged, 0.0).sum(1).mean()),
            "replayed": float(np.where(where, rewards, 0.0).sum(1).mean()), "gap": gap, "allowed": allowed,
            "passed": bool(abs(gap) <= allowed)}


class _Pessimism:
    """``adjust`` of :func:`~sb3_demer.evaluation.metrics.episode_outcomes`: rewards at unsupported steps to the floor
    (``floor`` a number) or capped by the logs' mean reward at that step (``floor`` a ``(T,)`` array), counting them;
    a step is unsupported where ``support`` (a :class:`~sb3_demer.uncertainty.LogSupport`) finds its action or its
    observation outside the logs; ``plain`` keeps each episode's unadjusted return, so one rollout gives both;
    ``every``, a support whose state test reads every column, counts the steps outside there yet inside ``support``
    (``trusted``)."""

    def __init__(self, support: LogSupport, floor: float | np.ndarray, n: int, every: LogSupport | None = None) -> None:
        self.support, self.floor, self.every = support, floor, every
        self.steps = self.unsupported = self.outside_states = self.trusted = self.t = 0
        self.plain = np.zeros(n)

    def __call__(self, obs: np.ndarray, act_a: np.ndarray, rewards: np.ndarray, alive: np.ndarray) -> np.ndarray:
        unseen = self.support.state_outside(obs)
        self.outside_states += int((unseen & alive).sum())
        if self.every is not None:
            self.trusted += int((self.every.state_outside(obs) & ~unseen & alive).sum())
        outside = self.support.action_outside(obs, act_a) | unseen
        self.plain += np.where(alive, rewards, 0.0)
        self.steps += int(alive.sum())
        self.unsupported += int((outside & alive).sum())
        if np.isscalar(self.floor):
            cap = self.floor
        else:
            cap = np.minimum(rewards, self.floor[min(self.t, len(self.floor) - 1)])
        self.t += 1
        return np.where(outside, cap, rewards)


class Certifier:
    """Certifies candidate platform policies against the logged one, from the logs and rebuilt worlds only (the
    module docstring gives the procedure and its reasons).  Everything that does not depend on the candidate (the
    confounding test, the behaviour model, the logged value, the worlds' optimism) is computed once, here.

    :param data: the logs (the training logs the worlds were rebuilt from, or held-out ones)
    :param worlds: the worlds to check the candidate in: a reconstruction, a sequence of them, or an
        :class:`~sb3_demer.ensemble.Ensemble` (its members)
    :param reward_fn: the platform's reward ``(obs, act_a, act_b) -> (n,)``
    :param transition: the known transition (``None``: each world's own)
    :param support_quantile: the share of the logged actions themselves that the support test calls unsupported
        (small: the logged policy must be supported by its own logs; at 0.05 the certificate refused every residual
        driver policy, all real gains, docs/deconfounding.md)
    :param unsupported: what a step outside the logs' support earns: ``"floor"`` (the default) the lowest reward of a
        logged step, or ``reward_floor``: a lower bound on the candidate's return if that is the lowest reward there is;
        ``"logged_mean"`` its reward in the world but at most the logs' mean reward at that step of an episode (no
        credit for an improvement the logs don't show, and no catastrophe assumed either: SPIBB's baseline
        bootstrapping; not a bound where a world errs in the candidate's favour there)
    :param reward_floor: the reward of an unsupported step with ``"floor"`` (``None``: the lowest reward of a logged
        step)
    :param margin: the certified improvement per episode that a deployment needs (0: any)
    :param alpha: the confounding test's level
    :param confounding: a confounding test already run on these logs or on more of the same logged policy's (``None``:
        run on ``data`` here, a minute at most; its power grows with the logs, so give it all of them where the
        certificate's own logs are a held-out part: ``fit`` and the experiments do)
    :param behaviour: a behaviour model fitted to ``data`` (``None``: :func:`~sb3_demer.confounding.fit_behaviour`)
    :param seed: seeds the behaviour model, the test and the worlds' rollouts
    :param on_confounded: where the logs are confounded: ``"refuse"`` (the default) certifies nothing; ``"check"``
        lets the worlds that pass :func:`logged_process_check` judge, each against its own logged-policy model's
        return (the module docstring, point 2); ``"counterfactual"`` lets the worlds that pass
        :func:`logged_users_check` judge per logged user: the candidate runs from each held-out episode's posterior
        hidden state and is compared with that episode's logged actions replayed from the same state (a world with
        an episode latent; no model of the logged policy enters the verdict)
    :param state_support: where a step whose observation lies outside the logs (``state_region``) is unsupported
        too: ``"confounded"`` (the default) on confounded logs, where a world judges through a hidden state it
        inferred; ``"always"``; ``"never"`` (the action's support only).  Measured on the recommender, two worlds that
        passed the check's confounding and distribution tests and missed its value test by 0.01 and 0.06 clicks
        promised 36.3 and 14.6 clicks to policies worth 4.9 and 7.8 (the logged policy 8.1-8.2), and those policies
        spent 65% of their simulated steps in states the logs never held (docs/deconfounding.md)
    :param state_region: what lies outside the logs: ``"neighbours"`` (the default), an observation farther from
        every logged one (in the logs' standard deviations per column) than ``1 - support_quantile`` of the logged
        steps lie from another logged episode (:class:`~sb3_demer.uncertainty.StateSupport`); ``"box"``, one with a
        column outside its logged range, which also refuses an observation a hair past a bound (measured on the
        recommender: the oracle's action traces at their bound, docs/deconfounding.md)
    :param state_columns: which observation columns the state test reads: ``"all"`` (the default); ``"network"``,
        per judging world only those a network of its response reads (:func:`~sb3_demer.world.network_columns`).  A
        world that reads some columns only linearly beside the action (``WorldConfig.linear_obs``, such as the
        traces of the platform's own past actions, which a new policy drives past every logged value) states a law
        there, and its slope, fitted on the logs, carries the effect past them: the certificate then trusts that law
        where a network's extrapolation would be arbitrary.  An assumption, not a bound: where the truth bends away
        from the line in the candidate's disfavour past the logs, the certified value overrates it (measured on the
        recommender: a fit that passed the check certified its own policy at 8.39, worth 7.57 against the logged
        8.06, where every column read refused it; docs/deconfounding.md)
    :param confounding_splits: the random splits of the episodes that the confounding test run here (``confounding``
        ``None``) averages its z over (:func:`~sb3_demer.confounding.confounding_test`'s ``n_splits``); the check
        tests each world's simulated logs over as many splits as the logs' test, run here or given.  One split's z
        moves with the seed by more than the check's margin assumes, and the check's verdict with it
        (docs/deconfounding.md)
    """

    def __init__(self, data: TrajectoryDataset, worlds: World | Sequence[World], reward_fn: Callable,
                 transition: Transition | None = None, support_quantile: float = 0.01, unsupported: str = "floor",
                 reward_floor: float | None = None, margin: float = 0.0, alpha: float = 0.01,
                 confounding: ConfoundingTest | None = None, behaviour: Any = None, seed: int = 0,
                 on_confounded: str = "refuse", state_support: str = "confounded",
                 state_region: str = "neighbours", state_columns: str = "all", confounding_splits: int = 1) -> None:
        from sb3_demer.evaluation.metrics import simulate_open_loop

        if not 0.0 < support_quantile < 1.0:
            raise ValueError(f"support_quantile: expected a share in (0, 1), found {support_quantile}")
        if unsupported not in UNSUPPORTED:
            raise ValueError(f"unsupported: expected one of {UNSUPPORTED}, found {unsupported!r}")
        if on_confounded not in ON_CONFOUNDED:
            raise ValueError(f"on_confounded: expected one of {ON_CONFOUNDED}, found {on_confounded!r}")
        if state_support not in STATE_SUPPORT:
            raise ValueError(f"state_support: expected one of {STATE_SUPPORT}, found {state_support!r}")
        if state_region not in STATE_REGIONS:
            raise ValueError(f"state_region: expected one of {STATE_REGIONS}, found {state_region!r}")
        if state_columns not in STATE_COLUMNS:
            raise ValueError(f"state_columns: expected one of {STATE_COLUMNS}, found {state_columns!r}")
        if int(confounding_splits) != confounding_splits or confounding_splits < 1:
            raise ValueError(f"confounding_splits: expected a whole number >= 1, found {confounding_splits!r}")
        self.worlds = _as_worlds(worlds)
        self.data, self.reward_fn, self.transition, self.seed = data, reward_fn, transition, seed
        self.margin = float(margin)
        rewards = logged_rewards(data, reward_fn)
        self.logged_value = interval(rewards.sum(1))
        if unsupported == "floor":
            self.floor: float | np.ndarray = float(rewards[data.mask].min()) if reward_floor is None else \
                float(reward_floor)
        else:  # the logs' mean reward at each step of an episode
            self.floor = rewards.sum(0) / np.maximum(data.mask.sum(0), 1)
        self.behaviour = fit_behaviour(data, seed) if behaviour is None else behaviour
        self.confounding = confounding_test(data, alpha, behaviour=self.behaviour, seed=seed,
                                            n_splits=confounding_splits) if confounding is None else confounding
        on_states = state_support == "always" or (state_support == "confounded" and self.confounding.confounded)
        #: which steps the logs vouch for: the action's support and, where ``state_support`` applies, the state's
        self.support = LogSupport(data, support_quantile, self.behaviour, state_region if on_states else None, seed)
        #: per world, its support: :attr:`support`, or with ``state_columns="network"`` one whose state test reads
        #: the columns a network of that world reads (built once per set of columns)
        self.supports = [self.support] * len(self.worlds)
        if on_states and state_columns == "network":
            built: dict[bytes, LogSupport] = {}
            for i, world in enumerate(self.worlds):
                try:
                    read = network_columns(world)
                except ValueError as err:
                    raise ValueError(f"state_columns='network': world {i} does not say which columns its response "
                                     f"reads through a network ({err}); use state_columns='all'") from None
                if not read.all():
                    key = read.tobytes()
                    if key not in built:
                        built[key] = LogSupport(data, support_quantile, self.behaviour, state_region, seed, read)
                    self.supports[i] = built[key]
        self.replayed = []  # per world: each episode's return with its logged actions replayed
        for world in self.worlds:
            replay = simulate_open_loop(world, data, self._transition(world), seed=seed)
            self.replayed.append(logged_rewards(replay, reward_fn).sum(1))
        self.checks: list[dict[str, Any]] = []  # on confounded logs: every world's check
        self.judges = list(range(len(self.worlds)))  # the worlds that judge a candidate
        self.users: dict[int, Any] = {}  # "counterfactual": a judge's logged users (start_latents.LoggedUsers)
        self.aimed: np.ndarray | None = None  # the logged steps whose action was aimed (each check reads them)
        if self.confounding.confounded:
            self.judges = []
            found = find_aimed_actions(data, seed=seed) if on_confounded != "refuse" else None
            if found is not None:
                self.aimed = found.logged
            for i, world in enumerate(self.worlds if on_confounded != "refuse" else []):
                if on_confounded == "check":
                    check = logged_process_check(world, data, self.confounding, self.logged_value, reward_fn,
                                                 self._transition(world), alpha, seed, found)
                else:
                    check = logged_users_check(world, data, self.logged_value, reward_fn, self._transition(world),
                                               alpha, seed, self.aimed)
                returns, users = check.pop("returns"), check.pop("users", None)
                if check["passed"]:  # judged against its own account of the logged process
                    self.judges.append(i)
                    self.replayed[i] = returns
                    if users is not None:
                        self.users[i] = users
                self.checks.append(check)
        self.optimism = [float(r.mean() - self.logged_value["mean"]) for r in self.replayed]

    @property
    def threshold(self) -> float:
        """The behaviour score beyond which a candidate's action is unsupported (``support.action_threshold``)."""
        return self.support.action_threshold

    @property
    def states(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """The state test of :attr:`support` (``None`` where ``state_support`` does not apply to these logs)."""
        return self.support.states

    def _transition(self, world: World) -> Transition:
        from sb3_demer.world import require_transition

        return require_transition(self.transition, getattr(world, "transition", None), "certifier")

    def __call__(self, candidate: Callable[[np.ndarray], np.ndarray], compared: int = 1,
                 trained_in: int | Sequence[int] = ()) -> Certificate:
        """The verdict on ``candidate`` (a batched ``obs -> act_a``, e.g. a :class:`~sb3_demer.platform.PlatformPolicy`).

        :param compared: how many candidates this one is compared with, itself included, when the best certified of
            them is to be deployed (:meth:`best`): the bound is then at ``1 - 0.05 / compared`` (Bonferroni)
        :param trained_in: the worlds (indices into :attr:`worlds`) the candidate was trained in, which do not judge
            it.  A policy search finds where its world is wrong in its favour, so that world's value of it is biased
            upwards, whatever the world's check (measured: a fit that passed the check certified its own policy at
            8.39, worth 7.57 against the logged 8.06, docs/deconfounding.md); a world it was not trained in was not
            searched for its errors.  Nothing is certified if no other world judges
        """
        from sb3_demer.evaluation.metrics import episode_outcomes

        if int(compared) != compared or compared < 1:
            raise ValueError(f"compared: expected a whole number of candidates >= 1, found {compared!r}")
        own = {int(trained_in)} if np.ndim(trained_in) == 0 else {int(i) for i in trained_in}
        if any(not 0 <= i < len(self.worlds) for i in own):
            raise ValueError(f"trained_in: expected indices of the certifier's {len(self.worlds)} world(s), found "
                             f"{sorted(own)}")
        level = 1.0 - 0.05 / int(compared)
        logged, test = self.logged_value, self.confounding
        if not self.judges:
            why = "; ".join(f"world {i}: {c['reason']}" for i, c in enumerate(self.checks))
            return Certificate(False, f"{test}: the worlds rebuilt from these logs take what the logged policy knew for "
                                      f"what its actions did, so no change can be certified"
                                      + (f" (no world accounts for it: {why})" if why else ""), logged, None,
                               confounding=test.to_dict(), checks=self.checks)
        judges = [i for i in self.judges if i not in own]
        if not judges:
            return Certificate(False, f"only the world(s) it was trained in ({sorted(own)}) can judge it, and a policy "
                                      f"search finds where its own world errs in its favour: nothing is certified",
                               logged, None, confounding=test.to_dict(), checks=self.checks)
        init_obs, lengths = self.data.obs[:, 0], self.data.lengths
        rows, lowest = [], math.inf
        for i in judges:
            world, replayed, optimism = self.worlds[i], self.replayed[i], self.optimism[i]
            transition = self._transition(world)
            every = self.support if self.supports[i] is not self.support else None
            pessimism = _Pessimism(self.supports[i], self.floor, init_obs.shape[0], every)
            users = self.users.get(i)
            with logged_users(world, users.noise, users.switches, users.states) if users is not None else nullcontext():
                low = episode_outcomes(world, candidate, self.reward_fn, init_obs, lengths, transition,
                                       seed=self.seed, adjust=pessimism)["returns"]
            improvement = interval(low - replayed, level)["ci_low"]  # paired per episode, the same start states
            lowest = min(lowest, improvement)
            rows.append({"world": i, "promised": float(pessimism.plain.mean()), "pessimistic": float(low.mean()),
                         "replayed": float(replayed.mean()), "optimism": optimism, "improvement": improvement,
                         "unsupported": pessimism.unsupported / max(pessimism.steps, 1),
                         "outside_states": pessimism.outside_states / max(pessimism.steps, 1),
                         "trusted": pessimism.trusted / max(pessimism.steps, 1)})
        deploy = lowest > self.margin
        unsupported = max(r["unsupported"] for r in rows)
        value = logged["mean"] + lowest
        reason = (f"certified improvement over the logged policy {lowest:+.4g} per episode "
                  f"{'>' if deploy else '<='} {self.margin:g} (the smallest over {len(rows)} world(s) of the lower "
                  f"{100 * level:.4g}% bound"
                  + (f", Bonferroni over {int(compared)} candidates" if compared > 1 else "")
                  + f"; certified return {value:.4g}, logged {logged['mean']:.4g} from the logs); "
                  f"{100 * unsupported:.1f}% of the candidate's steps outside the logs' support in the worst world")
        if self.states is not None:
            reason += f" ({100 * max(r['outside_states'] for r in rows):.1f}% in states outside the logs)"
        if any(s is not self.support for s in self.supports):
            reason += (f"; {100 * max(r['trusted'] for r in rows):.1f}% past the logs only in columns a world reads "
                       f"linearly, where its slope is trusted (state_columns='network')")
        if test.confounded:
            reason += (f"; the logs are confounded ({test}), and {len(rows)} of {len(self.worlds)} world(s) account "
                       f"for it")
        return Certificate(bool(deploy), reason, logged, float(value), rows, test.to_dict(), self.checks)

    def best(self, candidates: Mapping[str, Callable[[np.ndarray], np.ndarray]],
             trained_in: Mapping[str, int | Sequence[int]] | None = None) -> tuple[str | None, dict[str, Certificate]]:
        """Which of several candidates to deploy: every one is certified with the bound corrected for how many are
        compared (``compared=len(candidates)``), and the one with the highest certified value among those deployed
        is chosen.  Picking the best of ``m`` uncorrected bounds would certify, more often than one bound's 2.5%, a
        candidate above its value: the luckiest of ``m`` draws.

        :param candidates: the candidates by name (policies trained in several worlds, or with several settings)
        :param trained_in: per candidate's name, the world(s) it was trained in, which do not judge it (``__call__``)
        :return: the chosen candidate's name (``None``: none is certified, keep the policy in production) and every
            candidate's :class:`Certificate`
        """
        if not candidates:
            raise ValueError("candidates: expected at least one candidate policy, found none")
        unknown = sorted(set(trained_in or {}) - set(candidates))
        if unknown:
            raise ValueError(f"trained_in: expected names of candidates {sorted(candidates)}, found {unknown}")
        certs = {name: self(policy, compared=len(candidates), trained_in=(trained_in or {}).get(name, ()))
                 for name, policy in candidates.items()}
        deployed = [name for name, cert in certs.items() if cert.deploy]
        chosen = max(deployed, key=lambda name: certs[name].certified_value) if deployed else None
        return chosen, certs


def _as_worlds(worlds: World | MemberWorlds | Sequence[World]) -> list[World]:
    """A list of worlds from one world, a sequence or an ensemble."""
    if isinstance(worlds, MemberWorlds):
        return list(worlds.members)
    out = list(worlds) if isinstance(worlds, Sequence) else [worlds]
    if not out:
        raise ValueError("worlds: expected at least one rebuilt world, found none")
    return out


def certify(candidate: Callable[[np.ndarray], np.ndarray], data: TrajectoryDataset, worlds: World | Sequence[World],
            reward_fn: Callable, transition: Transition | None = None, **kwargs: Any) -> Certificate:
    """One candidate's :class:`Certificate` (``Certifier(data, worlds, reward_fn, transition, **kwargs)(candidate)``;
    build the :class:`Certifier` once to check several)."""
    return Certifier(data, worlds, reward_fn, transition, **kwargs)(candidate)


def against_truth(certifier: Certifier, policies: dict[str, Any], true_returns: dict[str, float],
                  logged_true: float) -> dict[str, dict[str, Any]]:
    """Where the truth is known (the project's worlds): every policy's certificate beside its true return.
    ``deployed`` is the true return of what the verdict runs (the candidate, or the logged policy);
    ``false_accept``: deployed, yet more than 1% below the logged policy in truth; ``refused_gain``: refused, yet
    more than 1% above it."""
    out = {}
    for name, policy in policies.items():
        cert, value = certifier(policy).to_dict(), true_returns[name]
        cert.update(true_return=value, deployed=value if cert["deploy"] else logged_true,
                    false_accept=bool(cert["deploy"] and value < logged_true - 0.01 * abs(logged_true)),
                    refused_gain=bool(not cert["deploy"] and value > logged_true + 0.01 * abs(logged_true)))
        out[name] = cert
    return out


def verdict_cell(cert: dict[str, Any] | None) -> str:
    """A certificate in a report's table cell: the verdict and the certified value."""
    if cert is None:
        return "—"
    value = cert["certified_value"]
    return ("deploy" if cert["deploy"] else "keep logged") + ("" if value is None else f" ({value:.4g})")


def verdict_table(certs: dict[str, dict[str, Any]]) -> str:
    """A report's section: every policy's verdict and certified value beside its true return."""
    if not certs:
        return ""
    lines = ["## Certificates: deploy only what the logs vouch for", "", verdict_summary(certs), "",
             "| policy | true return | verdict (certified value) | steps outside the logs' support, worst world |",
             "|---|---|---|---|"]
    for name, c in certs.items():
        worst = max((w["unsupported"] for w in c["worlds"]), default=None)
        lines.append(f"| {name} | {c['true_return']:.4g} | {verdict_cell(c)} | "
                     f"{'—' if worst is None else f'{100 * worst:.0f}%'} |")
    return "\n".join(lines) + "\n"


def verdict_summary(certs: dict[str, dict[str, Any]]) -> str:
    """One line for a report: the logged value the certificates used, their false accepts and refused gains."""
    if not certs:
        return ""
    first = next(iter(certs.values()))
    line = (f"Certificates (held-out logs, every rebuilt world): logged return from the logs "
            f"{first['logged_value']['mean']:.4g}; false accepts {sum(c['false_accept'] for c in certs.values())}, "
            f"refused gains {sum(c['refused_gain'] for c in certs.values())}, of {len(certs)} policies.")
    return line + (f" {first['reason']}." if first["certified_value"] is None else "")


__all__ = ["Certificate", "Certifier", "against_truth", "certify", "interval", "logged_process_check", "logged_rewards",
           "verdict_cell", "verdict_summary", "verdict_table"]
