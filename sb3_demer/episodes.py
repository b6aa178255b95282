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
    conditional ``log p(a_B_t | a_A_t, past)``.  Where its kept state may switch (``WorldConfig.latent_switch``)
    the particles switch too.
    """
    from sb3_demer.start_latents import switch_rate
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
                                     n_samples, gen, platform, conditional=True,
                                     switch=switch_rate(world.config)).cpu().numpy()
             for i in range(0, len(out), size)]
    # normalised -> raw units, as log_prob_b
    lp = np.concatenate(parts) - world.spec.act_b_norm.log_scale()
    out[episodes.mask] = lp[episodes.mask]
    return out


@th.no_grad()
def simulate_logged(world: Any, data: TrajectoryDataset, transition: Any, seed: int = 0) -> TrajectoryDataset:
    """The logs that the world's own model of the logged platform policy would write from ``data``'s start states
    (same lengths; one batched call per step for all episodes): ``a_A`` from the learned ``pi_a``, ``a_B`` from
    ``pi_hb``, the observation moved by ``transition``, the hidden memory carried.

    In a deconfounding world the hidden state is drawn first (``pi_h(o_A, m)``), and the logged policy's model
    (``pi_a(a_A | o_A, a_H)``) and the response read **the same draw**: the world's account of how the logs came
    about, confounding included, which the logs can check (:class:`~sb3_demer.certificate.Certifier` runs the
    confounding test on these and on the real logs).  Elsewhere ``pi_a(a_A | o_A)`` acts as any platform policy.

    :raises ValueError: for a world without a learned platform policy (GAIL)
    """
    from sb3_demer.start_latents import step_noise
    from wrappers.common import PolicySampler
    from wrappers.simulated import platform_action_space

    data = _check(data)
    policy, spec = world._require_platform(), world.spec
    n, horizon, hid = data.n_episodes, data.horizon, world.hidden_dim
    gen = th.Generator().manual_seed(seed)
    sampler = PolicySampler(policy, platform_action_space(spec))
    memory = np.zeros((n, world.config.memory_dim), np.float32) if world.hidden_memory else None
    obs, act_a, act_b = np.zeros_like(data.obs), np.zeros_like(data.act_a), np.zeros_like(data.act_b)
    o = data.obs[:, 0].astype(np.float32)
    for t in range(horizon):
        obs[:, t] = o
        obs_n = spec.obs_norm.normalize(o).astype(np.float32)
        eps, memory = step_noise(world, n, memory, False, gen)
        x_a = obs_n
        if world.config.deconfound:  # pi_h acts first: it reads <o_A, m> (a_A's columns are not read)
            feats = np.concatenate([obs_n, np.zeros((n, spec.act_a_width), np.float32), memory, eps], axis=1)
            hidden = world.joint_policy.mlp_extractor.hidden_action(th.as_tensor(feats, device=world.device))
            x_a = np.concatenate([obs_n, hidden.cpu().numpy()], axis=1).astype(np.float32)
        a = np.asarray(spec.act_a_norm.denormalize(sampler(x_a, gen, False)), np.float32).reshape(n, -1)
        if spec.act_a_space is None:  # the logged policy's model acts within the logged range, as the logs do
            a = np.clip(a, spec.act_a_low, spec.act_a_high)
        x, _ = world._joint_input(o, a)
        b, memory = world._respond(x, memory, False, gen, eps=eps)
        act_a[:, t], act_b[:, t] = a, np.asarray(b, np.float32).reshape(n, -1)
        if t + 1 < horizon:
            o = np.asarray(transition(o.copy(), a.copy(), act_b[:, t].copy()), np.float32)
    return TrajectoryDataset(obs, act_a, act_b, lengths=data.lengths, episode_ids=data.episode_ids,
                             feature_names=data.feature_names, act_a_space=data.act_a_space,
                             act_b_space=data.act_b_space)
