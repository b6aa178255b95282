"""A mixture of diagonal Gaussians as an SB3 policy head: the model of a logged policy that sometimes aims.

A logged policy that at some steps aims its action at what it knows (a slate focused on the user's interest) and at
the others explores at random is two policies mixed step by step.  One Gaussian (SB3's
``DiagGaussianDistribution``, one spread per dimension) cannot be both: its mean falls between the aim and the
exploration, its spread covers both, and what it samples is neither, so a world whose model of the logged policy is
one Gaussian cannot replay the logs (``certificate.logged_process_check`` refutes it).  :class:`MixturePolicy` is an
``ActorCriticPolicy`` whose action distribution is a mixture of ``K`` diagonal Gaussians; the mixture's weights and
every component's mean and spread read the policy's input (in a deconfounding world ``<o_A, a_H>``), so "aim at
the hidden state with probability p, else explore" is one of its members.  Its density is exact (the components are
summed in closed form), so the likelihood trainer fits it as it fits a Gaussian (``WorldConfig.platform_components``).

It has no closed-form entropy (``entropy()`` is ``None``; SB3's PPO then uses the negative log-probability) and no
closed-form KL divergence, so it is the model of a *logged* policy, not an agent for TRPO.
"""

from __future__ import annotations

from typing import Any

import torch as th
from stable_baselines3.common.distributions import Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from sb3_demer.policies import LOG_STD_RANGE


#: the least weight of a component: a component that loses the first steps of the fit keeps a gradient, instead of
#: dying before it has found a mode (gradient ascent on a mixture's likelihood otherwise gives one component all the
#: weight, the one-Gaussian fit)
WEIGHT_FLOOR = 0.02


class GaussianMixtureDistribution(Distribution):
    """A mixture of ``n_components`` diagonal Gaussians over ``action_dim`` dimensions (SB3's ``Distribution`` API).

    Its parameters are one flat vector per row: ``n_components`` logits, then the components' means and log-spreads
    (``n_components * action_dim`` each).  The weights are the logits' softmax lifted to at least
    :data:`WEIGHT_FLOOR` each.
    """

    def __init__(self, action_dim: int, n_components: int) -> None:
        super().__init__()
        self.action_dim, self.n_components = int(action_dim), int(n_components)
        self.probs: th.Tensor | None = None
        self.means: th.Tensor | None = None
        self.stds: th.Tensor | None = None

    @property
    def n_params(self) -> int:
        """Width of the flat parameter vector."""
        return self.n_components * (1 + 2 * self.action_dim)

    def proba_distribution_net(self, latent_dim: int, mean_spread: float = 0.5) -> nn.Module:
        """The head: a linear layer from the latent to the flat parameters, with small weights (as SB3's orthogonal
        initialisation with gain 0.01).  The components start apart: their mean biases drawn from
        ``N(0, mean_spread^2)`` and their spreads from 1 down to ``e^-2`` (in the policy's normalised units), so that
        a narrow one can settle on a sharp mode (an aimed action) while a wide one covers the rest; identical
        components would get identical gradients."""
        head = nn.Linear(latent_dim, self.n_params)
        nn.init.orthogonal_(head.weight, gain=0.01)
        nn.init.zeros_(head.bias)
        with th.no_grad():
            k, d = self.n_components, self.action_dim
            head.bias[k : k + k * d].normal_(0.0, mean_spread)
            head.bias[k + k * d :].copy_(th.linspace(0.0, -2.0, k).repeat_interleave(d))
        return head

    def proba_distribution(self, params: th.Tensor) -> GaussianMixtureDistribution:
        k, d = self.n_components, self.action_dim
        self.probs = WEIGHT_FLOOR + (1.0 - k * WEIGHT_FLOOR) * th.softmax(params[:, :k], dim=1)
        self.means = params[:, k : k + k * d].reshape(-1, k, d)
        self.stds = params[:, k + k * d :].reshape(-1, k, d).clamp(*LOG_STD_RANGE).exp()
        self.distribution = MixtureSameFamily(Categorical(probs=self.probs),
                                              Independent(Normal(self.means, self.stds), 1))
        return self

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        return self.distribution.log_prob(actions)

    def labelled_log_prob(self, actions: th.Tensor, component: th.Tensor) -> th.Tensor:
        """``log w_z + log N_z(a)``, the density of the action *and* its component ``z`` (``component`` ``(n,)``,
        integers), where ``z`` is known (``LikelihoodConfig.aimed_component``); the marginal :meth:`log_prob` at
        rows where ``component`` is negative."""
        z = component.long().clamp(min=0)
        rows = th.arange(actions.shape[0], device=actions.device)
        means, stds = self.means[rows, z], self.stds[rows, z]
        joint = self.probs[rows, z].log() + Normal(means, stds).log_prob(actions).sum(dim=1)
        return th.where(component >= 0, joint, self.log_prob(actions))

    def entropy(self) -> th.Tensor | None:
        return None  # no closed form

    def sample(self) -> th.Tensor:
        return self.distribution.sample()

    def mode(self) -> th.Tensor:
        """The mean of the most probable component."""
        best = self.probs.argmax(dim=1)
        return self.means[th.arange(self.means.shape[0], device=self.means.device), best]

    def draw(self, generator: th.Generator | None = None, deterministic: bool = False) -> th.Tensor:
        """Actions ``(n, action_dim)``, reproducible with ``generator`` (a CPU generator: drawn on the CPU)."""
        if deterministic:
            return self.mode().cpu()
        probs, means, stds = self.probs.cpu(), self.means.cpu(), self.stds.cpu()
        pick = th.multinomial(probs, 1, generator=generator).squeeze(1)
        rows = th.arange(means.shape[0])
        return means[rows, pick] + stds[rows, pick] * th.randn(means[:, 0].shape, generator=generator)

    def actions_from_params(self, params: th.Tensor, deterministic: bool = False) -> th.Tensor:
        self.proba_distribution(params)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, params: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        actions = self.actions_from_params(params)
        return actions, self.log_prob(actions)


class MixturePolicy(ActorCriticPolicy):
    """SB3's ``MlpPolicy`` with a :class:`GaussianMixtureDistribution` head of ``n_components`` components.

    For a ``Box`` action space.  The extractor, critic and optimiser are SB3's; only the action head differs.

    :param n_components: the mixture's components (at least 2)
    :param kwargs: passed to ``ActorCriticPolicy``
    """

    def __init__(self, observation_space: Any, action_space: Any, lr_schedule: Any, n_components: int = 2,
                 **kwargs: Any) -> None:
        if isinstance(n_components, bool) or not isinstance(n_components, int) or n_components < 2:
            raise ValueError(f"n_components: expected an integer >= 2, found {n_components!r}")
        if kwargs.get("use_sde"):
            raise ValueError("use_sde: a mixture policy draws its own noise, found use_sde=True")
        self.n_components = n_components
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)  # SB3's Gaussian head, replaced below
        del self.log_std
        self.action_dist = GaussianMixtureDistribution(int(self.action_space.shape[0]), self.n_components)
        self.action_net = self.action_dist.proba_distribution_net(self.mlp_extractor.latent_dim_pi)
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _get_action_dist_from_latent(self, latent_pi: th.Tensor) -> GaussianMixtureDistribution:
        return self.action_dist.proba_distribution(self.action_net(latent_pi))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(n_components=self.n_components)
        return data
