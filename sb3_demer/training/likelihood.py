"""The logged data's likelihood inside adversarial training: a grounding term, and model selection by it.

Why: in the driver world the program effects that decide a policy's value are small against the response noise
(cutting the bonus by 8 costs about 0.45 orders per driver-day against a per-sample noise of about 1.55); a
discriminator that sees ~1.4k fresh samples per step hardly detects that, maximum likelihood estimates it
directly. GAIL-family methods are commonly regularised by behaviour cloning for this reason (imitation #582,
#587). The likelihood of ``pi_hb`` is the *marginal* one, the hidden action integrated out by Monte Carlo,

.. math::

    \\log \\pi_{hb}(a_B \\mid o, a_A) \\approx \\log \\frac{1}{S} \\sum_{s=1}^{S} \\pi_b(a_B \\mid o, a_A, \\pi_h(o, a_A, \\varepsilon_s)),
    \\qquad \\varepsilon_s \\sim N(0, I),

not the likelihood under one draw of ``eps`` per sample, which is highest when ``pi_b`` ignores the hidden action.

* :class:`LikelihoodTerm` takes ``steps`` Adam steps on a minibatch of the logged data's negative (marginal)
  log-likelihood after every policy update of an agent (its actor parameters only), whatever the algorithm
  (TRPO's natural-gradient step has no place for an extra loss term, so the term is its own proximal step).
* :func:`validation_nll` scores a world on held-out logged episodes, for keeping the best iterate.

**With a hidden memory** (``pi_h`` observes its previous hidden action) the hidden actions of an episode form a
chain and the likelihood is the episode's, ``log p(a_B_1..T | o, a_A) = sum_t log p(a_B_t | a_B_<t, o, a_A)``,
estimated by a particle filter (:func:`filtered_log_likelihood`): ``S`` particles of the hidden chain per episode,
moved by ``pi_h``, weighted by ``pi_b``'s density of the logged response and resampled every step; each step's term
is ``log (1/S) sum_s w_t^s``.  As a training objective this is the filtering variational objective (FIVO, Maddison et
al. 2017): gradients flow through the weights and the reparameterised hidden actions, not through the resampling.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.distributions import BernoulliDistribution, DiagGaussianDistribution, Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from sb3_demer.data import DataSpec, TrajectoryDataset
from sb3_demer.training.posterior import gaussian_log_prob
from wrappers.common import agent_actions


def actor_parameters(policy: nn.Module) -> list[nn.Parameter]:
    """The actor's parameters, by the rule sb3-contrib's TRPO uses: names without "value"."""
    return [p for n, p in policy.named_parameters() if "value" not in n]


def normalised_steps(spec: DataSpec, data: TrajectoryDataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The valid logged steps of ``data`` in the agents' normalised units: ``(obs, act_a, act_b)``, each ``(n, dim)``."""
    obs, act_a, act_b = data.flat()
    return spec.obs_norm.normalize(obs), spec.act_a_norm.normalize(act_a), spec.act_b_norm.normalize(act_b)


class LoggedEpisodes(NamedTuple):
    """Logged episodes as normalised tensors: ``obs``, ``act_a``, ``act_b`` ``(n_episodes, T, dim)``, ``mask``
    ``(n_episodes, T)`` (1 at valid steps, 0 at padding) and ``response`` ``(n_episodes, T)`` (1 where the logged
    response is evidence, 0 where it is treated as unobserved: padding, and aimed steps with
    ``response_steps="unaimed"``); ``component`` ``(n_episodes, T)``, where known, the index of the mixture
    component of the logged policy's model that chose each logged action (``LikelihoodConfig.aimed_component``;
    ``None``: unknown everywhere); ``pinned`` ``(n_episodes, T)``, where given, 1 at the steps whose response is
    evidence about the hidden state only (``response_steps="pinned"``: in training, their gradient does not reach the
    response's parameters; ``None``: nowhere); ``centre_draws``, with ``response_steps="deviation"``: the draws of a
    new user's state whose mean response a pinned step's gradient is taken relative to (:func:`deviation_correction`;
    0: the pinned steps' gradient reaches the hidden state only)."""

    obs: th.Tensor
    act_a: th.Tensor
    act_b: th.Tensor
    mask: th.Tensor
    response: th.Tensor
    component: th.Tensor | None = None
    pinned: th.Tensor | None = None
    centre_draws: int = 0

    def subset(self, idx: th.Tensor) -> LoggedEpisodes:
        return LoggedEpisodes(*(x[idx] if isinstance(x, th.Tensor) else x for x in self))


def normalised_episodes(spec: DataSpec, data: TrajectoryDataset, device: th.device | str = "cpu",
                        response: np.ndarray | None = None, component: np.ndarray | None = None,
                        pinned: np.ndarray | None = None, centre_draws: int = 0) -> LoggedEpisodes:
    """``data``'s episodes in the agents' normalised units (padding normalised too, and masked); ``response``: the
    steps ``(n_episodes, T)`` whose logged response is evidence (``None``: every valid step); ``component``: the
    logged actions' known mixture components ``(n_episodes, T)`` (``None``: unknown); ``pinned``: the steps
    ``(n_episodes, T)`` whose response informs the hidden state only (``None``: none); ``centre_draws``: with
    ``pinned``, the draws of a new user's state whose mean response a pinned step's gradient is taken relative to (0:
    it informs the hidden state only; ``response_steps="deviation"``)."""
    counts = data.mask if response is None else data.mask & response
    parts = (spec.obs_norm.normalize(data.obs), spec.act_a_norm.normalize(data.act_a),
             spec.act_b_norm.normalize(data.act_b), data.mask.astype(np.float32), counts.astype(np.float32))
    known = None if component is None else th.as_tensor(np.asarray(component, np.int64), device=device)
    held = None if pinned is None else th.as_tensor(np.asarray(data.mask & pinned, bool), device=device)
    return LoggedEpisodes(*(th.as_tensor(np.asarray(x, np.float32), device=device) for x in parts), known, held,
                          int(centre_draws))


def memory_dim(policy: nn.Module) -> int:
    """The hidden memory's width of a joint policy (0 for a platform policy or a policy without one)."""
    return int(getattr(policy, "memory_dim", 0))


def episode_proposal(proposal: nn.Module, episodes: LoggedEpisodes) -> tuple[th.Tensor, th.Tensor]:
    """``(mean, log sigma)`` ``(n_episodes, hidden_dim)`` of a proposal for the hidden action kept for an episode
    (``WorldConfig.episode_latent``): the proposal's outputs at every valid step (from a zero memory) averaged over
    the episode, so it sees all of it."""
    n_ep, horizon, _ = episodes.obs.shape
    x = th.cat([episodes.obs, episodes.act_a], dim=2).reshape(n_ep * horizon, -1)
    memory = th.zeros(n_ep * horizon, proposal.memory_dim, device=x.device)
    mean, log_std = (q.reshape(n_ep, horizon, -1) for q in proposal(x, episodes.act_b.reshape(n_ep * horizon, -1),
                                                                      memory))
    w = episodes.mask[:, :, None] / episodes.mask.sum(1).clamp(min=1)[:, None, None]
    return (mean * w).sum(1), (log_std * w).sum(1)


def filtered_log_likelihood(policy: ActorCriticPolicy, episodes: LoggedEpisodes, n_particles: int,
                            generator: th.Generator | None = None, platform: ActorCriticPolicy | None = None,
                            conditional: bool = False, proposal: nn.Module | None = None,
                            type_prior: th.Tensor | None = None, switch: float = 0.0) -> th.Tensor:
    """Per-step ``log p(a_B_t | a_B_<t, o, a_A)`` ``(n_episodes, T)`` (0 at padding) of a joint policy with a hidden
    memory, by a particle filter with ``n_particles`` particles per episode (one batched forward pass per step).

    Particles start from the memory's initial value (zero), are moved by ``pi_h``, weighted by ``pi_b``'s density
    of the logged ``a_B_t`` and resampled (multinomial, not differentiated) after every valid step.  With an episode
    latent (``WorldConfig.episode_latent``: ``pi_h`` acts at the first step only) the particles are drawn once and
    never resampled, each weighed by its whole episode so far: an importance-weighted bound per episode, whose
    ``proposal`` sees all the episode's steps (:func:`episode_proposal`); with ``switch`` (a kept state that may
    switch, ``WorldConfig.latent_switch``) each particle switches at that rate per step to a new user's state
    (:func:`switched_memory`) and the particles are resampled after every step, as without a kept state: the
    switches renew them.  With hidden types
    (``WorldConfig.hidden_types = K``) the particles are the ``K`` types themselves, weighted by ``pi_h``'s
    probabilities of them at the first step and, unless the type is kept, moved at every later step by ``pi_h``'s
    probabilities of the next type given the previous one (the forward algorithm of a hidden Markov model): the
    likelihood is exact (``n_particles`` is not used).

    :param platform: a deconfounding world's ``pi_a(a_A | o_A, a_H)`` (its ``pi_h`` acts before the platform): the
        particles are weighted by the density of both logged actions, and each step's term is
        ``log p(a_A_t, a_B_t | past)``, the episodes' joint likelihood, which identifies the hidden state from the
        logged policy's actions too
    :param conditional: with ``platform``, each step's term is ``log p(a_B_t | a_A_t, past)`` instead (the joint
        less ``log p(a_A_t | past)``): the response's likelihood, comparable with a world without ``platform``
    :param proposal: a learned ``q(a_H | o_A, a_A, a_B, m)`` (:class:`~sb3_demer.training.posterior.HiddenPosterior`)
        that proposes the particles instead of ``pi_h``; each weight gains ``log p(a_H | o_A, m) - log q(a_H | ...)``
    :param type_prior: with hidden types, log-probabilities ``(n_episodes, K)`` of each episode's type used instead
        of ``pi_h``'s (:func:`~sb3_demer.training.types.type_warm_start`)
    :param switch: with an episode latent, the probability per step that the kept state switches (0: kept, the
        importance-weighted bound; the trainer fits with 0, since resampling cuts the gradient that reaches the first
        step's draw from the later steps)
    """
    n_ep, horizon, _ = episodes.obs.shape
    ext = policy.mlp_extractor
    types = int(getattr(ext, "hidden_types", 0))  # K types: one particle per type, the sum over them exact
    if types and proposal is not None:
        raise ValueError("proposal: a world of hidden types sums its likelihood over the types; it takes none")
    hid, s, dev = policy.hidden_dim, types or n_particles, episodes.obs.device
    kept = int(getattr(ext, "episode_latent", 0))  # a_H's first dimensions: one draw per episode
    h = float(switch) if kept and not types else 0.0  # the kept state switches at this rate per step
    pooled = None if proposal is None or not kept else [q.repeat(s, 1) for q in episode_proposal(proposal, episodes)]
    memory = th.zeros(s, n_ep, memory_dim(policy), device=dev)
    log_weights = th.full((s, n_ep), -math.log(s), device=dev)  # the particles' normalised weights
    out = []
    for t in range(horizon):
        if h and t > 0:  # a particle whose kept state switches takes a new user's: pi_h's first-step draw
            memory = switched_memory(policy, episodes, memory, th.rand(s, n_ep, generator=generator).to(dev) < h,
                                     generator)
        x = th.cat([episodes.obs[:, t], episodes.act_a[:, t]], dim=1).expand(s, n_ep, -1)
        eps = th.randn(s, n_ep, hid, generator=generator).to(dev)
        feats = th.cat([x, memory, eps], dim=2).reshape(s * n_ep, -1)
        correction = 0.0
        if types and (t == 0 or not kept):  # particle k is type k, weighted by its probability given the past
            hidden = th.eye(types, device=dev).repeat_interleave(n_ep, dim=0)
            step_probs = ext.confounder.log_probs(ext.hidden_context(feats)).reshape(s, n_ep, types)  # [from, ep, to]
            if t == 0:  # pi_h(k | o_A), or the given prior
                log_weights = (step_probs[0] if type_prior is None else type_prior).T
            else:  # the forward algorithm: the previous step's posterior moved by pi_h(k | o_A, previous type)
                log_weights = th.logsumexp(log_weights[:, :, None] + step_probs, dim=0).T
            latent = ext.actor_given_hidden(x.reshape(s * n_ep, -1), hidden)
        elif proposal is None or (t > 0 and kept == hid):  # one pass of pi_h (or the kept draw) for weights and move
            latent, hidden = ext.actor_and_hidden(feats)
        else:  # the particles proposed given the step's logged response, reweighed by the prior pi_h
            x_flat, m_flat = x.reshape(s * n_ep, -1), memory.reshape(s * n_ep, -1)
            q_mean, q_log_std = proposal(x_flat, episodes.act_b[:, t].repeat(s, 1), m_flat)
            if pooled is not None:  # the kept dimensions proposed from all the episode's steps
                q_mean, q_log_std = (th.cat([whole[:, :kept], step[:, kept:]], dim=1)
                                     for whole, step in zip(pooled, (q_mean, q_log_std), strict=True))
            hidden = q_mean + q_log_std.exp() * eps.reshape(s * n_ep, -1)
            p_mean, p_log_std = ext.confounder.gaussian(ext.hidden_context(feats))
            drawn = 0 if t == 0 else kept  # after the first step the kept dimensions are not drawn again
            hidden = ext.keep(hidden, m_flat)
            correction = (gaussian_log_prob(hidden[:, drawn:], p_mean[:, drawn:], p_log_std[:, drawn:])
                          - gaussian_log_prob(hidden[:, drawn:], q_mean[:, drawn:], q_log_std[:, drawn:])
                          ).reshape(s, n_ep)
            latent = ext.actor_given_hidden(x_flat, hidden)
        dist = policy._get_action_dist_from_latent(latent)
        act_b = agent_actions(policy.action_space, episodes.act_b[:, t].repeat(s, 1))
        log_w = dist.log_prob(act_b).reshape(s, n_ep)
        if episodes.pinned is not None and th.is_grad_enabled() and bool(episodes.pinned[:, t].any()):
            if episodes.centre_draws:  # the pinned steps teach how users differ, not the users' mean response
                shift = deviation_correction(policy, episodes, x.reshape(s * n_ep, -1), dist, act_b, generator)
                log_w = log_w + shift * episodes.pinned[None, :, t]
            else:  # the pinned steps teach who the user is alone
                log_w = pinned_response(policy, x.reshape(s * n_ep, -1), hidden, act_b, log_w, episodes.pinned[:, t])
        log_w = log_w * episodes.response[:, t] + correction  # an unobserved response weighs nothing
        if platform is not None:  # the logged platform action is evidence about the hidden state as well
            obs_h = th.cat([episodes.obs[:, t].repeat(s, 1), hidden], dim=1)
            dist_a = platform.get_distribution(obs_h)
            act_a = agent_actions(platform.action_space, episodes.act_a[:, t].repeat(s, 1))
            log_a = (dist_a.log_prob(act_a) if episodes.component is None else
                     dist_a.labelled_log_prob(act_a, episodes.component[:, t].repeat(s))).reshape(s, n_ep)
            log_w = log_w + log_a
        joint = th.logsumexp(log_weights + log_w, dim=0)
        step = joint
        if platform is not None and conditional:
            step = joint - th.logsumexp(log_weights + log_a + correction, dim=0)
        out.append(step)
        if t + 1 < horizon:
            alive = episodes.mask[:, t].bool()
            hidden = hidden.reshape(s, n_ep, hid)
            if (kept and not h) or types:  # no resampling: a particle's weight is its whole episode's so far (an
                # importance-weighted bound; with types, the posterior probability of the type).  A kept state that
                # may switch is filtered, resampled as any: the switches renew the particles
                log_weights = th.where(alive[None], log_weights + log_w - joint, log_weights)
            else:
                with th.no_grad():
                    ancestors = th.multinomial(th.softmax(log_w, dim=0).T.cpu(), s, replacement=True,
                                               generator=generator).T.to(dev)
                hidden = th.gather(hidden, 0, ancestors[..., None].expand(s, n_ep, hid))
            memory = th.where(alive[None, :, None], policy.memory_of(hidden), memory)
    return th.stack(out, dim=1) * episodes.mask


def pinned_response(policy: ActorCriticPolicy, x: th.Tensor, hidden: th.Tensor, act_b: th.Tensor,
                    log_prob: th.Tensor, pinned: th.Tensor) -> th.Tensor:
    """``log_prob`` ``(S, n_episodes)``, the response's log-density of the logged ``act_b`` given ``x`` (``o_A``,
    ``a_A``) and the particles' ``hidden`` (``(S * n_episodes, ...)`` rows), with the same values but, in the
    episodes ``pinned`` ``(n_episodes,)`` booleans, a gradient that reaches the response's parameters not at all and
    the hidden state (and what drew it: ``pi_h``, the posterior) in full (``response_steps="pinned"``).  Where the
    response reads the hidden state through a centred hidden part (``WorldConfig.hidden_effect="centred"``), that
    part's parameters are the hidden state's and take the gradient too; the action part and the head do not.

    ``f(theta, h) - f(theta, sg(h)) + sg(f(theta, sg(h)))``: the value is ``f``'s, the gradient in ``theta`` cancels
    between the first two terms, the one in ``h`` is the first term's (``sg``: no gradient; with a centred hidden
    part, ``sg`` of the part's whole output, so ``theta`` is the action part and the head alone).  One more pass of
    the response's network, on the rows' hidden state detached."""
    ext = policy.mlp_extractor
    latent = ext.actor_given_hidden(x, hidden, held=True) if ext.centred_hidden else \
        ext.actor_given_hidden(x, hidden.detach())
    held = policy._get_action_dist_from_latent(latent)
    log_held = held.log_prob(act_b).reshape(log_prob.shape)
    return th.where(pinned[None], log_prob - log_held + log_held.detach(), log_prob)


def switched_memory(policy: ActorCriticPolicy, episodes: LoggedEpisodes, memory: th.Tensor, switch: th.Tensor,
                    generator: th.Generator | None = None) -> th.Tensor:
    """Memories ``(S, n_episodes, memory_dim)`` in which the particles ``switch`` (booleans ``(S, n_episodes)``)
    hold a new user's kept state (``WorldConfig.latent_switch``): ``pi_h``'s draw at their episode's first step (its
    first observation, an empty memory), the law of a user's state at the start, whatever the current step.  Drawn
    at the first step's context rather than the current one, a new state cannot depend on what the platform did
    before: the switch is exogenous, as a user's new interest is."""
    if not bool(switch.any()):
        return memory
    s, n = switch.shape
    new = policy.memory_of(new_users(policy, episodes, s, generator).reshape(s, n, -1))
    return th.where(switch[..., None], new, memory)


def new_users(policy: ActorCriticPolicy, episodes: LoggedEpisodes, n_draws: int,
              generator: th.Generator | None = None) -> th.Tensor:
    """``n_draws`` new users' hidden states per episode, ``(n_draws * n_episodes, hidden_dim)`` (draw-major):
    ``pi_h``'s draws at the episode's first step (its first observation, an empty memory), the law of a user's state
    at the start, which the platform's later actions cannot have selected."""
    n = episodes.obs.shape[0]
    first = th.cat([episodes.obs[:, 0], episodes.act_a[:, 0]], dim=1).repeat(n_draws, 1)
    eps = th.randn(n_draws * n, policy.hidden_dim, generator=generator).to(first.device)
    feats = th.cat([first, th.zeros(n_draws * n, memory_dim(policy), device=first.device), eps], dim=1)
    return policy.mlp_extractor.hidden_action(feats)


#: a Bernoulli response's click probability is bounded away from 0 and 1 by this in the score of
#: :func:`deviation_correction`, which divides by ``p (1 - p)``
_SCORE_PROB_FLOOR = 0.01


def mean_parameter(dist: Distribution) -> th.Tensor:
    """The response's mean ``(n, dim)``: a Bernoulli response's probabilities, a Gaussian one's means (the
    responses ``response_steps="deviation"`` takes)."""
    if isinstance(dist, BernoulliDistribution):
        return dist.distribution.probs
    if isinstance(dist, DiagGaussianDistribution):
        return dist.distribution.mean
    raise ValueError(f"response_steps: 'deviation' needs a Bernoulli (MultiBinary) or Gaussian (Box) response, found "
                     f"{type(dist).__name__}")


def mean_score(dist: Distribution, act_b: th.Tensor) -> th.Tensor:
    """``d log p(a_B) / d mean`` ``(n, dim)`` per dimension, no gradient: ``(y - p) / (p (1 - p))`` for a Bernoulli
    response (``p`` within ``[0.01, 0.99]``), ``(y - mu) / sigma^2`` for a Gaussian one."""
    with th.no_grad():
        if isinstance(dist, BernoulliDistribution):
            p = dist.distribution.probs.clamp(_SCORE_PROB_FLOOR, 1.0 - _SCORE_PROB_FLOOR)
            return (act_b.float() - p) / (p * (1.0 - p))
        mean = mean_parameter(dist)
        return (act_b - mean) / dist.distribution.stddev.pow(2)


def deviation_correction(policy: ActorCriticPolicy, episodes: LoggedEpisodes, rows: th.Tensor, dist: Distribution,
                         act_b: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
    """``(S, n_episodes)``, zero in value, to add to the response's log-density ``log p(a_B | x, h)`` of ``S``
    particles ``dist`` at ``rows`` ``<o_A, a_A>`` ``(S * n_episodes, ...)`` so that its gradient in the response's
    parameters is that of the user's response less new users' mean response at the step
    (``response_steps="deviation"``).

    ``-sg(g) . (c - sg(c))``, where ``g = d log p / d mu`` at the particle's mean ``mu(x, h)`` and ``c`` the mean of
    ``mu(x, h')`` over ``episodes.centre_draws`` new users ``h'`` (:func:`new_users`, no gradient to what drew them):
    the parameters' gradient becomes ``g . (d mu(x, h) - d c)``.  A change of the parameters that moves every
    user's response alike gets none of it: at a step whose action was aimed at the user's hidden state the logged
    response is meant to teach who that user is and how users differ, and the unaimed steps what the action does to
    the users a new policy would meet.  This is not a constraint: the step taken can still move ``c``, since what
    raises this user's response may raise similar new users' too (on the recommender it does,
    docs/deconfounding.md).  The gradient in the hidden state is the log-density's own.  One more pass of the
    response's network on ``centre_draws`` rows per episode."""
    n = episodes.obs.shape[0]
    s = rows.shape[0] // n
    k = episodes.centre_draws
    score = mean_score(dist, act_b)  # first: SB3 policies reuse one distribution object, which the next pass refills
    with th.no_grad():
        users = new_users(policy, episodes, k, generator)
    latent = policy.mlp_extractor.actor_given_hidden(rows[:n].repeat(k, 1), users)  # rows are particle-major
    centre = mean_parameter(policy._get_action_dist_from_latent(latent)).reshape(k, n, -1).mean(0)
    shift = (centre - centre.detach()).repeat(s, 1)
    return -(score * shift).sum(dim=1).reshape(s, n)


def sequence_nll(policy: ActorCriticPolicy, episodes: LoggedEpisodes, n_particles: int,
                 generator: th.Generator | None = None, platform: ActorCriticPolicy | None = None,
                 proposal: nn.Module | None = None) -> th.Tensor:
    """Mean negative log-likelihood per valid step of logged episodes under a joint policy with a hidden memory
    (with a deconfounding world's ``platform``: of both logged actions; with a ``proposal``, its particles; see
    :func:`filtered_log_likelihood`)."""
    ll = filtered_log_likelihood(policy, episodes, n_particles, generator, platform, proposal=proposal)
    return -ll.sum() / episodes.mask.sum().clamp(min=1)


def episode_batch(episodes: LoggedEpisodes, batch_size: int) -> int:
    """Episodes per minibatch holding about ``batch_size`` steps."""
    return max(1, min(episodes.obs.shape[0], batch_size // max(1, episodes.obs.shape[1])))


def nll(policy: ActorCriticPolicy, role: str, obs: th.Tensor, act_a: th.Tensor, act_b: th.Tensor, hidden_dim: int,
        generator: th.Generator | None = None) -> th.Tensor:
    """Mean negative log-likelihood of logged (normalised) actions under an agent's policy.

    :param role: ``"a"``: ``-log pi_a(a_A | o_A)``; ``"hb"``: ``-log pi_hb(a_B | o_A, a_A, eps)`` with fresh exogenous
        noise ``eps`` per sample, the likelihood given one draw of the hidden action (a stochastic estimate whose
        gradient is unbiased for that objective; without a confounder it is exact)
    """
    if role == "a":
        x, y = obs, act_a
    else:
        eps = th.randn(obs.shape[0], hidden_dim, generator=generator).to(obs.device)
        x, y = th.cat([obs, act_a, eps], dim=1), act_b
    _, log_prob, _ = policy.evaluate_actions(x, agent_actions(policy.action_space, y))
    return -log_prob.mean()


def minibatches(name: str, role: str, policy: ActorCriticPolicy, samples: tuple[th.Tensor, ...],
                episodes: LoggedEpisodes | None, batch_size: int, hidden_dim: int, n_samples: int,
                generator: th.Generator, platform: ActorCriticPolicy | None = None,
                proposal: nn.Module | None = None) -> tuple[int, int, Any]:
    """How agent ``name``'s likelihood is taken on minibatches: ``(units, units per minibatch, nll(index))``, a unit
    being a logged step (:func:`marginal_nll`) or, for a joint policy with a hidden memory, a whole logged episode
    (:func:`sequence_nll`, about ``batch_size`` steps per minibatch; with a deconfounding world's ``platform``, the
    likelihood of both logged actions)."""
    if role == "hb" and memory_dim(policy):
        if episodes is None:
            raise ValueError(f"episodes: {name} has a hidden memory, whose likelihood needs the logged episodes")
        return (episodes.obs.shape[0], episode_batch(episodes, batch_size),
                lambda idx: sequence_nll(policy, episodes.subset(idx), n_samples, generator, platform, proposal))
    n = samples[0].shape[0]
    return (n, min(batch_size, n),
            lambda idx: marginal_nll(policy, role, *(x[idx] for x in samples), hidden_dim, n_samples, generator,
                                     proposal))


def fit_actors(policies: dict[str, tuple[str, ActorCriticPolicy]], samples: tuple[np.ndarray, ...], hidden_dim: int,
               n_epochs: int, batch_size: int, learning_rate: float, generator: th.Generator,
               device: th.device, n_samples: int = 16, episodes: LoggedEpisodes | None = None) -> dict[str, float]:
    """``n_epochs`` of minibatch Adam on :func:`marginal_nll` for each ``{name: (role, policy)}`` (the warm start);
    the last loss per name.  A joint policy with a hidden memory fits :func:`sequence_nll` on ``episodes`` instead
    (minibatches of whole episodes holding about ``batch_size`` steps)."""
    data = tuple(th.as_tensor(x, device=device) for x in samples)
    out = {}
    for name, (role, policy) in policies.items():
        opt = th.optim.Adam(actor_parameters(policy), lr=learning_rate)
        last = float("nan")
        n, step, batch_nll = minibatches(name, role, policy, data, episodes, batch_size, hidden_dim, n_samples,
                                         generator)
        for _ in range(n_epochs):
            perm = th.randperm(n, generator=generator).to(device)
            for i in range(0, n, step):
                loss = batch_nll(perm[i : i + step])
                opt.zero_grad()
                loss.backward()
                opt.step()
                last = loss.item()
        out[name] = last
    return out


def marginal_nll(policy: ActorCriticPolicy, role: str, obs: th.Tensor, act_a: th.Tensor, act_b: th.Tensor,
                 hidden_dim: int, n_samples: int, generator: th.Generator | None = None,
                 proposal: nn.Module | None = None) -> th.Tensor:
    """Mean negative log-likelihood of logged (normalised) actions, ``pi_hb``'s hidden action marginalised.

    :param role: ``"a"`` (``pi_a``, exact) or ``"hb"`` (``pi_hb``; exact without a confounder, otherwise the
        log-mean-exp over ``n_samples`` draws of ``eps`` per row, one batched forward pass of ``n_samples * n`` rows)
    :param proposal: a learned ``q(a_H | o_A, a_A, a_B)`` (:class:`~sb3_demer.training.posterior.HiddenPosterior`,
        no memory): the draws of ``a_H`` come from it and each is weighed by ``pi_h``'s density over ``q``'s, the
        importance-weighted bound (IWAE), tighter than drawing from ``pi_h`` for the same number of draws
    """
    if role == "hb" and memory_dim(policy):
        raise ValueError("hidden_memory: this joint policy's likelihood depends on each episode's past; use "
                         "sequence_nll on whole episodes")
    if role == "a" or hidden_dim == 0:
        return nll(policy, role, obs, act_a, act_b, hidden_dim, generator)
    m, s = obs.shape[0], n_samples
    eps = th.randn(s, m, hidden_dim, generator=generator).to(obs.device)
    obs_act, correction = th.cat([obs, act_a], dim=1), 0.0
    if proposal is None:
        latent, _ = policy.mlp_extractor.actor_and_hidden_draws(obs_act, eps)
    else:
        ext = policy.mlp_extractor
        q_mean, q_log_std = proposal(obs_act, act_b, obs_act[:, :0])
        hidden = q_mean + q_log_std.exp() * eps  # (s, m, hidden_dim)
        p_mean, p_log_std = ext.confounder.gaussian(ext.hidden_context(obs_act))
        correction = gaussian_log_prob(hidden, p_mean, p_log_std) - gaussian_log_prob(hidden, q_mean, q_log_std)
        latent = ext.actor_given_hidden(obs_act.expand(s, m, -1).reshape(s * m, -1), hidden.reshape(s * m, -1))
    log_prob = policy._get_action_dist_from_latent(latent).log_prob(
        agent_actions(policy.action_space, act_b.repeat(s, 1))).reshape(s, m) + correction
    return -(th.logsumexp(log_prob, dim=0) - math.log(s)).mean()


@th.no_grad()
def validation_nll(policy: ActorCriticPolicy, samples: tuple[th.Tensor, ...] | LoggedEpisodes, hidden_dim: int,
                   n_samples: int, seed: int = 0, chunk: int = 4096, platform: ActorCriticPolicy | None = None,
                   proposal: nn.Module | None = None, switch: float = 0.0) -> float:
    """``pi_hb``'s mean marginal negative log-likelihood on held-out samples, with a fixed noise seed (on held-out
    :class:`LoggedEpisodes` for a policy with a hidden memory: :func:`sequence_nll`, ``chunk`` steps at a time; with
    a deconfounding world's ``platform``, of both logged actions; with ``switch``, a kept state that switches at
    that rate, :func:`filtered_log_likelihood`)."""
    gen = th.Generator().manual_seed(seed)
    if isinstance(samples, LoggedEpisodes):
        size, total = episode_batch(samples, chunk), 0.0
        for i in range(0, samples.obs.shape[0], size):
            part = samples.subset(th.arange(i, min(i + size, samples.obs.shape[0])))
            total += float(filtered_log_likelihood(policy, part, n_samples, gen, platform, proposal=proposal,
                                                   switch=switch).sum())
        return -total / max(float(samples.mask.sum()), 1.0)
    n = samples[0].shape[0]
    total = 0.0
    for i in range(0, n, chunk):
        part = tuple(x[i : i + chunk] for x in samples)
        total += float(marginal_nll(policy, "hb", *part, hidden_dim, n_samples, gen, proposal)) * part[0].shape[0]
    return total / max(n, 1)


class LikelihoodTerm:
    """Proximal maximum-likelihood steps on the logged data after each policy update of an agent.

    :param policies: ``{agent name: (role, policy)}``
    :param samples: the logged training steps, normalised ``(obs, act_a, act_b)``
    :param hidden_dim: dimension of the hidden action
    :param learning_rate: Adam step size: the term's weight against the adversarial update
    :param steps: Adam steps after each update
    :param batch_size: logged samples per step
    :param n_samples: Monte-Carlo draws of the hidden noise per sample
    :param seed: seed of the minibatches and the noise
    :param device: torch device of the samples
    :param episodes: the logged training episodes, for a joint policy with a hidden memory (its term is
        :func:`sequence_nll` on minibatches of whole episodes holding about ``batch_size`` steps)
    """

    def __init__(self, policies: dict[str, tuple[str, ActorCriticPolicy]], samples: tuple[np.ndarray, ...],
                 hidden_dim: int, learning_rate: float, steps: int, batch_size: int, n_samples: int,
                 seed: int | None, device: th.device, episodes: LoggedEpisodes | None = None) -> None:
        self.policies, self.hidden_dim = policies, hidden_dim
        self.steps, self.batch_size, self.n_samples = steps, batch_size, n_samples
        self.samples = tuple(th.as_tensor(x, device=device) for x in samples)
        self.optimizers = {name: th.optim.Adam(actor_parameters(policy), lr=learning_rate)
                           for name, (_, policy) in policies.items()}
        self.generator = th.Generator().manual_seed(0 if seed is None else seed)
        self._batches = {name: minibatches(name, role, policy, self.samples, episodes, batch_size, hidden_dim,
                                           n_samples, self.generator) for name, (role, policy) in policies.items()}
        self.last: dict[str, float] = {}

    def step(self, name: str) -> float:
        """``steps`` Adam steps on agent ``name``'s negative log-likelihood; returns the last minibatch's value."""
        n, size, batch_nll = self._batches[name]
        for _ in range(self.steps):
            idx = th.randint(0, n, (size,), generator=self.generator).to(self.samples[0].device)
            loss = batch_nll(idx)
            self.optimizers[name].zero_grad()
            loss.backward()
            self.optimizers[name].step()
            self.last[name] = loss.item()
        return self.last[name]

    def state_dicts(self) -> dict[str, Any]:
        """The Adam optimisers' state dicts, per agent (saved with the training state)."""
        return {k: opt.state_dict() for k, opt in self.optimizers.items()}

    def load_state_dicts(self, states: dict[str, Any]) -> None:
        for k, opt in self.optimizers.items():
            opt.load_state_dict(states[k])

    def get_state(self) -> dict[str, Any]:
        """The minibatch and noise generator, for a checkpoint."""
        return {"generator": self.generator.get_state()}

    def set_state(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])
