"""The confounder embedded policy ``pi_hb = pi_b o pi_h`` (paper §3.1) as an SB3 ``ActorCriticPolicy``.

The joint agent observes ``x = <o_A, a_A>`` and acts ``a_B``.  Inside its actor the hidden confounder
``pi_h`` produces ``a_H`` and the response policy ``pi_b`` consumes ``<o_A, a_A, a_H>``:

.. math::

    a_H = \\mu_h(x) + \\sigma_h \\odot \\varepsilon, \\qquad \\varepsilon \\sim N(0, I), \\qquad
    a_B \\sim N(\\mu_b(x, a_H), \\operatorname{diag}\\sigma_b^2).

Why exogenous noise: with a stochastic ``a_H`` the marginal ``pi_hb(a_B | x)`` is a continuous mixture of
Gaussians whose log-probability, entropy and KL have no closed form, and TRPO's trust region needs them
exactly.  The simulator therefore draws ``eps`` itself and hands it to the agent as part of its
observation ``<o_A, a_A, eps>`` (``eps`` is drawn from a fixed distribution independent of every policy, so
it is an exogenous part of the state).  Given that observation the policy is an ordinary diagonal Gaussian:
SB3's ``log_prob``, ``entropy`` and TRPO's KL are exact, and the gradient still reaches ``pi_h`` through
``mu_b(x, a_H(x, eps))``.  ``tests/test_policies.py`` checks this against a hand computation and Monte Carlo.

With ``hidden_dim = 0`` there is no confounder and no noise input: the joint policy is ``pi_b(o_A, a_A)``,
which is MAIL's response agent.

**Hidden memory** (``memory_dim = hidden_dim + 1``, beyond the paper): ``pi_h`` also observes its own previous
hidden action, ``a_H = mu_h(o_A, a_A, m) + sigma_h(o_A, a_A, m) * eps`` with the memory ``m = <a_H of the step
before, 1>`` (``m = 0`` at an episode's first step, so the flag tells the first step from the others), and the
observation is ``<o_A, a_A, m, eps>``.  Its spread depends on the state too: a persistent process has small daily
innovations around a wide first-day spread.  The simulator keeps ``m`` per trajectory (an exogenous part of the
state, as ``eps`` is), so log-probabilities, entropy and KL stay exact given the observation; ``pi_b`` still sees
``<o_A, a_A, a_H>``.  The rebuilt world then carries a latent state through time.  With an **episode latent**
(``episode_latent = k``) the first ``k`` dimensions of ``a_H`` are drawn at an episode's first step only and copied
from the memory afterwards: a hidden state that persists for the whole episode by construction.  With **hidden
types** (``hidden_types = K``) the hidden state is one of ``K`` types, ``a_H`` the type's one-hot code, drawn from
``pi_h``'s categorical distribution given the observation and the previous type (:class:`HiddenTypes`; the exogenous
``eps`` picks it by the inverse CDF), or kept from the first step with an episode latent: the episodes' likelihood is
then a sum over the types' paths, exact (the forward algorithm).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_demer.options import load_callable

#: bounds of a state-dependent ``log sigma_h`` (hidden memory), around its learned offset
LOG_STD_RANGE = (-5.0, 2.0)


class HiddenConfounder(nn.Module):
    """``pi_h``: a Gaussian hidden policy ``a_H = mu_h(o_A, a_A) + exp(log_std) * eps``.

    :param input_dim: ``obs_dim + act_a_dim`` (``+ memory_dim`` with a hidden memory)
    :param hidden_dim: dimension of ``a_H``
    :param net_arch: hidden layers of ``mu_h``
    :param activation_fn: activation of the hidden layers
    :param log_std_init: initial ``log sigma_h``
    :param state_dependent_std: ``log sigma_h = log_std + g(input)``, ``g`` a second head of the mean network
        (clamped to :data:`LOG_STD_RANGE`); otherwise one learned ``log sigma_h`` per dimension
    """

    def __init__(self, input_dim: int, hidden_dim: int, net_arch: list[int], activation_fn: type[nn.Module],
                 log_std_init: float = 0.0, state_dependent_std: bool = False) -> None:
        super().__init__()
        self.hidden_dim, self.state_dependent_std = hidden_dim, state_dependent_std
        out = 2 * hidden_dim if state_dependent_std else hidden_dim
        self.mean_net = nn.Sequential(*create_mlp(input_dim, out, list(net_arch), activation_fn))
        self.log_std = nn.Parameter(th.full((hidden_dim,), float(log_std_init)))

    def forward(self, obs_act: th.Tensor, eps: th.Tensor) -> th.Tensor:
        """:param obs_act: ``(n, input_dim)`` (``<o_A, a_A>`` or ``<o_A, a_A, m>``); :param eps: ``(n, hidden_dim)``,
        or ``(S, n, hidden_dim)`` for ``S`` draws per row (the mean network then runs once per row) -> ``a_H`` of
        ``eps``'s shape"""
        mean, log_std = self.gaussian(obs_act)
        return mean + log_std.exp() * eps

    def gaussian(self, obs_act: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``(mean, log sigma_h)`` of ``a_H`` at rows ``obs_act`` ``(n, input_dim)``, each ``(n, hidden_dim)``."""
        out = self.mean_net(obs_act)
        if not self.state_dependent_std:
            return out, self.log_std.expand_as(out)
        return out[:, : self.hidden_dim], (self.log_std + out[:, self.hidden_dim :]).clamp(*LOG_STD_RANGE)


class HiddenTypes(nn.Module):
    """``pi_h`` of a world whose hidden state is one of ``K`` types: ``a_H`` is the one-hot code of a type drawn from
    ``softmax(logits(o_A, m))``, given the previous type in the memory ``m`` (``WorldConfig.hidden_types``).

    The draw is a function of the exogenous noise, as :class:`HiddenConfounder`'s is: the type is the inverse CDF
    of the categorical distribution at ``Phi(eps_1)`` (the standard normal CDF of ``eps``'s first coordinate), so a
    simulator that draws ``eps ~ N(0, I)`` draws the type with its probability; ``eps = 0`` (SB3's deterministic
    action) gives the most probable type.  It is not differentiable in the logits: the likelihood sums over the
    types instead (:func:`~sb3_demer.training.likelihood.filtered_log_likelihood`).

    :param input_dim: ``pi_h``'s input width (``<o_A, m>``)
    :param n_types: ``K``, also ``a_H``'s dimension
    :param net_arch: hidden layers of the logits network
    :param activation_fn: activation of the hidden layers
    """

    def __init__(self, input_dim: int, n_types: int, net_arch: list[int], activation_fn: type[nn.Module]) -> None:
        super().__init__()
        if n_types < 2:
            raise ValueError(f"hidden_types: expected at least 2 types, found {n_types}")
        self.hidden_dim = self.n_types = n_types
        self.logits_net = nn.Sequential(*create_mlp(input_dim, n_types, list(net_arch), activation_fn))

    def log_probs(self, context: th.Tensor) -> th.Tensor:
        """``log p(type | context)`` ``(n, K)``."""
        return th.log_softmax(self.logits_net(context), dim=-1)

    def forward(self, context: th.Tensor, eps: th.Tensor) -> th.Tensor:
        """:param context: ``(n, input_dim)``; :param eps: ``(n, K)`` or ``(S, n, K)`` -> one-hot ``a_H`` of
        ``eps``'s shape"""
        probs = self.log_probs(context).exp().expand(*eps.shape)
        u = 0.5 * (1.0 + th.erf(eps[..., :1] / math.sqrt(2.0)))
        drawn = (probs.cumsum(-1) < u).sum(-1).clamp(max=self.n_types - 1)
        index = th.where((eps == 0).all(-1), probs.argmax(-1), drawn)
        return nn.functional.one_hot(index, self.n_types).to(eps.dtype)


class VaryingCoefficients(nn.Module):
    """``pi_b``'s body for a response linear in the platform's action: from rows ``<o_A, a_A, a_H>`` it returns
    ``<phi, phi (x) f(a_A)>``, ``phi = body(<o_A, a_H>)``, so SB3's linear action head makes the logits (or the
    Gaussian mean) ``c(o_A, a_H) + W(o_A, a_H) f(a_A)``: a varying-coefficient model.  With ``f`` the identity
    (``WorldConfig.action_effect="linear"``) it cannot express an effect of a *kind* of action (a focused slate,
    whatever its topic) apart from its coordinates: every effect of ``a_A`` is a coefficient on one of them, for the
    state and the hidden state.  With ``knots`` (``action_effect="additive"``) ``f`` expands each column ``x`` into
    ``<x, relu(x - k_1), ..., relu(x - k_m)>``: the effect is a sum of one piecewise-linear function per column (an
    additive model), each bending at the knots and linear beyond the outer ones.  With ``features``
    (``action_effect="factored"``) ``f`` appends ``g(a_A)``, a network of the last ``features_in`` columns (the
    platform's action) alone, shared by every state and hidden state: the response is then a state-dependent linear
    function of learned features of the action (a factorised model, as a two-tower recommender's score is a user
    vector times an item vector), so it can express an interaction of the columns (a slate's share of a topic
    depends on every score) that an additive model cannot, while what varies with the hidden state stays a weight.
    With ``action_map`` (``action_effect="mapped"``) the last ``features_in`` columns are replaced by a known
    function of them in raw units, ``map(a_A)`` (for example the slate's shares, which the platform's own ranking
    computes from its scores): the response is linear in what the user was shown.

    :param obs_dim: width of ``o_A``, the rows' first columns
    :param act_dim: width of ``a_A``, the columns after them
    :param body: the network of ``<o_A, a_H>`` (``nn.Identity()`` for none), of output width ``body_dim``: the
        output's is ``(1 + basis_dim) body_dim``
    :param knots: where each column's function bends, in the columns' (normalised) units; empty: linear
    :param features: the width of ``g(a_A)``; 0: none
    :param features_in: the width of ``g``'s input, the last columns of ``a_A`` (all of them: 0 or ``act_dim``)
    :param features_arch: ``g``'s hidden layers
    :param activation_fn: ``g``'s activation
    :param action_map: a known function of the last ``features_in`` columns in raw units, ``(n, features_in)`` torch
        tensor -> ``(n, m)``, that replaces them; ``None``: none
    :param act_mean: with ``action_map``, those columns' normalising mean (raw = normalised * std + mean)
    :param act_std: with ``action_map``, their normalising spread
    :param centred: ``(hidden_dim, body_dim)``: ``phi = body(o_A) + (1 + s(o_A)) * (g(a_H) - c)``, the body reads
        ``o_A`` alone, ``g`` is a network of ``a_H`` alone and ``s`` one of ``o_A`` (both of ``features_arch``'s
        layers and ``body_dim`` outputs in ``(-1, 1)``, as the body's are, so the part is bounded as the body is;
        ``WorldConfig.hidden_effect="centred"``).  ``c`` is the mean of the rows'
        ``g(a_H)`` where a gradient is taken in training mode (the batch's hidden states: at one state their hidden
        parts sum to zero, so what the hidden part learns cannot act on every user alike), and otherwise the buffer
        ``hidden_centre``, a running mean of those batches saved with the weights; ``(0, 0)``: ``phi = body(<o_A,
        a_H>)``
    """

    def __init__(self, obs_dim: int, act_dim: int, body: nn.Module, knots: Sequence[float] = (), features: int = 0,
                 features_in: int = 0, features_arch: Sequence[int] = (64, 64),
                 activation_fn: type[nn.Module] = nn.Tanh, action_map: Any = None, act_mean: Sequence[float] = (),
                 act_std: Sequence[float] = (), centred: tuple[int, int] = (0, 0)) -> None:
        super().__init__()
        hidden_dim, body_dim = (int(v) for v in centred)
        if (hidden_dim > 0) != (body_dim > 0) or min(hidden_dim, body_dim) < 0:
            raise ValueError(f"centred: expected (hidden_dim, body_dim) both > 0, or (0, 0), found {centred}")
        #: ``g``, the centred hidden part's features of ``a_H`` (``None``: the body reads ``a_H``)
        self.hidden_net = nn.Sequential(*create_mlp(hidden_dim, body_dim, list(features_arch), activation_fn,
                                                    squash_output=True)) if hidden_dim else None
        #: ``s``, how the hidden part's features scale with ``o_A`` (``None``: no centred part)
        self.hidden_scale = nn.Sequential(*create_mlp(obs_dim, body_dim, list(features_arch), activation_fn,
                                                      squash_output=True)) if hidden_dim else None
        #: the centre of ``g(a_H)`` outside training: a running mean of the training batches' features
        self.register_buffer("hidden_centre", th.zeros(body_dim) if hidden_dim else None)
        if act_dim < 1:
            raise ValueError(f"act_dim: expected a platform action of width >= 1, found {act_dim}")
        features_in = features_in or act_dim
        if features < 0 or not 0 < features_in <= act_dim:
            raise ValueError(f"features, features_in: expected >= 0 learned features of 1 .. {act_dim} columns, "
                             f"found {features} of {features_in}")
        knots = [float(k) for k in knots]
        if sorted(set(knots)) != knots:
            raise ValueError(f"knots: expected distinct values in increasing order, found {knots}")
        self.obs_dim, self.act_dim, self.body = obs_dim, act_dim, body
        self.register_buffer("knots", th.tensor(knots, dtype=th.float32), persistent=False)  # from the arguments
        self.features, self.features_in = int(features), int(features_in)
        #: ``g``, the learned features of the action (``None``: none)
        self.action_net = nn.Sequential(*create_mlp(features_in, features, list(features_arch), activation_fn)) \
            if features else None
        self.action_map, self.mapped_dim = action_map, 0
        if action_map is not None:
            if len(act_mean) != features_in or len(act_std) != features_in:
                raise ValueError(f"act_mean, act_std: a known action map reads {features_in} raw columns: expected "
                                 f"{features_in} values each, found {len(act_mean)} and {len(act_std)}")
            self.register_buffer("act_mean", th.tensor(list(act_mean), dtype=th.float32), persistent=False)
            self.register_buffer("act_std", th.tensor(list(act_std), dtype=th.float32), persistent=False)
            out = action_map(th.zeros(2, features_in))
            if not isinstance(out, th.Tensor) or out.ndim != 2 or out.shape[0] != 2:
                raise ValueError(f"action_map: expected a function of a torch tensor (n, {features_in}) returning "
                                 f"a tensor (n, m), found {type(out).__name__} of shape "
                                 f"{tuple(getattr(out, 'shape', ()))}")
            self.mapped_dim = int(out.shape[1])

    @property
    def basis_dim(self) -> int:
        """The width of ``f(a_A)``: ``act_dim (1 + len(knots)) + features``, or with a known map the columns before
        the mapped ones and the map's width."""
        if self.action_map is not None:
            return self.act_dim - self.features_in + self.mapped_dim
        return self.act_dim * (1 + int(self.knots.numel())) + self.features

    def basis(self, act: th.Tensor) -> th.Tensor:
        """``f(a_A)`` ``(n, basis_dim)``: the columns, their hinges at each knot in turn, then ``g`` of the last
        ``features_in``; with a known map, the columns before the mapped ones and the map of those (raw units)."""
        if self.action_map is not None:
            cut = self.act_dim - self.features_in
            raw = act[:, cut:] * self.act_std + self.act_mean
            return th.cat([act[:, :cut], self.action_map(raw).to(act.dtype)], dim=1)
        parts = [act]
        if self.knots.numel():
            parts.append(th.relu(act[:, None, :] - self.knots[None, :, None]).flatten(1))
        if self.action_net is not None:
            parts.append(self.action_net(act[:, self.act_dim - self.features_in:]))
        return th.cat(parts, dim=1) if len(parts) > 1 else act

    #: the running mean's weight on each new training batch (``hidden_centre``)
    centre_momentum = 0.01

    def hidden_part(self, obs: th.Tensor, hidden: th.Tensor, update: bool = True) -> th.Tensor:
        """``(1 + s(o_A)) * (g(a_H) - c)`` ``(n, body_dim)`` (``centred``; see the class): ``c`` the rows' mean of
        ``g(a_H)`` where a gradient is taken in training mode, which also moves the running mean ``hidden_centre``
        (unless not ``update``), else that running mean."""
        features = self.hidden_net(hidden)
        if self.training and th.is_grad_enabled():
            centre = features.mean(dim=0)
            if update:
                with th.no_grad():
                    self.hidden_centre.lerp_(centre.detach(), self.centre_momentum)
        else:
            centre = self.hidden_centre
        return (1.0 + self.hidden_scale(obs)) * (features - centre)

    def forward(self, rows: th.Tensor, held: bool = False) -> th.Tensor:
        """``<phi, phi (x) f(a_A)>`` for rows ``<o_A, a_A, a_H>``; ``held`` (``centred`` only): with the hidden part
        detached, so that a gradient reaches only the action part and the head (``response_steps="pinned"``)."""
        cut = self.obs_dim + self.act_dim
        act = self.basis(rows[:, self.obs_dim : cut])
        if self.hidden_net is None:
            if held:
                raise ValueError("held: only a centred hidden part can be held apart from the body (centred=(0, 0))")
            phi = self.body(th.cat([rows[:, : self.obs_dim], rows[:, cut:]], dim=1))
        else:
            part = self.hidden_part(rows[:, : self.obs_dim], rows[:, cut:], update=not held)
            phi = self.body(rows[:, : self.obs_dim]) + (part.detach() if held else part)
        return th.cat([phi, (phi[:, :, None] * act[:, None, :]).flatten(1)], dim=1)


class ConfounderExtractor(nn.Module):
    """SB3 ``mlp_extractor`` of :class:`ConfounderPolicy`: ``forward_actor`` runs ``pi_h`` then ``pi_b``'s body.

    Critic modules are named ``value_*``: sb3-contrib's TRPO treats every parameter whose name lacks "value"
    as an actor parameter.

    :param feature_dim: ``obs_dim + act_a_dim + memory_dim + hidden_dim`` (the flattened observation)
    :param memory_dim: ``hidden_dim + 1`` with a hidden memory (the previous ``a_H`` and a flag), else 0
    :param linear_act_dim: the width of the last columns of ``<o_A, a_A>`` that ``pi_b`` is linear in
        (:class:`VaryingCoefficients`): ``a_A``'s, with ``WorldConfig.linear_obs`` observation columns before it; 0:
        none
    :param masked_obs: ``pi_h`` and ``pi_b`` read the observation through the buffer ``obs_keep`` (1 where a column
        of ``<o_A, a_A>`` is read, 0 where it is not; all ones until :meth:`read_only` sets it, and saved with the
        weights; ``WorldConfig.response_obs="exogenous"``)
    :param action_knots: with ``linear_act_dim``, the knots of :class:`VaryingCoefficients` (an additive effect of
        those columns); empty: linear in them
    :param action_features: with ``linear_act_dim``, the width of :class:`VaryingCoefficients`'s learned features of
        ``a_A`` (``WorldConfig.action_effect="factored"``), a network of ``pi_net_arch``; 0: none
    :param act_a_dim: ``a_A``'s width, the last columns of ``<o_A, a_A>``, which those features read (needed with them)
    :param action_map: with ``linear_act_dim``, ``MODULE:NAME`` of a known function of raw ``a_A`` that replaces it
        in :class:`VaryingCoefficients` (``WorldConfig.action_effect="mapped"``); empty: none
    :param act_a_stats: with ``action_map``, ``a_A``'s normalising mean and spread, ``[mean..., std...]``
    :param centred_hidden: with ``linear_act_dim``, ``pi_b``'s body reads ``o_A`` alone and ``a_H`` enters through
        a centred hidden part (:class:`VaryingCoefficients`'s ``centred``; ``WorldConfig.hidden_effect="centred"``)
    :param hidden_own: with a memory, ``pi_h`` reads its memory alone: the observation (and ``a_A``) it would read
        are zero (``WorldConfig.hidden_transition="exogenous"``)
    """

    def __init__(self, feature_dim: int, obs_act_dim: int, hidden_dim: int, hidden_net_arch: list[int],
                 pi_net_arch: list[int], vf_net_arch: list[int], activation_fn: type[nn.Module],
                 hidden_log_std_init: float, memory_dim: int = 0, hidden_obs_dim: int | None = None,
                 episode_latent: int = 0, hidden_types: int = 0, linear_act_dim: int = 0,
                 masked_obs: bool = False, action_knots: Sequence[float] = (), action_features: int = 0,
                 act_a_dim: int = 0, action_map: str = "", act_a_stats: Sequence[float] = (),
                 centred_hidden: bool = False, hidden_own: bool = False) -> None:
        super().__init__()
        if centred_hidden and not (linear_act_dim and hidden_dim):
            raise ValueError(f"centred_hidden: a centred hidden part of pi_b's coefficients needs pi_b linear in a_A "
                             f"and a hidden action: expected linear_act_dim > 0 and hidden_dim > 0, found "
                             f"{linear_act_dim} and {hidden_dim}")
        if (action_knots or action_features) and not linear_act_dim:
            raise ValueError(f"action_knots, action_features: an additive or factored effect of a_A needs pi_b linear "
                             f"in a basis of its columns: expected linear_act_dim > 0, found 0 with knots "
                             f"{list(action_knots)} and {action_features} features")
        if (action_features or action_map) and not 0 < act_a_dim <= linear_act_dim:
            raise ValueError(f"act_a_dim: learned features of a_A read its columns: expected 1 .. linear_act_dim = "
                             f"{linear_act_dim}, found {act_a_dim}")
        if not 0 <= linear_act_dim < obs_act_dim:
            raise ValueError(f"linear_act_dim: expected 0 (pi_b any function of a_A) or a_A's width (and linear_obs), "
                             f"below obs_dim + act_a_dim = {obs_act_dim}, found {linear_act_dim}")
        if episode_latent and not (memory_dim and 0 < episode_latent <= hidden_dim):
            raise ValueError(f"episode_latent: expected 0 .. hidden_dim = {hidden_dim} dimensions kept in the hidden "
                             f"memory (memory_dim = {memory_dim}), found {episode_latent}")
        if hidden_types and not (hidden_types == hidden_dim and episode_latent in (0, hidden_types) and memory_dim):
            raise ValueError(f"hidden_types: the one-hot type is all of a_H, kept whole or not, in a hidden memory: "
                             f"expected hidden_dim = {hidden_types}, episode_latent 0 or {hidden_types} and a memory, "
                             f"found {hidden_dim}, {episode_latent} and memory_dim {memory_dim}")
        #: ``K`` where the hidden state is one of ``K`` types (:class:`HiddenTypes`), else 0
        self.hidden_types = int(hidden_types)
        #: the first dimensions of ``a_H`` that ``pi_h`` draws at an episode's first step only and later steps keep
        #: (``m``'s flag is 1 after the first step)
        self.episode_latent = int(episode_latent)
        if memory_dim not in (0, hidden_dim + 1) or (memory_dim and not hidden_dim):
            raise ValueError(f"memory_dim: expected 0 or hidden_dim + 1 = {hidden_dim + 1} (hidden_dim > 0), found "
                             f"{memory_dim}")
        expected = obs_act_dim + memory_dim + hidden_dim
        if feature_dim != expected:
            raise ValueError(f"observation: expected dim obs_dim + act_a_dim + memory_dim + hidden_dim = {expected}, "
                             f"found {feature_dim}")
        if hidden_obs_dim is not None and not 0 < hidden_obs_dim <= obs_act_dim:
            raise ValueError(f"hidden_obs_dim: expected 1 .. {obs_act_dim} (the observation's width), found "
                             f"{hidden_obs_dim}")
        self.obs_act_dim, self.memory_dim = obs_act_dim, memory_dim
        self.register_buffer("obs_keep", th.ones(obs_act_dim) if masked_obs else None)
        self.hidden_dim, self.hidden_obs_dim = hidden_dim, hidden_obs_dim
        if hidden_own and not memory_dim:
            raise ValueError("hidden_own: pi_h reading its memory alone needs a memory, found memory_dim=0")
        self.hidden_own = bool(hidden_own)
        #: end of ``pi_h``'s context in the features: ``<o_A, a_A>`` or, with a memory, ``<o_A, a_A, m>``
        self.context_dim = obs_act_dim + memory_dim
        #: ``pi_h``'s input width: the context, less ``a_A`` where ``pi_h`` acts before the platform
        in_dim = self.context_dim if hidden_obs_dim is None else hidden_obs_dim + memory_dim
        self.confounder: HiddenConfounder | HiddenTypes | None = None
        if hidden_types:
            self.confounder = HiddenTypes(in_dim, hidden_types, hidden_net_arch, activation_fn)
        elif hidden_dim > 0:
            self.confounder = HiddenConfounder(in_dim, hidden_dim, hidden_net_arch, activation_fn,
                                               hidden_log_std_init, state_dependent_std=memory_dim > 0)
        # pi_b's body reads a_A unless it is linear in it, and a_H unless a centred hidden part does
        body_in = obs_act_dim - linear_act_dim + (0 if centred_hidden else hidden_dim)
        body = nn.Sequential(*create_mlp(body_in, -1, list(pi_net_arch), activation_fn))
        body_dim = pi_net_arch[-1] if pi_net_arch else body_in
        self.policy_net: nn.Module = body if not linear_act_dim else VaryingCoefficients(
            obs_act_dim - linear_act_dim, linear_act_dim, body, action_knots, action_features, act_a_dim,
            list(pi_net_arch), activation_fn, load_callable(action_map, "action_map") if action_map else None,
            list(act_a_stats)[:act_a_dim], list(act_a_stats)[act_a_dim:],
            (hidden_dim, body_dim) if centred_hidden else (0, 0))
        basis_dim = self.policy_net.basis_dim if linear_act_dim else 0
        self.latent_dim_pi = (1 + basis_dim) * body_dim
        self.value_net = nn.Sequential(*create_mlp(feature_dim, -1, list(vf_net_arch), activation_fn))
        self.latent_dim_vf = vf_net_arch[-1] if vf_net_arch else feature_dim

    def read_only(self, columns: np.ndarray) -> None:
        """Make ``pi_h`` and ``pi_b`` read only the observation's ``columns`` (booleans ``(obs_dim,)``); ``a_A`` is
        always read.  Needs ``masked_obs=True``."""
        if self.obs_keep is None:
            raise ValueError("masked_obs: this extractor reads the whole observation (built with masked_obs=False)")
        columns = np.asarray(columns, bool)
        if columns.ndim != 1 or not 0 < columns.size < self.obs_act_dim:
            raise ValueError(f"columns: expected one boolean per observation column (fewer than obs_dim + act_a_dim "
                             f"= {self.obs_act_dim}), found shape {columns.shape}")
        keep = np.concatenate([columns, np.ones(self.obs_act_dim - columns.size, bool)]).astype(np.float32)
        self.obs_keep.copy_(th.as_tensor(keep, device=self.obs_keep.device))

    def _read(self, obs_act: th.Tensor) -> th.Tensor:
        """``<o_A, a_A>`` as ``pi_h`` and ``pi_b`` read it: the columns :meth:`read_only` left out are zero."""
        return obs_act if self.obs_keep is None else obs_act * self.obs_keep

    def hidden_context(self, features: th.Tensor) -> th.Tensor:
        """What ``pi_h`` reads of features ``<o_A, a_A, [m,] ...>``: ``<o_A, a_A, [m]>``, or ``<o_A, [m]>`` where it
        acts before the platform."""
        context = features[:, : self.context_dim]
        if self.obs_keep is not None:
            context = th.cat([self._read(context[:, : self.obs_act_dim]), context[:, self.obs_act_dim :]], dim=1)
        if self.hidden_obs_dim is not None:  # pi_h acts before the platform: it never sees a_A
            context = th.cat([context[:, : self.hidden_obs_dim], context[:, self.obs_act_dim :]], dim=1)
        if self.hidden_own:  # the hidden state evolves by itself: what pi_h would read of <o_A, a_A> is zero
            width = context.shape[1] - self.memory_dim
            context = th.cat([th.zeros_like(context[:, :width]), context[:, width:]], dim=1)
        return context

    def hidden_action(self, features: th.Tensor) -> th.Tensor:
        """``a_H`` ``(n, hidden_dim)`` for features ``<o_A, a_A, [m,] eps>`` ``(n, feature_dim)``."""
        if self.confounder is None:
            raise ValueError("hidden_dim: this policy has no hidden confounder (hidden_dim = 0)")
        hidden = self.confounder(self.hidden_context(features), features[:, self.context_dim :])
        return self.keep(hidden, features[:, self.obs_act_dim : self.context_dim])

    def keep(self, hidden: th.Tensor, memory: th.Tensor) -> th.Tensor:
        """Hidden actions ``(n, hidden_dim)`` with the first :attr:`episode_latent` dimensions taken from the memory
        ``<a_H of the step before, flag>`` wherever its flag is 1 (after an episode's first step)."""
        k = self.episode_latent
        if not k:
            return hidden
        flag = memory[:, -1:]
        return th.cat([flag * memory[:, :k] + (1.0 - flag) * hidden[:, :k], hidden[:, k:]], dim=1)

    @property
    def centred_hidden(self) -> bool:
        """Whether ``pi_b`` reads ``a_H`` through a centred hidden part (:class:`VaryingCoefficients`)."""
        return getattr(self.policy_net, "hidden_net", None) is not None

    def actor_given_hidden(self, obs_act: th.Tensor, hidden: th.Tensor, held: bool = False) -> th.Tensor:
        """``pi_b``'s latent for rows ``<o_A, a_A>`` and hidden actions ``a_H`` drawn elsewhere (a proposal);
        ``held``: with a centred hidden part detached (:meth:`VaryingCoefficients.forward`)."""
        rows = th.cat([self._read(obs_act), hidden], dim=1)
        return self.policy_net(rows, held=True) if held else self.policy_net(rows)

    def actor_and_hidden_draws(self, obs_act: th.Tensor, eps: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``pi_b``'s latent ``(S * n, latent)`` and ``a_H`` ``(S * n, hidden_dim)`` for ``S`` draws of the noise
        ``eps`` ``(S, n, hidden_dim)`` at each of ``n`` rows ``<o_A, a_A>`` (no memory): what the rows ``<o_A, a_A,
        eps_s>`` give, with ``pi_h``'s mean network run once per row instead of once per draw."""
        if self.confounder is None or self.memory_dim:
            raise ValueError("actor_and_hidden_draws: needs a hidden confounder without a memory")
        s, n = eps.shape[:2]
        obs_act = self._read(obs_act)
        context = obs_act if self.hidden_obs_dim is None else obs_act[:, : self.hidden_obs_dim]
        hidden = self.confounder(context, eps).reshape(s * n, -1)
        x = obs_act.expand(s, n, -1).reshape(s * n, -1)
        return self.policy_net(th.cat([x, hidden], dim=1)), hidden

    def actor_and_hidden(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """``pi_b``'s latent and the hidden action ``a_H`` behind it (``None`` without a confounder), one pass."""
        x = self._read(features[:, : self.obs_act_dim])
        if self.confounder is None:
            return self.policy_net(x), None
        hidden = self.hidden_action(features)
        return self.policy_net(th.cat([x, hidden], dim=1)), hidden

    def forward_actor(self, features: th.Tensor) -> th.Tensor:
        return self.actor_and_hidden(features)[0]

    def forward_critic(self, features: th.Tensor) -> th.Tensor:
        return self.value_net(features)

    def forward(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)


class ConfounderPolicy(ActorCriticPolicy):
    """Actor-critic policy whose actor is ``pi_b(o_A, a_A, pi_h(o_A, a_A))`` (DEMER's joint policy ``pi_hb``).

    Observation: ``<o_A, a_A, eps>`` of size ``obs_dim + act_a_dim + hidden_dim`` (with a hidden memory
    ``<o_A, a_A, m, eps>``, ``m = <previous a_H, 1>`` or 0 at an episode's first step); action: ``a_B``.

    :param observation_space: see above
    :param action_space: ``a_B``'s box
    :param lr_schedule: learning-rate schedule (SB3)
    :param obs_act_dim: ``obs_dim + act_a_dim``
    :param hidden_dim: dimension of ``a_H`` (0 turns the confounder off: MAIL)
    :param hidden_net_arch: hidden layers of ``pi_h``'s mean network (paper: 2 x 64)
    :param net_arch: SB3 ``net_arch`` of ``pi_b`` (``pi``) and of the critic (``vf``)
    :param activation_fn: activation of every hidden layer (paper: tanh)
    :param hidden_log_std_init: initial ``log sigma_h``
    :param memory_dim: ``hidden_dim + 1``: ``pi_h`` observes the previous hidden action (a hidden memory); 0: not
    :param hidden_obs_dim: the observation's width when ``pi_h`` acts *before* the platform (it reads ``<o_A, m>``
        and never ``a_A``: the deconfounding world, ``WorldConfig.deconfound``); ``None``: ``pi_h(o_A, a_A, m)``
    :param episode_latent: how many of ``a_H``'s first dimensions ``pi_h`` draws at an episode's first step only;
        later steps keep them from the memory (``WorldConfig.episode_latent``); 0: none
    :param hidden_types: ``K``: ``a_H`` is the one-hot code of one of ``K`` types (:class:`HiddenTypes`;
        ``hidden_dim = K``, ``episode_latent`` 0 or ``K``); 0: a Gaussian ``a_H``
    :param linear_act_dim: ``a_A``'s width (the last columns of ``<o_A, a_A>``), with ``WorldConfig.linear_obs``
        observation columns before it, where ``pi_b`` is linear in them (:class:`VaryingCoefficients`,
        ``WorldConfig.action_effect="linear"``); 0: any function of them
    :param action_knots: with ``linear_act_dim``, where each of those columns' piecewise-linear effect bends
        (normalised units, :class:`VaryingCoefficients`; ``WorldConfig.action_effect="additive"``); empty: linear
    :param action_features: with ``linear_act_dim``, the width of the learned features of ``a_A`` that ``pi_b`` is
        also linear in (:class:`VaryingCoefficients`; ``WorldConfig.action_effect="factored"``); 0: none
    :param act_a_dim: ``a_A``'s width, which those features read (needed with them)
    :param action_map: ``MODULE:NAME`` of a known function of raw ``a_A`` that replaces it in ``pi_b``
        (:class:`VaryingCoefficients`; ``WorldConfig.action_effect="mapped"``); empty: none
    :param act_a_stats: with ``action_map``, ``a_A``'s normalising mean and spread, ``[mean..., std...]``
    :param masked_obs: ``pi_h`` and ``pi_b`` read only the observation's columns set by
        ``mlp_extractor.read_only`` (``WorldConfig.response_obs="exogenous"``); False: all of them
    :param centred_hidden: with ``linear_act_dim`` and a hidden action, ``pi_b`` reads ``a_H`` through a centred
        hidden part (:class:`VaryingCoefficients`; ``WorldConfig.hidden_effect="centred"``); False: its body reads it
    :param hidden_own: with a memory, ``pi_h`` reads its memory alone, not the observation
        (``WorldConfig.hidden_transition="exogenous"``); False: both
    :param kwargs: passed to ``ActorCriticPolicy``
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Any,
        obs_act_dim: int,
        hidden_dim: int,
        hidden_net_arch: list[int] | None = None,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        hidden_log_std_init: float = 0.0,
        memory_dim: int = 0,
        hidden_obs_dim: int | None = None,
        episode_latent: int = 0,
        hidden_types: int = 0,
        linear_act_dim: int = 0,
        masked_obs: bool = False,
        action_knots: Sequence[float] = (),
        action_features: int = 0,
        act_a_dim: int = 0,
        action_map: str = "",
        act_a_stats: Sequence[float] = (),
        centred_hidden: bool = False,
        hidden_own: bool = False,
        **kwargs: Any,
    ) -> None:
        self.centred_hidden, self.hidden_own = bool(centred_hidden), bool(hidden_own)
        self.episode_latent, self.hidden_types, self.linear_act_dim = episode_latent, hidden_types, linear_act_dim
        self.action_knots = [float(k) for k in action_knots]
        self.action_features, self.act_a_dim = int(action_features), int(act_a_dim)
        self.action_map, self.act_a_stats = str(action_map), [float(v) for v in act_a_stats]
        self.masked_obs = bool(masked_obs)
        self.obs_act_dim = obs_act_dim
        self.hidden_dim = hidden_dim
        self.memory_dim = memory_dim
        self.hidden_obs_dim = hidden_obs_dim
        self.hidden_net_arch = list(hidden_net_arch) if hidden_net_arch is not None else [64, 64]
        self.hidden_log_std_init = hidden_log_std_init
        super().__init__(observation_space, action_space, lr_schedule, net_arch=net_arch, activation_fn=activation_fn,
                         **kwargs)

    def _build_mlp_extractor(self) -> None:
        arch = self.net_arch
        pi_arch, vf_arch = (arch.get("pi", []), arch.get("vf", [])) if isinstance(arch, dict) else (arch, arch)
        self.mlp_extractor = ConfounderExtractor(
            self.features_dim, self.obs_act_dim, self.hidden_dim, self.hidden_net_arch, list(pi_arch), list(vf_arch),
            self.activation_fn, self.hidden_log_std_init, self.memory_dim, self.hidden_obs_dim, self.episode_latent,
            self.hidden_types, self.linear_act_dim, self.masked_obs, self.action_knots, self.action_features,
            self.act_a_dim, self.action_map, self.act_a_stats, self.centred_hidden, self.hidden_own,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(obs_act_dim=self.obs_act_dim, hidden_dim=self.hidden_dim, hidden_net_arch=self.hidden_net_arch,
                    hidden_log_std_init=self.hidden_log_std_init, memory_dim=self.memory_dim,
                    hidden_obs_dim=self.hidden_obs_dim, episode_latent=self.episode_latent,
                    hidden_types=self.hidden_types, linear_act_dim=self.linear_act_dim, masked_obs=self.masked_obs,
                    action_knots=self.action_knots, action_features=self.action_features, act_a_dim=self.act_a_dim,
                    action_map=self.action_map, act_a_stats=self.act_a_stats, centred_hidden=self.centred_hidden,
                    hidden_own=self.hidden_own)
        return data

    @property
    def pi_h(self) -> HiddenConfounder | HiddenTypes | None:
        """The hidden confounder submodule (``None`` when ``hidden_dim == 0``)."""
        return self.mlp_extractor.confounder

    @th.no_grad()
    def hidden_action(self, obs_act: np.ndarray | th.Tensor, deterministic: bool = True,
                      generator: th.Generator | None = None, memory: np.ndarray | None = None) -> np.ndarray:
        """Hidden actions ``a_H`` ``(n, hidden_dim)`` for normalised ``<o_A, a_A>`` ``(n, obs_act_dim)``.

        :param deterministic: ``eps = 0`` (the hidden action at its mean); otherwise ``eps ~ N(0, I)``
        :param memory: with a hidden memory, the memory rows ``(n, memory_dim)`` (:meth:`memory_of`; ``None``:
            zero, an episode's first step)
        """
        x = th.as_tensor(np.asarray(obs_act, dtype=np.float32), device=self.device)
        if x.ndim != 2 or x.shape[1] != self.obs_act_dim:
            raise ValueError(f"obs_act: expected shape (n, {self.obs_act_dim}), found {tuple(x.shape)}")
        parts = [x]
        if self.memory_dim:
            m = np.zeros((x.shape[0], self.memory_dim), np.float32) if memory is None else memory
            if np.shape(m) != (x.shape[0], self.memory_dim):
                raise ValueError(f"memory: expected shape {(x.shape[0], self.memory_dim)}, found {np.shape(m)}")
            parts.append(th.as_tensor(np.asarray(m, np.float32), device=self.device))
        elif memory is not None:
            raise ValueError("memory: this policy has no hidden memory (memory_dim = 0)")
        eps = th.zeros(x.shape[0], self.hidden_dim)
        if not deterministic:
            eps = th.randn(eps.shape, generator=generator)
        return self.mlp_extractor.hidden_action(th.cat([*parts, eps.to(self.device)], dim=1)).cpu().numpy()

    @staticmethod
    def memory_of(hidden: np.ndarray | th.Tensor) -> np.ndarray | th.Tensor:
        """The memory rows ``<a_H, 1>`` ``(n, hidden_dim + 1)`` that follow hidden actions ``a_H`` ``(n, hidden_dim)``."""
        if isinstance(hidden, th.Tensor):
            return th.cat([hidden, th.ones_like(hidden[..., :1])], dim=-1)
        hidden = np.asarray(hidden, np.float32)
        return np.concatenate([hidden, np.ones_like(hidden[..., :1])], axis=-1)

    @th.no_grad()
    def next_memory(self, obs: np.ndarray) -> np.ndarray:
        """The memory rows ``(n, memory_dim)`` that follow this policy's (normalised) observations
        ``<o_A, a_A, m, eps>`` ``(n, feature_dim)``: what a simulator with a hidden memory carries to the next step."""
        x = th.as_tensor(np.asarray(obs, np.float32), device=self.device)
        return self.memory_of(self.mlp_extractor.hidden_action(x).cpu().numpy())  # type: ignore[return-value]
