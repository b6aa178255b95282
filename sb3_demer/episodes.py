"""Predictions and likelihoods along logged episodes: what a world whose response depends on each episode's past
(DEMER's ``hidden_memory``) is asked instead of row-by-row questions.

Both functions take a :class:`~sb3_demer.world.ReconstructedWorld` and whole episodes; for a world without a
memory they agree with the row-by-row ``predict_action_b`` and ``log_prob_b``.  The world exposes them as
:meth:`~sb3_demer.world.ReconstructedWorld.predict_episodes` and
:meth:`~sb3_demer.world.ReconstructedWorld.sequence_log_prob_b`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

from sb3_demer.data import TrajectoryDataset


def _check(episodes: Any) -> TrajectoryDataset:
    if not isinstance(episodes, TrajectoryDataset):
        raise TypeError(f"episodes: expected a TrajectoryDataset, found {type(episodes).__name__}")
    return episodes


def predict_episodes(world: Any, episodes: TrajectoryDataset, deterministic: bool = True,
                     generator: th.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Responses and hidden actions along logged episodes: at every step the logged ``(o_A, a_A)``, with the hidden
    memory carried from the episode's previous steps.

    :return: ``act_b (n_episodes, T, act_b_dim)`` and ``a_H (n_episodes, T, hidden_dim)`` (at its mean given the
        memory), NaN at padding; one batched call per step for all episodes (each row checked once); the world's own
        per-row memory (:meth:`~sb3_demer.world.ReconstructedWorld.predict_action_b`'s) is left as it was
    """
    episodes = _check(episodes)
    n, horizon = episodes.n_episodes, episodes.horizon
    act_b = np.full((n, horizon, world.spec.act_b_dim), np.nan, np.float32)
    hidden = np.full((n, horizon, world.hidden_dim), np.nan, np.float32)
    memory = np.zeros((n, world.config.memory_dim), np.float32) if world.hidden_memory else None
    for t in range(horizon):
        alive = episodes.mask[:, t]  # the rows alive at this step continue from their own memories
        x, _ = world._joint_input(episodes.obs[alive, t], episodes.act_a[alive, t])
        mem = None if memory is None else memory[alive]
        if world.hidden_dim:
            hidden[alive, t] = world.joint_policy.hidden_action(x, True, None, mem)
        act_b[alive, t], after = world._respond(x, mem, deterministic, generator)
        if memory is not None:
            memory[alive] = after
    return act_b, hidden


@th.no_grad()
def sequence_log_prob_b(world: Any, episodes: TrajectoryDataset, n_samples: int = 64, seed: int = 0,
                        chunk: int = 8192) -> np.ndarray:
    """Per-step ``log p(a_B_t | o_A, a_A, a_B before t)`` ``(n_episodes, T)`` of logged episodes in raw units, NaN at
    padding; their sum over an episode is its log-likelihood.

    With a hidden memory the hidden chain is integrated out by a particle filter with ``n_samples`` particles per
    episode (:func:`~sb3_demer.training.likelihood.filtered_log_likelihood`, ``chunk`` steps at a time); without one
    each step is ``log_prob_b`` of its row (the past adds nothing).  In a deconfounding world, whose logged platform
    policy reads the hidden state, the particles are weighed by both logged actions and each step is the response's
    conditional ``log p(a_B_t | a_A_t, past)``.
    """
    from sb3_demer.training.likelihood import episode_batch, filtered_log_likelihood, normalised_episodes

    episodes = _check(episodes)
    out = np.full(episodes.mask.shape, np.nan)
    if not world.hidden_memory:
        out[episodes.mask] = world.log_prob_b(*episodes.flat(), n_samples=n_samples, seed=seed, chunk=chunk)
        return out
    obs, act_a, _ = episodes.flat()
    world._joint_input(obs, act_a)  # the checks of every prediction: shapes, finite values, the logged range
    steps = normalised_episodes(world.spec, episodes, world.device)
    gen = th.Generator().manual_seed(seed)
    size = episode_batch(steps, chunk)
    platform = world.platform_policy if world.config.deconfound else None  # the response's conditional likelihood
    parts = [filtered_log_likelihood(world.joint_policy, steps.subset(th.arange(i, min(i + size, len(out)))),
                                     n_samples, gen, platform, conditional=True).cpu().numpy()
             for i in range(0, len(out), size)]
    # normalised -> raw units, as log_prob_b
    lp = np.concatenate(parts) - world.spec.act_b_norm.log_scale()
    out[episodes.mask] = lp[episodes.mask]
    return out
