"""The floor: one DEMER iteration as bare batched PyTorch, no SB3 machinery.

Same networks (2 x 64 tanh; the joint policy ``pi_b o pi_h`` with exogenous noise), the same rollouts (``N``
trajectories of ``T`` steps per agent and generator step), the same TRPO update (conjugate gradient on the
Fisher-vector product, backtracking line search, critic minibatch epochs) and the same discriminator steps.
"""

from __future__ import annotations

import numpy as np
import torch as th
from torch import nn

from sb3_demer import DEMER


def mlp(i: int, o: int, h: int = 64) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.Tanh(), nn.Linear(h, h), nn.Tanh(), nn.Linear(h, o))


class Gaussian(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, obs_act_dim: int = 0, hidden: int = 0) -> None:
        super().__init__()
        self.obs_act_dim, self.hidden = obs_act_dim, hidden
        if hidden:
            self.h_mean, self.h_log_std = mlp(obs_act_dim, hidden), nn.Parameter(th.zeros(hidden))
            self.mean = mlp(obs_act_dim + hidden, act_dim)
        else:
            self.mean = mlp(obs_dim, act_dim)
        self.log_std = nn.Parameter(th.zeros(act_dim))
        self.value = mlp(obs_dim, 1)

    def dist(self, x: th.Tensor) -> th.distributions.Normal:
        if self.hidden:
            xa, eps = x[:, : self.obs_act_dim], x[:, self.obs_act_dim :]
            x = th.cat([xa, self.h_mean(xa) + self.h_log_std.exp() * eps], dim=1)
        return th.distributions.Normal(self.mean(x), self.log_std.exp())

    def actor_params(self) -> list[nn.Parameter]:
        return [p for n, p in self.named_parameters() if not n.startswith("value")]


def flat_grad(y: th.Tensor, params: list, **kw) -> th.Tensor:
    return th.cat([g.reshape(-1) for g in th.autograd.grad(y, params, **kw)])


def trpo_update(pi: Gaussian, opt: th.optim.Optimizer, obs: th.Tensor, act: th.Tensor, adv: th.Tensor,
                ret: th.Tensor, target_kl: float = 0.01, cg_steps: int = 15, critic_epochs: int = 10,
                batch: int = 400) -> None:
    params = pi.actor_params()
    with th.no_grad():
        old = pi.dist(obs)
        old_lp = old.log_prob(act).sum(1)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    new = pi.dist(obs)
    surr = (adv * th.exp(new.log_prob(act).sum(1) - old_lp)).mean()
    g = flat_grad(surr, params, retain_graph=True)
    kl = th.distributions.kl_divergence(old, new).mean()
    grad_kl = flat_grad(kl, params, create_graph=True)

    def fvp(v: th.Tensor) -> th.Tensor:
        return flat_grad(grad_kl @ v, params, retain_graph=True)

    x, r = th.zeros_like(g), g.clone()
    p, rr = r.clone(), r @ r
    for _ in range(cg_steps):
        ap = fvp(p)
        alpha = rr / (p @ ap)
        x, r = x + alpha * p, r - alpha * ap
        rr_new = r @ r
        p, rr = r + rr_new / rr * p, rr_new
    step = th.sqrt(2 * target_kl / (x @ fvp(x))) * x
    orig = [q.detach().clone() for q in params]
    with th.no_grad():
        for frac in 0.8 ** np.arange(10):
            i = 0
            for q, o in zip(params, orig, strict=True):
                q.copy_(o + frac * step[i : i + q.numel()].view_as(q))
                i += q.numel()
            d = pi.dist(obs)
            if th.distributions.kl_divergence(old, d).mean() < target_kl and \
                    (adv * th.exp(d.log_prob(act).sum(1) - old_lp)).mean() > surr:
                break
    for _ in range(critic_epochs):
        for idx in th.randperm(obs.shape[0]).split(batch):
            loss = ((pi.value(obs[idx]).squeeze(1) - ret[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()


class FloorDEMER:
    """One DEMER iteration in bare batched torch, on a world's data spec, transition and discriminator."""

    def __init__(self, world: DEMER) -> None:
        s = world.spec
        self.world, self.s = world, s
        self.n, self.T, self.hid = world.config.n_envs, int(s.lengths.max()), world.hidden_dim
        self.disc = world.trainer.discriminator
        self.samples: dict[str, tuple[np.ndarray, ...]] = {}
        self.pa = Gaussian(s.obs_dim, s.act_a_dim)
        self.pb = Gaussian(s.obs_dim + s.act_a_dim + self.hid, s.act_b_dim, s.obs_dim + s.act_a_dim, self.hid)
        self.opt = {k: th.optim.Adam(m.value.parameters(), lr=1e-3) for k, m in (("a", self.pa), ("hb", self.pb))}

    @th.no_grad()
    def rollout(self, role: str) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        s, n, T = self.s, self.n, self.T
        disc = self.disc
        raw = s.init_obs[np.random.randint(0, len(s.init_obs), n)]
        xs, acts, rews, vals, samples = [], [], [], [], []
        for _ in range(T):
            o = th.as_tensor(s.obs_norm.normalize(raw))
            a = self.pa.dist(o).sample()
            x_b = th.cat([o, a, th.randn(n, self.hid)], dim=1)
            b = self.pb.dist(x_b).sample()
            r = disc.reward(o.numpy(), a.numpy(), None if role == "a" else b.numpy())
            x, act, pi = (o, a, self.pa) if role == "a" else (x_b, b, self.pb)
            xs.append(x), acts.append(act), rews.append(th.as_tensor(r)), vals.append(pi.value(x).squeeze(1))
            samples.append((o, a, b))
            raw = self.world.transition(raw, s.act_a_norm.denormalize(a.numpy()), s.act_b_norm.denormalize(b.numpy()))
        self.samples[role] = tuple(th.cat(z).numpy() for z in zip(*samples, strict=True))
        rew, val = th.stack(rews), th.stack(vals)
        adv, last = th.zeros_like(rew), th.zeros(n)
        for t in reversed(range(T)):  # GAE(0.99, 0.95), bootstrapping the horizon with the last value
            nxt = val[t] if t == T - 1 else val[t + 1]
            delta = rew[t] + 0.99 * nxt - val[t]
            last = delta + 0.99 * 0.95 * last
            adv[t] = last
        return th.cat(xs), th.cat(acts), adv.reshape(-1), (adv + val).reshape(-1)

    def iteration(self) -> None:
        for _ in range(self.world.config.n_generator_steps):
            for role, pi in (("hb", self.pb), ("a", self.pa)):
                obs, act, adv, ret = self.rollout(role)
                trpo_update(pi, self.opt[role], obs, act, adv, ret)
        self.disc.train(self.samples)
