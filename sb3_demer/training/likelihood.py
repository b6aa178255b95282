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
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from sb3_demer.data import DataSpec, TrajectoryDataset


def actor_parameters(policy: nn.Module) -> list[nn.Parameter]:
    """The actor's parameters, by the rule sb3-contrib's TRPO uses: names without "value"."""
    return [p for n, p in policy.named_parameters() if "value" not in n]


def normalised_steps(spec: DataSpec, data: TrajectoryDataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The valid logged steps of ``data`` in the agents' normalised units: ``(obs, act_a, act_b)``, each ``(n, dim)``."""
    obs, act_a, act_b = data.flat()
    return spec.obs_norm.normalize(obs), spec.act_a_norm.normalize(act_a), spec.act_b_norm.normalize(act_b)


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
    _, log_prob, _ = policy.evaluate_actions(x, y)
    return -log_prob.mean()


def fit_actors(policies: dict[str, tuple[str, ActorCriticPolicy]], samples: tuple[np.ndarray, ...], hidden_dim: int,
               n_epochs: int, batch_size: int, learning_rate: float, generator: th.Generator,
               device: th.device, n_samples: int = 16) -> dict[str, float]:
    """``n_epochs`` of minibatch Adam on :func:`marginal_nll` for each ``{name: (role, policy)}`` (the warm start);
    the last loss per name."""
    data = tuple(th.as_tensor(x, device=device) for x in samples)
    n = data[0].shape[0]
    out = {}
    for name, (role, policy) in policies.items():
        opt = th.optim.Adam(actor_parameters(policy), lr=learning_rate)
        last = float("nan")
        for _ in range(n_epochs):
            perm = th.randperm(n, generator=generator).to(device)
            for i in range(0, n, batch_size):
                loss = marginal_nll(policy, role, *(x[perm[i : i + batch_size]] for x in data), hidden_dim,
                                    n_samples, generator)
                opt.zero_grad()
                loss.backward()
                opt.step()
                last = loss.item()
        out[name] = last
    return out


def marginal_nll(policy: ActorCriticPolicy, role: str, obs: th.Tensor, act_a: th.Tensor, act_b: th.Tensor,
                 hidden_dim: int, n_samples: int, generator: th.Generator | None = None) -> th.Tensor:
    """Mean negative log-likelihood of logged (normalised) actions, ``pi_hb``'s hidden action marginalised.

    :param role: ``"a"`` (``pi_a``, exact) or ``"hb"`` (``pi_hb``; exact without a confounder, otherwise the
        log-mean-exp over ``n_samples`` draws of ``eps`` per row, one batched forward pass of ``n_samples * n`` rows)
    """
    if role == "a" or hidden_dim == 0:
        return nll(policy, role, obs, act_a, act_b, hidden_dim, generator)
    m, s = obs.shape[0], n_samples
    eps = th.randn(s, m, hidden_dim, generator=generator).to(obs.device)
    x = th.cat([th.cat([obs, act_a], dim=1).expand(s, m, -1), eps], dim=2).reshape(s * m, -1)
    log_prob = policy.get_distribution(x).log_prob(act_b.repeat(s, 1)).reshape(s, m)
    return -(th.logsumexp(log_prob, dim=0) - math.log(s)).mean()


@th.no_grad()
def validation_nll(policy: ActorCriticPolicy, samples: tuple[th.Tensor, ...], hidden_dim: int, n_samples: int,
                   seed: int = 0, chunk: int = 4096) -> float:
    """``pi_hb``'s mean marginal negative log-likelihood on held-out samples, with a fixed noise seed."""
    gen = th.Generator().manual_seed(seed)
    n = samples[0].shape[0]
    total = 0.0
    for i in range(0, n, chunk):
        part = tuple(x[i : i + chunk] for x in samples)
        total += float(marginal_nll(policy, "hb", *part, hidden_dim, n_samples, gen)) * part[0].shape[0]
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
    """

    def __init__(self, policies: dict[str, tuple[str, ActorCriticPolicy]], samples: tuple[np.ndarray, ...],
                 hidden_dim: int, learning_rate: float, steps: int, batch_size: int, n_samples: int,
                 seed: int | None, device: th.device) -> None:
        self.policies, self.hidden_dim = policies, hidden_dim
        self.steps, self.batch_size, self.n_samples = steps, batch_size, n_samples
        self.samples = tuple(th.as_tensor(x, device=device) for x in samples)
        self.optimizers = {name: th.optim.Adam(actor_parameters(policy), lr=learning_rate)
                           for name, (_, policy) in policies.items()}
        self.generator = th.Generator().manual_seed(0 if seed is None else seed)
        self.last: dict[str, float] = {}

    def step(self, name: str) -> float:
        """``steps`` Adam steps on agent ``name``'s negative log-likelihood; returns the last minibatch's value."""
        role, policy = self.policies[name]
        n = self.samples[0].shape[0]
        for _ in range(self.steps):
            idx = th.randint(0, n, (min(self.batch_size, n),), generator=self.generator).to(self.samples[0].device)
            loss = marginal_nll(policy, role, *(x[idx] for x in self.samples), self.hidden_dim, self.n_samples,
                                self.generator)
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
