"""The starting point of a world whose hidden state is one of ``K`` types (``WorldConfig.hidden_types``).

Gradient ascent on a mixture's likelihood from networks that start alike hardly tells the types apart: the type that
explains the logs slightly better at the start gains weight, gets more of the logs to fit, and ends with all of them
(measured: one type kept 99% of the prior weight and ``pi_a`` read none of them).  Mixture models are commonly
started from a k-means clustering instead (scikit-learn's ``GaussianMixture`` does so by default); here the
clustered points are whole episodes, each summarised by the mean of its logged actions of both sides, which is where
a type that persists over the episode shows: a logged policy that aims at it moves its episode's mean action, a
response that follows it moves its mean response.  :func:`type_warm_start` fits the networks to that clustering for a
few epochs (each episode's type fixed to its cluster, up to a small smoothing) before the exact likelihood takes over.
"""

from __future__ import annotations

from typing import Any

import torch as th
from torch import nn

from sb3_demer.training.likelihood import LoggedEpisodes, actor_parameters, episode_batch, filtered_log_likelihood

#: the probability that a warm start's episode belongs to a type other than its cluster (shared among them)
SMOOTHING = 0.05


def episode_summaries(episodes: LoggedEpisodes) -> th.Tensor:
    """Each episode's mean logged ``a_A`` and ``a_B`` over its valid steps, each column standardised
    ``(n_episodes, act_a_dim + act_b_dim)``."""
    w = episodes.mask[:, :, None] / episodes.mask.sum(1).clamp(min=1)[:, None, None]
    x = th.cat([(episodes.act_a * w).sum(1), (episodes.act_b * w).sum(1)], dim=1)
    return (x - x.mean(0)) / x.std(0).clamp(min=1e-6)


def kmeans(x: th.Tensor, k: int, generator: th.Generator, n_init: int = 4, n_iter: int = 100) -> th.Tensor:
    """Labels ``(n,)`` of the best (least within-cluster sum of squares) of ``n_init`` runs of Lloyd's k-means on
    rows ``x`` ``(n, d)``, each seeded by k-means++ (Arthur & Vassilvitskii, 2007)."""
    n = x.shape[0]
    if n < k:
        raise ValueError(f"hidden_types: expected at least as many training episodes as types ({k}), found {n}")
    best, best_inertia = th.zeros(n, dtype=th.long), float("inf")
    for _ in range(n_init):
        centres = x[th.randint(n, (1,), generator=generator)]
        for _ in range(1, k):
            d2 = th.cdist(x, centres).min(1).values ** 2
            pick = th.multinomial(d2 / d2.sum() if d2.sum() > 0 else th.full_like(d2, 1.0 / n), 1,
                                  generator=generator)
            centres = th.cat([centres, x[pick]])
        for _ in range(n_iter):
            labels = th.cdist(x, centres).argmin(1)
            moved = th.stack([x[labels == j].mean(0) if (labels == j).any() else centres[j] for j in range(k)])
            if th.allclose(moved, centres):
                break
            centres = moved
        inertia = float(((x - centres[labels]) ** 2).sum())
        if inertia < best_inertia:
            best, best_inertia = labels, inertia
    return best


def type_warm_start(policy: Any, platform: nn.Module | None, episodes: LoggedEpisodes, n_epochs: int,
                    batch_size: int, learning_rate: float, generator: th.Generator) -> th.Tensor:
    """Fit a world of hidden types to a k-means clustering of its logged episodes (:func:`kmeans` of
    :func:`episode_summaries`): ``n_epochs`` of minibatch Adam on the episodes' likelihood with each episode's type
    distribution fixed to its cluster (``1 - SMOOTHING``) at the first step, plus ``pi_h``'s cross-entropy of the
    clusters at the first step (and, for a chain of types, at every step after a step in the cluster, so that it
    starts persistent).  Returns the labels ``(n_episodes,)``.

    :param policy: the joint policy (a :class:`~sb3_demer.policies.ConfounderPolicy` with ``hidden_types``)
    :param platform: a deconfounding world's ``pi_a(a_A | o_A, a_H)``, fitted with it; ``None``: none
    """
    ext = policy.mlp_extractor
    k = ext.hidden_types
    labels = kmeans(episode_summaries(episodes), k, generator).to(episodes.obs.device)
    prior = th.full((labels.shape[0], k), SMOOTHING / max(k - 1, 1), device=labels.device)
    prior[th.arange(labels.shape[0]), labels] = 1.0 - SMOOTHING
    log_prior = prior.log()
    modules = [policy] if platform is None else [policy, platform]
    opt = th.optim.Adam([p for m in modules for p in actor_parameters(m)], lr=learning_rate)
    n, horizon = episodes.obs.shape[:2]
    size = episode_batch(episodes, batch_size)
    steps = 1 if ext.episode_latent else horizon  # a chain of types: its steps learn to stay in the cluster too
    for _ in range(n_epochs):
        perm = th.randperm(n, generator=generator).to(labels.device)
        for i in range(0, n, size):
            idx = perm[i : i + size]
            part = episodes.subset(idx)
            ll = filtered_log_likelihood(policy, part, k, generator, platform, type_prior=log_prior[idx])
            loss = -ll.sum() / part.mask.sum().clamp(min=1)
            code = nn.functional.one_hot(labels[idx], k).to(part.obs.dtype)
            for t in range(steps):
                memory = th.zeros(idx.shape[0], ext.memory_dim, device=code.device) if t == 0 else \
                    policy.memory_of(code)
                context = ext.hidden_context(th.cat([part.obs[:, t], part.act_a[:, t], memory], dim=1))
                ce = nn.functional.nll_loss(ext.confounder.log_probs(context), labels[idx], reduction="none")
                loss = loss + (ce * part.mask[:, t]).sum() / part.mask[:, t].sum().clamp(min=1) / steps
            opt.zero_grad()
            loss.backward()
            opt.step()
    return labels
