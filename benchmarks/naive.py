"""DEMER written the way a typical SB3 user would: one ``gymnasium.Env`` per trajectory in a ``DummyVecEnv``,
the other agent queried with ``predict()`` inside ``step()``, and ``learn()`` called in a loop.

It uses the same networks, discriminator, data and transition as :class:`sb3_demer.DEMER`, so the ratio of the
two timings is what the batched design buys.  (Calling ``learn()`` in a loop also restarts schedules; the
benchmark only times it.)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_demer import DEMER
from sb3_demer.policies import ConfounderPolicy
from sb3_demer.world import joint_policy_kwargs, platform_policy_kwargs


class NaiveAgentEnv(gym.Env):
    """One simulated trajectory of one agent; the other agent answers through ``model.predict``."""

    def __init__(self, world: DEMER, role: str, samples: list) -> None:
        self.world, self.role, self.samples = world, role, samples
        s = world.spec
        self.hid = world.hidden_dim
        self.disc = world.trainer.discriminator
        dim = s.obs_dim if role == "a" else s.obs_dim + s.act_a_dim + self.hid
        self.observation_space = spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.action_space = world.trainer.agents[1 if role == "a" else 0].algo.action_space
        self.other: Any = None  # the other agent's SB3 model, set after both exist
        self.rng = np.random.default_rng(0)

    def _observe(self) -> np.ndarray:
        o_n = self.world.spec.obs_norm.normalize(self.raw[None])[0]
        if self.role == "a":
            return o_n
        self.act_a, _ = self.other.predict(o_n, deterministic=False)
        self.eps = self.rng.standard_normal(self.hid).astype(np.float32)
        return np.concatenate([o_n, self.act_a, self.eps]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        i = self.rng.integers(len(self.world.spec.init_obs))
        self.raw, self.t, self.length = self.world.spec.init_obs[i].copy(), 0, int(self.world.spec.lengths[i])
        return self._observe(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        s = self.world.spec
        o_n = s.obs_norm.normalize(self.raw[None])[0]
        if self.role == "a":
            a_n = action.astype(np.float32)
            eps = self.rng.standard_normal(self.hid).astype(np.float32)
            b_n, _ = self.other.predict(np.concatenate([o_n, a_n, eps]), deterministic=False)
            reward = self.disc.reward(o_n[None], a_n[None], None)[0]
        else:
            a_n, b_n = self.act_a, action.astype(np.float32)
            reward = self.disc.reward(o_n[None], a_n[None], b_n[None])[0]
        self.samples.append((o_n, a_n, b_n))
        self.raw = self.world.transition(self.raw[None], s.act_a_norm.denormalize(a_n[None]),
                                         s.act_b_norm.denormalize(b_n[None]))[0]
        self.t += 1
        return self._observe(), float(reward), False, self.t >= self.length, {}


class NaiveDEMER:
    """The loop of Algorithm 1 over two SB3 models on ``DummyVecEnv`` of :class:`NaiveAgentEnv`."""

    def __init__(self, world: DEMER) -> None:
        from sb3_contrib import TRPO

        self.world = world
        n, horizon = world.config.n_envs, int(world.spec.lengths.max())
        self.samples: dict[str, list] = {"a": [], "hb": []}
        envs = {r: [NaiveAgentEnv(world, r, self.samples[r]) for _ in range(n)] for r in ("a", "hb")}
        kw = {"n_steps": horizon, "batch_size": n * horizon // 4, "seed": 0, "n_critic_updates": 10,
              "target_kl": 0.01, "gae_lambda": 0.95}
        self.policy_a = TRPO("MlpPolicy", DummyVecEnv([lambda e=e: e for e in envs["a"]]),
                             policy_kwargs=platform_policy_kwargs(world.world_config), **kw)
        self.joint = TRPO(ConfounderPolicy, DummyVecEnv([lambda e=e: e for e in envs["hb"]]),
                          policy_kwargs=joint_policy_kwargs(world.spec, world.world_config), **kw)
        for e in envs["a"]:
            e.other = self.joint
        for e in envs["hb"]:
            e.other = self.policy_a
        self.steps_per_learn = n * horizon

    def iteration(self) -> None:
        last: dict[str, tuple[np.ndarray, ...]] = {}
        for _ in range(self.world.config.n_generator_steps):
            for role, model in (("hb", self.joint), ("a", self.policy_a)):
                self.samples[role].clear()
                model.learn(self.steps_per_learn, reset_num_timesteps=False)
                last[role] = tuple(np.stack(x) for x in zip(*self.samples[role], strict=True))
        self.world.trainer.discriminator.train(last)
