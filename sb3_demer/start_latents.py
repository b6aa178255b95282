"""Simulated users the logs explain: each episode's kept hidden state drawn from a logged episode's posterior.

A world with an episode latent (``WorldConfig.episode_latent``) draws a new episode's hidden state from ``pi_h`` at
its first step, the prior.  Its likelihood (an importance-weighted bound per episode) trains the response only
where some logged episode puts weight: a prior draw that explains no logged episode gets none of the gradient, and
the response there is whatever the networks started as.  Measured on the recommender (docs/deconfounding.md), up to
2.4% of the sessions drawn from the prior clicked nearly every item at every step (up to 146 clicks of 150; the
logs' most is 18): they made up the world's mean return while its median was 5 clicks against the logs' 8, and they
swamp the differences a policy search looks for.

With ``WorldConfig.start_latents="posterior"`` the trainer calls :func:`posterior_start_noise` after training: for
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
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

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
    pinned = getattr(world, "pinned_users", None)
    bank = world.start_noise if pinned is None else pinned
    if bank is not None and memory is not None:
        first = np.flatnonzero(memory[:, -1] == 0)
        if first.size and pinned is not None:
            if n != len(pinned):
                raise ValueError(f"logged_users: expected a simulation of one row per pinned user ({len(pinned)}), "
                                 f"found {n} rows")
            eps[first] = pinned[first]
        elif first.size:
            eps[first] = bank[th.randint(len(bank), (first.size,), generator=generator).numpy()]
    return eps


@contextmanager
def logged_users(world: Any, noise: np.ndarray) -> Iterator[Any]:
    """Within the block, row ``i`` of every simulation of ``world`` starts from ``noise[i]``: logged episode ``i``'s
    posterior draw (:func:`posterior_start_noise` on those episodes), so that a simulation whose rows are those
    episodes, in order, replays the same users (the module docstring).  The world's own draws are untouched.

    :param world: a :class:`~sb3_demer.world.ReconstructedWorld` with a hidden memory and an episode latent, or a
        reconstruction holding one
    :param noise: ``(n_episodes, hidden_dim)``
    """
    inner = getattr(world, "world", world)
    noise = np.asarray(noise, np.float32)
    if noise.ndim != 2 or noise.shape[1] != inner.hidden_dim:
        raise ValueError(f"logged_users: expected noise of shape (n_episodes, {inner.hidden_dim}), found "
                         f"{noise.shape}")
    inner.pinned_users = noise
    try:
        yield world
    finally:
        del inner.pinned_users


def keeps_episode_state(config: Any) -> bool:
    """Whether a world's configuration keeps a Gaussian hidden state for the episode (a hidden memory, an episode
    latent, no hidden types): what a posterior draw of a logged episode's hidden state needs."""
    return bool(config.hidden_memory and config.episode_latent and not config.hidden_types)


@th.no_grad()
def posterior_start_noise(world: Any, data: TrajectoryDataset, n_particles: int = 128, seed: int = 0,
                          chunk: int = 8192) -> np.ndarray:
    """One draw per logged episode of the first step's hidden noise from its posterior given the whole episode:
    ``(n_episodes, hidden_dim)`` float32 (see the module docstring).

    :param world: a :class:`~sb3_demer.world.ReconstructedWorld` with a hidden memory and an episode latent
    :param data: the logged episodes (the training logs)
    :param n_particles: prior draws weighed per episode
    :param chunk: about this many episode steps (times ``n_particles``) per batched pass
    :raises ValueError: for a world without a Gaussian hidden state kept for the episode, or ``n_particles < 1``
    """
    from sb3_demer.training.likelihood import agent_actions, episode_batch, memory_dim, normalised_episodes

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
    ext, hid, s = policy.mlp_extractor, world.hidden_dim, int(n_particles)
    steps = normalised_episodes(world.spec, data, world.device)
    gen = th.Generator().manual_seed(seed)
    size = max(1, episode_batch(steps, chunk) // s)
    out = []
    for start in range(0, data.n_episodes, size):
        ep = steps.subset(th.arange(start, min(start + size, data.n_episodes)))
        n, horizon = ep.mask.shape
        first = th.randn(s, n, hid, generator=gen).to(world.device)
        memory = th.zeros(s, n, memory_dim(policy), device=world.device)
        log_w = th.zeros(s, n, device=world.device)
        for t in range(horizon):
            eps = first if t == 0 else th.randn(s, n, hid, generator=gen).to(world.device)
            x = th.cat([ep.obs[:, t], ep.act_a[:, t]], dim=1).expand(s, n, -1)
            latent, hidden = ext.actor_and_hidden(th.cat([x, memory, eps], dim=2).reshape(s * n, -1))
            dist = policy._get_action_dist_from_latent(latent)
            step = dist.log_prob(agent_actions(policy.action_space, ep.act_b[:, t].repeat(s, 1))).reshape(s, n)
            if platform is not None:  # the logged platform action is evidence about the hidden state as well
                dist_a = platform.get_distribution(th.cat([ep.obs[:, t].repeat(s, 1), hidden], dim=1))
                step = step + dist_a.log_prob(agent_actions(platform.action_space,
                                                            ep.act_a[:, t].repeat(s, 1))).reshape(s, n)
            alive = ep.mask[:, t].bool()
            log_w = log_w + th.where(alive[None], step, th.zeros_like(step))
            memory = th.where(alive[None, :, None], policy.memory_of(hidden.reshape(s, n, hid)), memory)
        pick = th.multinomial(th.softmax(log_w, dim=0).T.cpu(), 1, generator=gen)[:, 0]
        out.append(first[pick.to(world.device), th.arange(n, device=world.device)].cpu().numpy())
    return np.concatenate(out).astype(np.float32)


__all__ = ["hidden_noise", "posterior_start_noise"]
