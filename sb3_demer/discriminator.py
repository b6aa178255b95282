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
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

TASKS = ("hb", "a")
#: reward forms of :func:`reward_from_logits`
REWARD_FORMS = ("softplus", "logit")


class CompatibleDiscriminator(nn.Module):
    """``D(o_A, a_A, a_B)`` -> logit of "real", one network for both tasks.

    :param obs_dim: dimension of ``o_A``
    :param act_a_dim: dimension of ``a_A``
    :param act_b_dim: dimension of ``a_B``
    :param net_arch: hidden layers (paper: the policies' structure, 2 x 64)
    :param activation_fn: activation (paper: tanh)
    """

    def __init__(self, obs_dim: int, act_a_dim: int, act_b_dim: int, net_arch: list[int] | None = None,
                 activation_fn: type[nn.Module] = nn.Tanh) -> None:
        super().__init__()
        self.dims = (obs_dim, act_a_dim, act_b_dim)
        net_arch = [64, 64] if net_arch is None else list(net_arch)
        self.net = nn.Sequential(*create_mlp(obs_dim + act_a_dim + act_b_dim + 1, 1, net_arch, activation_fn))

    def forward(self, obs: th.Tensor, act_a: th.Tensor, act_b: th.Tensor | None) -> th.Tensor:
        """Logits ``(n,)``; ``act_b=None`` is the zero-padded ``a`` task.

        :param obs: ``(n, obs_dim)``; :param act_a: ``(n, act_a_dim)``; :param act_b: ``(n, act_b_dim)`` or None
        """
        n = obs.shape[0]
        assert obs.shape[1] == self.dims[0] and act_a.shape == (n, self.dims[1]), (obs.shape, act_a.shape)
        if act_b is None:
            act_b, flag = obs.new_zeros(n, self.dims[2]), obs.new_zeros(n, 1)
        else:
            assert act_b.shape == (n, self.dims[2]), act_b.shape
            flag = obs.new_ones(n, 1)
        logits = self.net(th.cat([obs, act_a, act_b, flag], dim=1)).squeeze(1)
        assert logits.shape == (n,)
        return logits


def check_reward_form(form: str) -> None:
    """Refuse a reward form other than :data:`REWARD_FORMS`, naming the field."""
    if form not in REWARD_FORMS:
        raise ValueError(f"reward_form: expected one of {REWARD_FORMS}, found {form!r}")


def reward_from_logits(logits: th.Tensor, max_logit: float = 20.0, form: str = "softplus") -> th.Tensor:
    """The reward of discriminator logits, the logit clamped to ``[-max_logit, max_logit]`` first (bounded reward).

    :param form: ``"softplus"``: ``-log(1 - D) = softplus(logit)`` (paper eqs. 16-17); ``"logit"``:
        ``log D - log(1 - D) = logit``
    """
    check_reward_form(form)
    clamped = th.clamp(logits, -max_logit, max_logit)
    return F.softplus(clamped) if form == "softplus" else clamped


class DiscriminatorCallback(BaseCallback):
    """SB3 callback shared by the agents: hands out discriminator rewards and retrains ``D`` every ``K`` steps.

    The agent envs record the generated ``(o_A, a_A, a_B)`` of each rollout.  At the end of every rollout the
    callback takes that env's samples (and clears its record); once every task's agent has completed ``n_generator_steps``
    (``K``) rollouts since the last update, ``D`` is trained ``n_updates`` times on each task in turn
    (eqs. 14-15), on minibatches of ``batch_size`` generated samples against as many real ones.

    Logs to ``disc/``: ``loss_<task>``, ``acc_real_<task>`` (real classified real), ``acc_gen_<task>``
    (generated classified generated), ``mean_reward_<task>``, ``n_updates``.

    :param discriminator: the network
    :param real: normalised real samples ``(obs, act_a, act_b)``, each ``(n_real, dim)``
    :param tasks: tasks that have a learning agent (``("hb", "a")``; GAIL only ``("hb",)``)
    :param n_generator_steps: ``K``, generator steps per discriminator step
    :param n_updates: gradient steps per task per discriminator step
    :param batch_size: generated (and real) samples per gradient step
    :param learning_rate: Adam learning rate
    :param max_logit: reward bound, see :func:`reward_from_logits`
    :param reward_form: ``"softplus"`` (paper: ``-log(1 - D)``) or ``"logit"`` (``log D - log(1 - D)``)
    :param seed: seed of the minibatch sampling
    :param device: torch device of ``D``
    """

    def __init__(
        self,
        discriminator: CompatibleDiscriminator,
        real: tuple[np.ndarray, np.ndarray, np.ndarray],
        tasks: tuple[str, ...] = TASKS,
        n_generator_steps: int = 3,
        n_updates: int = 20,
        batch_size: int = 512,
        learning_rate: float = 1e-3,
        max_logit: float = 20.0,
        reward_form: str = "softplus",
        seed: int | None = None,
        device: th.device | str = "cpu",
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        check_reward_form(reward_form)
        unknown = set(tasks) - set(TASKS)
        if unknown:
            raise ValueError(f"tasks: expected a subset of {TASKS}, found {sorted(unknown)}")
        for name, value in (("n_generator_steps", n_generator_steps), ("n_updates", n_updates),
                            ("batch_size", batch_size)):
            if int(value) < 1:
                raise ValueError(f"{name}: expected >= 1, found {value}")
        self.device = th.device(device)
        self.discriminator = discriminator.to(self.device)
        self.optimizer = th.optim.Adam(self.discriminator.parameters(), lr=learning_rate)
        self.real = tuple(th.as_tensor(x, dtype=th.float32, device=self.device) for x in real)
        self.tasks = tuple(tasks)
        self.n_generator_steps = int(n_generator_steps)
        self.n_updates = int(n_updates)
        self.batch_size = int(batch_size)
        self.max_logit = float(max_logit)
        self.reward_form = reward_form
        self.rng = np.random.default_rng(seed)
        self.latest: dict[str, tuple[th.Tensor, th.Tensor, th.Tensor]] = {}
        self.rollouts_since_update = dict.fromkeys(self.tasks, 0)
        self.n_disc_updates = 0
        self.disc_logger: Logger | None = None
        self.step_fn = lambda: 0

    # ------------------------------------------------------------------ rewards (called inside the envs)
    @th.no_grad()
    def reward(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray | None) -> np.ndarray:
        """Reward ``(n,)`` for normalised samples; ``act_b=None`` gives ``r^A``, otherwise ``r^HB``."""
        to_t = lambda x: th.as_tensor(x, device=self.device)  # noqa: E731
        logits = self.discriminator(to_t(obs), to_t(act_a), None if act_b is None else to_t(act_b))
        return reward_from_logits(logits, self.max_logit, self.reward_form).cpu().numpy()

    # ------------------------------------------------------------------ SB3 callback hooks
    def _init_callback(self) -> None:
        # The same callback serves several agents: SB3 re-initialises it for each, which must not reset counts.
        pass

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        env = self.locals["env"].unwrapped
        if env.role not in self.rollouts_since_update:
            return
        self.latest[env.role] = tuple(th.as_tensor(x, device=self.device) for x in env.generated_samples())
        env.clear_samples()
        self.rollouts_since_update[env.role] += 1
        if all(n >= self.n_generator_steps for n in self.rollouts_since_update.values()):
            self.train()

    # ------------------------------------------------------------------ training
    def _task_loss(self, task: str) -> tuple[th.Tensor, dict[str, float]]:
        gen = self.latest[task]
        n_gen, n_real = gen[0].shape[0], self.real[0].shape[0]
        gi = th.as_tensor(self.rng.integers(0, n_gen, size=min(self.batch_size, n_gen)), device=self.device)
        ri = th.as_tensor(self.rng.integers(0, n_real, size=gi.shape[0]), device=self.device)
        use_b = task == "hb"
        real_logits = self.discriminator(self.real[0][ri], self.real[1][ri], self.real[2][ri] if use_b else None)
        gen_logits = self.discriminator(gen[0][gi], gen[1][gi], gen[2][gi] if use_b else None)
        # Real labelled 1, generated 0 (eqs. 14-15 with the sign of a loss to minimise).
        loss = F.binary_cross_entropy_with_logits(real_logits, th.ones_like(real_logits)) + \
            F.binary_cross_entropy_with_logits(gen_logits, th.zeros_like(gen_logits))
        stats = {
            f"loss_{task}": loss.item(),
            f"acc_real_{task}": (real_logits > 0).float().mean().item(),
            f"acc_gen_{task}": (gen_logits < 0).float().mean().item(),
            f"mean_reward_{task}": reward_from_logits(gen_logits.detach(), self.max_logit, self.reward_form).mean().item(),
        }
        return loss, stats

    def train(self) -> dict[str, float]:
        """One discriminator step: ``n_updates`` gradient steps per task, the tasks in turn. Returns the stats."""
        stats: dict[str, list[float]] = {}
        for _ in range(self.n_updates):
            for task in self.tasks:
                loss, task_stats = self._task_loss(task)
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                for k, v in task_stats.items():
                    stats.setdefault(k, []).append(v)
        self.n_disc_updates += 1
        self.rollouts_since_update = dict.fromkeys(self.tasks, 0)
        means = {k: float(np.mean(v)) for k, v in stats.items()}
        if not all(np.isfinite(v) for v in means.values()):
            raise FloatingPointError(f"discriminator: non-finite loss after update {self.n_disc_updates}: {means}")
        if self.disc_logger is not None:
            for k, v in means.items():
                self.disc_logger.record(f"disc/{k}", v)
            self.disc_logger.record("disc/n_updates", self.n_disc_updates)
            self.disc_logger.dump(self.step_fn())
        return means

    def state(self) -> dict[str, Any]:
        return {"discriminator": self.discriminator.state_dict(), "optimizer": self.optimizer.state_dict()}
