"""The compatible discriminator (paper §3.2) and the callback that trains it and hands out rewards.

One network ``D(o_A, a_A, a_B)`` serves two classification tasks:

* ``hb`` -- real vs generated ``(o_A, a_A, a_B)``: reward of the joint policy ``r^HB = -log(1 - D(o_A, a_A, a_B))``;
* ``a``  -- real vs generated ``(o_A, a_A, 0)`` (``a_B`` zero-padded, eq. 15): reward of the platform policy
  ``r^A = -log(1 - D(o_A, a_A, 0))``.

Real samples are labelled 1.  Inputs are normalised, so a padded ``a_B = 0`` would equal a real response at
the data mean; a task flag input (1 for ``hb``, 0 for ``a``) keeps the two tasks apart.

With ``D = sigmoid(l)`` for the logit ``l``, ``-log(1 - D) = -log(sigmoid(-l)) = softplus(l)``, which is
computed in that stable form.  The logit is clamped to ``[-max_logit, max_logit]`` first, so a saturated
discriminator gives a reward in ``[softplus(-max_logit), softplus(max_logit)] ~ [0, max_logit]``: never inf/NaN.

``reward_form="logit"`` hands out ``log D - log(1 - D) = l`` instead (the AIRL-style reward).  Where ``D``
confidently rejects a generated sample (``l << 0``) the paper's reward is flat, ``softplus'(l) = sigmoid(l) ~ 0``,
so a policy stuck there gets almost no signal to move back towards the data; the logit's slope does not vanish.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_demer.config import ACTIVATIONS, REWARD_FORMS, DiscriminatorConfig, check_reward_form

TASKS = ("hb", "a")
__all__ = ["REWARD_FORMS", "TASKS", "CompatibleDiscriminator", "DiscriminatorCallback", "check_reward_form",
           "reward_from_logits"]


class CompatibleDiscriminator(nn.Module):
    """``D(o_A, a_A, a_B)`` -> logit of "real", one network for both tasks.

    :param obs_dim: dimension of ``o_A``
    :param act_a_dim: dimension of ``a_A``
    :param act_b_dim: dimension of ``a_B``
    :param net_arch: hidden layers (paper: the policies' structure, 2 x 64)
    :param activation_fn: activation (paper: tanh)
    :param absorbing: one more input, the absorbing-state flag (see ``DiscriminatorConfig.absorbing``)
    """

    def __init__(self, obs_dim: int, act_a_dim: int, act_b_dim: int, net_arch: list[int] | None = None,
                 activation_fn: type[nn.Module] = nn.Tanh, absorbing: bool = False) -> None:
        super().__init__()
        self.dims, self.absorbing = (obs_dim, act_a_dim, act_b_dim), bool(absorbing)
        net_arch = [64, 64] if net_arch is None else list(net_arch)
        width = obs_dim + act_a_dim + act_b_dim + 1 + int(self.absorbing)
        self.net = nn.Sequential(*create_mlp(width, 1, net_arch, activation_fn))

    @classmethod
    def build(cls, spec: Any, world_config: Any, disc_config: DiscriminatorConfig) -> CompatibleDiscriminator:
        """The discriminator of a world with ``spec`` (its widths), ``world_config`` (the layers and activation it
        falls back on) and ``disc_config``: what the trainer builds, and what a saved file's weights load into."""
        return cls(spec.obs_dim, spec.act_a_width, spec.act_b_width,
                   net_arch=list(disc_config.net_arch or world_config.net_arch),
                   activation_fn=getattr(th.nn, ACTIVATIONS[world_config.activation_fn]),
                   absorbing=disc_config.absorbing)

    def forward(self, obs: th.Tensor, act_a: th.Tensor, act_b: th.Tensor | None,
                absorbing: th.Tensor | None = None) -> th.Tensor:
        """Logits ``(n,)``; ``act_b=None`` is the zero-padded ``a`` task.

        :param obs: ``(n, obs_dim)``; :param act_a: ``(n, act_a_dim)``; :param act_b: ``(n, act_b_dim)`` or None
        :param absorbing: with an absorbing input, each row's flag ``(n,)`` (1: an absorbing step, whose other
            inputs are zero; ``None``: none is)
        """
        n = obs.shape[0]
        assert obs.shape[1] == self.dims[0] and act_a.shape == (n, self.dims[1]), (obs.shape, act_a.shape)
        if act_b is None:
            act_b, flag = obs.new_zeros(n, self.dims[2]), obs.new_zeros(n, 1)
        else:
            assert act_b.shape == (n, self.dims[2]), act_b.shape
            flag = obs.new_ones(n, 1)
        parts = [obs, act_a, act_b, flag]
        if self.absorbing:
            parts.append(obs.new_zeros(n, 1) if absorbing is None else absorbing.reshape(n, 1).to(obs.dtype))
        elif absorbing is not None:
            raise ValueError("absorbing: this discriminator has no absorbing input (absorbing=False)")
        logits = self.net(th.cat(parts, dim=1)).squeeze(1)
        assert logits.shape == (n,)
        return logits


def reward_from_logits(logits: th.Tensor, max_logit: float = 20.0, form: str = "softplus") -> th.Tensor:
    """The reward of discriminator logits, the logit clamped to ``[-max_logit, max_logit]`` first (bounded reward).

    :param form: ``"softplus"``: ``-log(1 - D) = softplus(logit)`` (paper eqs. 16-17); ``"logit"``:
        ``log D - log(1 - D) = logit``
    """
    check_reward_form(form)
    clamped = th.clamp(logits, -max_logit, max_logit)
    return F.softplus(clamped) if form == "softplus" else clamped


class DiscriminatorCallback:
    """The reward callback shared by both agents' simulators, and the discriminator step of Algorithm 1.

    Each simulator calls :meth:`reward` for all its trajectories at every step (``r^HB`` with ``act_b``, ``r^A``
    without).  Every ``K`` generator steps the trainer calls :meth:`train` with the generated samples each simulator
    recorded; ``D`` then takes ``n_updates`` gradient steps on each task in turn (eqs. 14-15), on minibatches of
    ``batch_size`` generated samples against as many real ones.

    :meth:`train` returns the means the trainer logs under ``disc/``: ``loss_<task>``, ``acc_real_<task>`` (real
    classified real), ``acc_gen_<task>`` (generated classified generated), ``mean_reward_<task>``.

    :param discriminator: the network
    :param real: normalised real samples ``(obs, act_a, act_b)``, each ``(n_real, dim)``, and with an absorbing
        discriminator a fourth array, each row's absorbing flag ``(n_real,)`` (see
        :func:`~wrappers.common.with_absorbing_rows`)
    :param tasks: tasks that have a learning agent (``("hb", "a")``; GAIL only ``("hb",)``)
    :param config: updates, batch size, learning rate, reward bound and form
    :param seed: seed of the minibatch sampling
    :param device: torch device of ``D``
    """

    def __init__(
        self,
        discriminator: CompatibleDiscriminator,
        real: tuple[np.ndarray, np.ndarray, np.ndarray],
        tasks: tuple[str, ...] = TASKS,
        config: DiscriminatorConfig | None = None,
        seed: int | None = None,
        device: th.device | str = "cpu",
    ) -> None:
        unknown = set(tasks) - set(TASKS)
        if unknown:
            raise ValueError(f"tasks: expected a subset of {TASKS}, found {sorted(unknown)}")
        self.config = config or DiscriminatorConfig()
        self.device = th.device(device)
        self.discriminator = discriminator.to(self.device)
        self.optimizer = th.optim.Adam(self.discriminator.parameters(), lr=self.config.learning_rate)
        self.real = self._with_flags(real)
        self.tasks = tuple(tasks)
        self.rng = np.random.default_rng(seed)
        self.n_disc_updates = 0

    def _with_flags(self, samples: tuple[np.ndarray, ...]) -> tuple[th.Tensor, ...]:
        """Samples as tensors ``(obs, act_a, act_b, absorbing flag)`` (the flag 0 where not given)."""
        out = [th.as_tensor(x, dtype=th.float32, device=self.device) for x in samples[:3]]
        flags = samples[3] if len(samples) > 3 else np.zeros(out[0].shape[0], np.float32)
        return (*out, th.as_tensor(flags, dtype=th.float32, device=self.device))

    @th.no_grad()
    def absorbing_reward(self, task: str) -> float:
        """The reward of one absorbing step of ``task`` (``"hb"`` or ``"a"``), for an absorbing discriminator."""
        if not self.discriminator.absorbing:
            raise ValueError("absorbing: this discriminator has no absorbing input (absorbing=False)")
        o, a, b = (th.zeros(1, d, device=self.device) for d in self.discriminator.dims)
        logit = self.discriminator(o, a, b if task == "hb" else None, th.ones(1, device=self.device))
        return float(reward_from_logits(logit, self.config.max_logit, self.config.reward_form)[0])

    # ------------------------------------------------------------------ rewards (called inside the simulators)
    @th.no_grad()
    def reward(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray | None) -> np.ndarray:
        """Reward ``(n,)`` for normalised samples; ``act_b=None`` gives ``r^A``, otherwise ``r^HB``."""
        to_t = lambda x: th.as_tensor(x, device=self.device)  # noqa: E731
        logits = self.discriminator(to_t(obs), to_t(act_a), None if act_b is None else to_t(act_b))
        return reward_from_logits(logits, self.config.max_logit, self.config.reward_form).cpu().numpy()

    # ------------------------------------------------------------------ training
    def _task_loss(self, task: str, gen: tuple[th.Tensor, th.Tensor, th.Tensor]) -> tuple[th.Tensor, dict[str, float]]:
        n_gen, n_real = gen[0].shape[0], self.real[0].shape[0]
        gi = th.as_tensor(self.rng.integers(0, n_gen, size=min(self.config.batch_size, n_gen)), device=self.device)
        ri = th.as_tensor(self.rng.integers(0, n_real, size=gi.shape[0]), device=self.device)
        use_b = task == "hb"
        flags = self.discriminator.absorbing
        real_logits = self.discriminator(self.real[0][ri], self.real[1][ri], self.real[2][ri] if use_b else None,
                                         self.real[3][ri] if flags else None)
        gen_logits = self.discriminator(gen[0][gi], gen[1][gi], gen[2][gi] if use_b else None,
                                        gen[3][gi] if flags else None)
        # Real labelled 1, generated 0 (eqs. 14-15 with the sign of a loss to minimise).
        loss = F.binary_cross_entropy_with_logits(real_logits, th.ones_like(real_logits)) + \
            F.binary_cross_entropy_with_logits(gen_logits, th.zeros_like(gen_logits))
        reward = reward_from_logits(gen_logits.detach(), self.config.max_logit, self.config.reward_form)
        stats = {}
        if self.config.gradient_penalty > 0:
            idx = [0, 1, 2] if use_b else [0, 1]
            if flags:  # the absorbing flag is one more input, interpolated as the others
                idx.append(3)
            penalty = self.gradient_penalty([self.real[i][ri] for i in idx], [gen[i][gi] for i in idx], use_b)
            loss = loss + self.config.gradient_penalty * penalty
            stats[f"gradient_penalty_{task}"] = penalty.item()
        stats.update({
            f"loss_{task}": loss.item(),
            f"acc_real_{task}": (real_logits > 0).float().mean().item(),
            f"acc_gen_{task}": (gen_logits < 0).float().mean().item(),
            f"mean_reward_{task}": reward.mean().item(),
        })
        return loss, stats

    def gradient_penalty(self, real: list[th.Tensor], gen: list[th.Tensor], use_b: bool | None = None) -> th.Tensor:
        """``mean (||grad_x logit(x)|| - 1)^2`` over random interpolations ``x`` of real and generated samples.

        :param real: ``[obs, act_a]`` (the ``a`` task) or ``[obs, act_a, act_b]`` (``hb``), then the absorbing flag
            ``(n,)`` for an absorbing discriminator; as many rows as ``gen``
        :param use_b: the ``hb`` task (``None``: three parts without an absorbing flag)
        """
        alpha = th.as_tensor(self.rng.random((real[0].shape[0], 1)), dtype=th.float32, device=self.device)
        mix = lambda r, g: alpha * r + (1 - alpha) * g if r.ndim == 2 else alpha[:, 0] * r + (1 - alpha[:, 0]) * g  # noqa: E731
        mixed = [mix(r, g).requires_grad_(True) for r, g in zip(real, gen, strict=True)]
        use_b = len(mixed) == 3 if use_b is None else use_b
        flag = mixed[-1] if self.discriminator.absorbing else None
        logits = self.discriminator(mixed[0], mixed[1], mixed[2] if use_b else None, flag)
        grads = th.autograd.grad(logits.sum(), mixed, create_graph=True)
        return ((th.cat([g.reshape(g.shape[0], -1) for g in grads], dim=1).norm(dim=1) - 1) ** 2).mean()

    def train(self, samples: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> dict[str, float]:
        """One discriminator step on generated samples: ``n_updates`` gradient steps per task, the tasks in turn.

        :param samples: per task, the normalised generated ``(obs, act_a, act_b)`` a simulator recorded (and the
            absorbing flag per row, :meth:`~wrappers.simulated.SimulatedVecEnv.generated_samples`)
        :return: the mean loss, accuracies and reward per task
        """
        missing = [t for t in self.tasks if t not in samples]
        if missing:
            raise ValueError(f"samples: expected generated samples for the tasks {list(self.tasks)}, missing {missing}")
        gen = {t: self._with_flags(samples[t]) for t in self.tasks}
        stats: dict[str, list[float]] = {}
        for _ in range(self.config.n_updates):
            for task in self.tasks:
                loss, task_stats = self._task_loss(task, gen[task])  # type: ignore[arg-type]
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                for k, v in task_stats.items():
                    stats.setdefault(k, []).append(v)
        self.n_disc_updates += 1
        means = {k: float(np.mean(v)) for k, v in stats.items()}
        if not all(np.isfinite(v) for v in means.values()):
            raise FloatingPointError(f"discriminator: non-finite loss after update {self.n_disc_updates}: {means}")
        return means

    # ------------------------------------------------------------------ saved and checkpoint state
    def state_dicts(self) -> dict[str, Any]:
        """The network's and the optimiser's state dicts (saved as ``disc_<name>.pt``)."""
        return {"discriminator": self.discriminator.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dicts(self, states: dict[str, Any]) -> None:
        self.discriminator.load_state_dict(states["discriminator"])
        self.optimizer.load_state_dict(states["optimizer"])

    def get_state(self) -> dict[str, Any]:
        """Counters and the minibatch generator, for a checkpoint (JSON values)."""
        return {"rng": self.rng.bit_generator.state, "n_disc_updates": self.n_disc_updates}

    def set_state(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.n_disc_updates = int(state["n_disc_updates"])
