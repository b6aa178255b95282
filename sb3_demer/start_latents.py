"""Simulated users the logs explain: each episode's kept hidden state drawn from a logged episode's posterior.

A world with an episode latent (``WorldConfig.episode_latent``) draws a new episode's hidden state from ``pi_h`` at
its first step, the prior.  Its likelihood (an importance-weighted bound per episode) trains the response only
where some logged episode puts weight: a prior draw that explains no logged episode gets none of the gradient, and
the response there is whatever the networks started as.  Measured on the recommender (docs/deconfounding.md), up to
2.4% of the sessions drawn from the prior clicked nearly every item at every step (up to 146 clicks of 150; the
logs' most is 18): they made up the world's mean return while its median was 5 clicks against the logs' 8, and they
swamp the differences a policy search looks for.

With ``WorldConfig.start_latents="posterior"`` the trainer calls :func:`posterior_paths` after training: for
every training episode it draws ``n_particles`` values of the hidden noise ``eps`` of the first step, weighs each by
the density of the whole logged episode under the world (the responses' and, in a deconfounding world, the logged
platform actions', the hidden state kept), and resamples one.  The world keeps these draws
(``ReconstructedWorld.start_noise``, saved with it) and starts every simulated episode from one of them, chosen
uniformly (:func:`hidden_noise`): the aggregate posterior of the logged users, which is what the prior should be
where the model fits.  ``a_H = mu_h(o_A) + sigma_h(o_A) eps`` still reads the episode's own start state, so where
start states differ a draw is the noise behind a logged user, moved to the new start.  Every other step draws its
noise afresh, as before.

:func:`logged_users` pins them instead: within its block, row ``i`` of a simulation starts from the posterior draw of
logged episode ``i``.  Replaying that episode's logged actions then asks the world what it explains of that user,
and running another policy from the same row asks what that user would have done under it: the counterfactual of
a structural model (abduction of the hidden state from the evidence, then the action, then the prediction; Pearl,
*Causality*, 2009, §7.1), which ``Certifier(on_confounded="counterfactual")`` compares per user.

With ``WorldConfig.latent_switch = h`` a user's kept state may also switch, with probability ``h`` per step, to
another user's: in the posterior, each particle switches at that rate to ``pi_h``'s first-step draw and the particles
are resampled after every step, so that a path drawn at the end says where the logged user switched and to what
(:class:`LoggedUsers`); in the simulation a row switches to one of the logged users' first states
(``ReconstructedWorld.start_hidden``, :func:`step_noise`), and pinned users switch where their paths did.  With
``latent_switch="auto"`` the trainer estimates ``h`` from the training logs (:func:`estimate_switch_rate`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple

import numpy as np
import torch as th

from sb3_demer.data import TrajectoryDataset


def hidden_noise(world: Any, n: int, memory: np.ndarray | None, deterministic: bool = False,
                 generator: th.Generator | None = None) -> np.ndarray:
    """The exogenous noise ``eps`` ``(n, hidden_dim)`` of ``n`` rows' hidden actions in ``world``'s simulation: zero
    if ``deterministic``, else ``N(0, I)``, except that rows at an episode's first step (their memory's flag 0)
    start from a uniformly chosen row of ``world.start_noise`` where the world keeps them, or from their own row of
    the users :func:`logged_users` pins."""
    if deterministic:
        return np.zeros((n, world.hidden_dim), np.float32)
    eps = th.randn((n, world.hidden_dim), generator=generator).numpy()
    pinned: PinnedUsers | None = getattr(world, "pinned_users", None)
    bank = world.start_noise if pinned is None else pinned.noise
    if bank is not None and memory is not None:
        first = np.flatnonzero(memory[:, -1] == 0)
        if first.size and pinned is not None:
            pinned.check_rows(n)
            eps[first] = bank[first]
        elif first.size:
            eps[first] = bank[th.randint(len(bank), (first.size,), generator=generator).numpy()]
    return eps


def switch_rate(config: Any) -> float:
    """A world's probability per step that a kept state switches (``WorldConfig.latent_switch``; 0 while
    ``"auto"`` awaits its estimate, :func:`estimate_switch_rate`)."""
    rate = getattr(config, "latent_switch", 0.0)
    return 0.0 if rate == "auto" else float(rate)


def step_noise(world: Any, n: int, memory: np.ndarray | None, deterministic: bool = False,
               generator: th.Generator | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """One simulated step's hidden noise (:func:`hidden_noise`) and the memory the step reads: ``(eps (n,
    hidden_dim), memory)``.

    With ``WorldConfig.latent_switch = h`` each row past its episode's first step switches with probability ``h``
    (or where its pinned user switched, :func:`logged_users`): its memory then holds another user's kept state,
    one of the logged users' first states (``world.start_hidden``) or the pinned user's new one, which ``pi_h``
    keeps from there on.  ``memory`` itself is not modified; the mean simulation (``deterministic``) never
    switches."""
    h = switch_rate(world.config)
    if memory is not None and h > 0 and not deterministic:
        going = memory[:, -1] != 0
        pinned: PinnedUsers | None = getattr(world, "pinned_users", None)
        if pinned is not None and pinned.switches is not None:
            pinned.check_rows(n)
            if not going.any():  # every row starts an episode
                pinned.t = 0
            t, pinned.t = min(pinned.t, pinned.switches.shape[1] - 1), pinned.t + 1
            switch, states = going & pinned.switches[:, t], pinned.states[:, t]
        else:
            if world.start_hidden is None:
                raise ValueError("latent_switch: a simulated switch takes a logged user's first state, and this world "
                                 "keeps none (start_hidden is None: trained without start_latents='posterior'?)")
            switch = going & (th.rand(n, generator=generator).numpy() < h)
            states = world.start_hidden[th.randint(len(world.start_hidden), (n,), generator=generator).numpy()]
        if switch.any():
            memory = memory.copy()
            memory[switch, :-1] = states[switch]
    return hidden_noise(world, n, memory, deterministic, generator), memory


class LoggedUsers(NamedTuple):
    """Logged episodes' posterior draws (:func:`posterior_paths`), one row per episode: the first step's hidden
    noise ``(n, hidden_dim)``, the steps where the kept state switched ``(n, T)``, the state it switched to there
    ``(n, T, hidden_dim)`` (0 elsewhere) and the hidden action at the first step ``(n, hidden_dim)``."""

    noise: np.ndarray
    switches: np.ndarray
    states: np.ndarray
    first: np.ndarray


class PinnedUsers:
    """The users :func:`logged_users` pins: each row's first hidden noise, and where given its switches and the
    states they led to, with the step the simulation is at."""

    def __init__(self, noise: np.ndarray, switches: np.ndarray | None, states: np.ndarray | None) -> None:
        self.noise, self.switches, self.states, self.t = noise, switches, states, 0

    def __len__(self) -> int:
        return len(self.noise)

    def check_rows(self, n: int) -> None:
        """Refuse a simulation of other than one row per pinned user."""
        if n != len(self.noise):
            raise ValueError(f"logged_users: expected a simulation of one row per pinned user ({len(self.noise)}), "
                             f"found {n} rows")


@contextmanager
def logged_users(world: Any, noise: np.ndarray, switches: np.ndarray | None = None,
                 states: np.ndarray | None = None) -> Iterator[Any]:
    """Within the block, row ``i`` of every simulation of ``world`` starts from ``noise[i]``: logged episode ``i``'s
    posterior draw (:func:`posterior_paths` on those episodes), so that a simulation whose rows are those episodes,
    in order, replays the same users (the module docstring).  The world's own draws are untouched.

    :param world: a :class:`~sb3_demer.world.ReconstructedWorld` with a hidden memory and an episode latent, or a
        reconstruction holding one
    :param noise: ``(n_episodes, hidden_dim)``
    :param switches: with a switching kept state (``WorldConfig.latent_switch``), where each user's switched
        ``(n_episodes, T)``, replacing the world's random switches (``None``: the world's own)
    :param states: with ``switches``, the kept state each switch led to ``(n_episodes, T, hidden_dim)``
    """
    inner = getattr(world, "world", world)
    noise = np.asarray(noise, np.float32)
    if noise.ndim != 2 or noise.shape[1] != inner.hidden_dim:
        raise ValueError(f"logged_users: expected noise of shape (n_episodes, {inner.hidden_dim}), found "
                         f"{noise.shape}")
    if (switches is None) != (states is None):
        raise ValueError("logged_users: expected both switches and states, or neither")
    if switches is not None:
        switches, states = np.asarray(switches, bool), np.asarray(states, np.float32)
        if switches.ndim != 2 or len(switches) != len(noise) or states.shape != (*switches.shape, inner.hidden_dim):
            raise ValueError(f"logged_users: expected switches of shape ({len(noise)}, T) and states of shape "
                             f"({len(noise)}, T, {inner.hidden_dim}), found {switches.shape} and {states.shape}")
    inner.pinned_users = PinnedUsers(noise, switches, states)
    try:
        yield world
    finally:
        del inner.pinned_users


def keeps_episode_state(config: Any) -> bool:
    """Whether a world's configuration keeps a Gaussian hidden state for the episode (a hidden memory, an episode
    latent, no hidden types): what a posterior draw of a logged episode's hidden state needs."""
    return bool(config.hidden_memory and config.episode_latent and not config.hidden_types)


def posterior_start_noise(world: Any, data: TrajectoryDataset, n_particles: int = 128, seed: int = 0,
                          chunk: int = 8192) -> np.ndarray:
    """One draw per logged episode of the first step's hidden noise from its posterior given the whole episode:
    ``(n_episodes, hidden_dim)`` float32 (see the module docstring; :func:`posterior_paths`' ``noise``)."""
    return posterior_paths(world, data, n_particles, seed, chunk).noise


def estimate_switch_rate(world: Any, data: TrajectoryDataset, start: float = 0.05, iterations: int = 10,
                         tolerance: float = 0.05, n_particles: int = 128, seed: int = 0) -> tuple[float, list[float]]:
    """The probability per step that a world's kept state switches (``WorldConfig.latent_switch``), estimated from
    logged episodes by Monte-Carlo expectation-maximisation with the networks fixed: starting from ``start``, the
    logged users' paths are drawn from their posterior at the current rate (:func:`posterior_paths`) and the rate
    becomes the share of their steps after the first at which they switched, until it moves by less than
    ``tolerance`` (relative) or after ``iterations``.  Returns the rate and every iterate.

    The rate the held-out likelihood prefers is not this one: a filter whose particles rarely switch cannot renew
    them, its estimate of the likelihood falls short at low rates, and the rate it prefers is too high (measured on
    the recommender: 0.1 chosen, 0.03 estimated here, 0.02 true; docs/deconfounding.md).
    """
    if not 0.0 < start < 1.0:
        raise ValueError(f"start: expected a probability per step in (0, 1), found {start}")
    later = data.mask[:, 1:]
    if not later.any():
        raise ValueError("data: a switch rate needs episodes of two steps or more, found none")
    config, rates = world.config, [float(start)]
    try:
        for _ in range(int(iterations)):
            world.config = dataclasses.replace(config, latent_switch=rates[-1])
            users = posterior_paths(world, data, n_particles, seed)
            rates.append(float(users.switches[:, 1:][later].mean()))
            if abs(rates[-1] - rates[-2]) <= tolerance * rates[-2] or rates[-1] == 0.0:
                break
    finally:
        world.config = config
    return rates[-1], rates


def _gather(value: th.Tensor, ancestors: th.Tensor) -> th.Tensor:
    """``value`` ``(S, n, ...)`` with particle ``ancestors[k, i]`` in place of particle ``k`` of episode ``i``."""
    index = ancestors.reshape(*ancestors.shape, *([1] * (value.dim() - 2))).expand_as(value)
    return th.gather(value, 0, index)


@th.no_grad()
def posterior_paths(world: Any, data: TrajectoryDataset, n_particles: int = 128, seed: int = 0,
                    chunk: int = 8192) -> LoggedUsers:
    """One draw per logged episode of its hidden state's path from its posterior given the whole episode: the first
    step's noise, and with a switching kept state (``WorldConfig.latent_switch``) where it switched and to what
    (:class:`LoggedUsers`).  ``n_particles`` paths are drawn from the world's prior, its switches included, and
    one is resampled by the density of the whole episode under the world (the responses' and, in a deconfounding
    world, the logged platform actions'); with a switching state the paths are filtered, resampled after every
    step, and the one drawn at the end is a draw of the whole path given the episode (its ancestry kept).
    :func:`logged_users` pins them.

    :param world: a :class:`~sb3_demer.world.ReconstructedWorld` with a hidden memory and an episode latent
    :param data: the logged episodes (the training logs)
    :param n_particles: prior draws weighed per episode
    :param chunk: about this many episode steps (times ``n_particles``) per batched pass
    :raises ValueError: for a world without a Gaussian hidden state kept for the episode, or ``n_particles < 1``
    """
    from sb3_demer.training.likelihood import (agent_actions, episode_batch, memory_dim, normalised_episodes,
                                               switched_memory)

    cfg = world.config
    if not keeps_episode_state(cfg):
        raise ValueError("world: a posterior draw of an episode's hidden state needs a Gaussian hidden state kept for "
                         f"the episode, found hidden_memory={cfg.hidden_memory}, episode_latent={cfg.episode_latent}, "
                         f"hidden_types={cfg.hidden_types}")
    if int(n_particles) < 1:
        raise ValueError(f"n_particles: expected an integer >= 1, found {n_particles}")
    if not isinstance(data, TrajectoryDataset):
        raise TypeError(f"data: expected a TrajectoryDataset, found {type(data).__name__}")
    obs, act_a, _ = data.flat()
    world._joint_input(obs, act_a)  # the checks of every prediction: shapes, finite values
    policy, platform = world.joint_policy, world.platform_policy if cfg.deconfound else None
    ext, hid, s, dev = policy.mlp_extractor, world.hidden_dim, int(n_particles), world.device
    h = switch_rate(cfg)
    steps = normalised_episodes(world.spec, data, dev)
    gen = th.Generator().manual_seed(seed)
    size = max(1, episode_batch(steps, chunk) // s)
    parts: list[list[np.ndarray]] = [[], [], [], []]
    for start in range(0, data.n_episodes, size):
        ep = steps.subset(th.arange(start, min(start + size, data.n_episodes)))
        n, horizon = ep.mask.shape
        first = th.randn(s, n, hid, generator=gen).to(dev)
        memory = th.zeros(s, n, memory_dim(policy), device=dev)
        log_w = th.zeros(s, n, device=dev)
        switched = th.zeros(s, n, horizon, dtype=th.bool, device=dev)
        states = th.zeros(s, n, horizon, hid, device=dev)
        for t in range(horizon):
            eps = first if t == 0 else th.randn(s, n, hid, generator=gen).to(dev)
            if h and t > 0:  # a particle whose kept state switches takes a new user's (as the likelihood's do)
                switched[:, :, t] = th.rand(s, n, generator=gen).to(dev) < h
                memory = switched_memory(policy, ep, memory, switched[:, :, t], gen)
                states[:, :, t] = th.where(switched[:, :, t, None], memory[..., :hid], 0.0)
            x = th.cat([ep.obs[:, t], ep.act_a[:, t]], dim=1).expand(s, n, -1)
            latent, hidden = ext.actor_and_hidden(th.cat([x, memory, eps], dim=2).reshape(s * n, -1))
            if t == 0:
                start_hidden = hidden.reshape(s, n, hid)
            dist = policy._get_action_dist_from_latent(latent)
            step = dist.log_prob(agent_actions(policy.action_space, ep.act_b[:, t].repeat(s, 1))).reshape(s, n)
            if platform is not None:  # the logged platform action is evidence about the hidden state as well
                dist_a = platform.get_distribution(th.cat([ep.obs[:, t].repeat(s, 1), hidden], dim=1))
                step = step + dist_a.log_prob(agent_actions(platform.action_space,
                                                            ep.act_a[:, t].repeat(s, 1))).reshape(s, n)
            alive = ep.mask[:, t].bool()
            log_w = log_w + th.where(alive[None], step, th.zeros_like(step))
            memory = th.where(alive[None, :, None], policy.memory_of(hidden.reshape(s, n, hid)), memory)
            if h and t + 1 < horizon:  # a switching state is filtered: the paths resampled after every step
                ancestors = th.multinomial(th.softmax(log_w, dim=0).T.cpu(), s, replacement=True,
                                           generator=gen).T.to(dev)
                first, switched, states, start_hidden, memory = (_gather(v, ancestors) for v in
                                                                 (first, switched, states, start_hidden, memory))
                log_w = th.zeros_like(log_w)
        pick = th.multinomial(th.softmax(log_w, dim=0).T.cpu(), 1, generator=gen)[:, 0].to(dev)
        rows = th.arange(n, device=dev)
        for part, value in zip(parts, (first, switched, states, start_hidden), strict=True):
            part.append(value[pick, rows].cpu().numpy())
    noise, switches, new, start_states = (np.concatenate(p) for p in parts)
    return LoggedUsers(noise.astype(np.float32), switches, new.astype(np.float32), start_states.astype(np.float32))


__all__ = ["LoggedUsers", "PinnedUsers", "estimate_switch_rate", "hidden_noise", "logged_users", "posterior_paths",
           "posterior_start_noise", "step_noise", "switch_rate"]
