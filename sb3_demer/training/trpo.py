"""sb3-contrib's TRPO with its actor gradients taken in one backward pass.

``sb3_contrib.TRPO._compute_actor_grad`` differentiates the KL divergence and the surrogate objective with one
``torch.autograd.grad`` call *per parameter tensor*, each with ``create_graph=True`` for the KL.  Each call walks back
through the whole actor; the KL's gradient is then a concatenation of as many separate derivative graphs, and every
one of the conjugate-gradient steps' Hessian-vector products backpropagates through all of them.  For an actor of
``P`` parameter tensors that is about ``P`` times the work of differentiating once for all parameters (``P = 8`` for a
two-layer MLP with its log-std; 13 for DEMER's ``pi_b o pi_h``).

:class:`TRPO` overrides that one method: the same parameters (every one whose name holds no ``"value"`` and that the
KL depends on), the same gradients, from one call for the KL and one for the objective.  Everything else is
sb3-contrib's.  ``"TRPO"`` in :func:`~sb3_demer.config.resolve_algo` is this class (``benchmarks/README.md``: what it
saves per iteration).
"""

from __future__ import annotations

import torch as th
from sb3_contrib import TRPO as ContribTRPO
from torch import nn


class TRPO(ContribTRPO):
    """:class:`sb3_contrib.TRPO` whose actor gradients take one backward pass for all parameters (module doc)."""

    def _compute_actor_grad(self, kl_div: th.Tensor, policy_objective: th.Tensor
                            ) -> tuple[list[nn.Parameter], th.Tensor, th.Tensor, list[tuple[int, ...]]]:
        candidates = [p for name, p in self.policy.named_parameters() if "value" not in name]
        kl_grads = th.autograd.grad(kl_div, candidates, create_graph=True, retain_graph=True, allow_unused=True)
        actor_params = [p for p, g in zip(candidates, kl_grads, strict=True) if g is not None]
        grad_kl = [g for g in kl_grads if g is not None]
        objective_grads = th.autograd.grad(policy_objective, actor_params, retain_graph=True)
        return (actor_params, th.cat([g.reshape(-1) for g in objective_grads]),
                th.cat([g.reshape(-1) for g in grad_kl]), [g.shape for g in grad_kl])


__all__ = ["TRPO"]
