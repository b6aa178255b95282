"""A learned proposal for the particle filter: the hidden action's posterior given what was logged at a step.

The filter of :func:`~sb3_demer.training.likelihood.filtered_log_likelihood` moves its particles by the world's own
``pi_h`` (a bootstrap filter): a hidden state that the logs reveal only through later responses must then be found by
chance among the particles, and the gradient that teaches ``pi_h`` to carry it is weak.  :class:`HiddenPosterior`
``q(a_H,t | o_A, a_A, a_B, m)`` sees the logged response of the step (and the memory), proposes the particles, and
the weights become ``pi_b(a_B | ...) p(a_H | o_A, m) / q(a_H | ...)`` (times ``pi_a``'s density in a deconfounding
world): the same likelihood in expectation, estimated with far less variance, and an importance-weighted bound
(IWAE, FIVO with a proposal) that is tighter for the same number of particles.

It is a training device, as the critics are for the adversarial trainer: the rebuilt world simulates with ``pi_h``
(a new platform policy's user is drawn from the prior); the trainer saves it with its own state.
"""

from __future__ import annotations

import math

import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_demer.policies import LOG_STD_RANGE


class HiddenPosterior(nn.Module):
    """``q(a_H | o_A, a_A, a_B, m)``: a diagonal Gaussian whose mean and log-spread an MLP gives.

    :param obs_act_dim: width of the normalised ``<o_A, a_A>``
    :param act_b_width: width of the normalised ``a_B`` (one-hot for a discrete response)
    :param memory_dim: width of the hidden memory ``<a_H at t-1, 1>``
    :param hidden_dim: dimension of ``a_H``
    :param net_arch: hidden layers
    :param activation_fn: activation of the hidden layers
    """

    def __init__(self, obs_act_dim: int, act_b_width: int, memory_dim: int, hidden_dim: int, net_arch: list[int],
                 activation_fn: type[nn.Module]) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.memory_dim = memory_dim
        self.net = nn.Sequential(*create_mlp(obs_act_dim + act_b_width + memory_dim, 2 * hidden_dim, list(net_arch),
                                             activation_fn))

    def forward(self, obs_act: th.Tensor, act_b: th.Tensor, memory: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``(mean, log sigma)`` of the proposal, each ``(n, hidden_dim)``, for rows of the three inputs."""
        out = self.net(th.cat([obs_act, act_b, memory], dim=1))
        return out[:, : self.hidden_dim], out[:, self.hidden_dim :].clamp(*LOG_STD_RANGE)


def gaussian_log_prob(x: th.Tensor, mean: th.Tensor, log_std: th.Tensor) -> th.Tensor:
    """``log N(x; mean, diag exp(log_std)^2)`` summed over the last dimension."""
    return (-0.5 * ((x - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
