"""One learning agent of the adversarial trainer: an SB3 on-policy algorithm training a world's network in a simulator.

The algorithm is a plain SB3 ``OnPolicyAlgorithm`` (TRPO, PPO, A2C, ...).  Its policy *is* the world's network
(handed to SB3 through a policy factory), so what the agent learns is what the world predicts with.  The trainer
drives SB3's own ``collect_rollouts`` and ``train`` (:meth:`Agent.rollout`, :meth:`Agent.update`) instead of calling
``learn()`` in a loop, so each agent keeps one continuous step counter, schedule and TensorBoard curve (the trap of
calling ``learn()`` repeatedly, see imitation #262).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import VecMonitor

from wrappers.simulated import SimulatedVecEnv

#: counters of an SB3 ``OnPolicyAlgorithm`` that schedules and logs depend on (SB3 offers no public accessor)
_ALGO_COUNTERS = ("num_timesteps", "_total_timesteps", "_n_updates", "_episode_num", "_current_progress_remaining",
                  "_num_timesteps_at_start")


def prebuilt(policy: ActorCriticPolicy) -> Callable[..., ActorCriticPolicy]:
    """A ``policy_class`` for SB3 that hands over an existing policy instead of building a new one."""

    def factory(*_args: Any, **_kwargs: Any) -> ActorCriticPolicy:
        return policy

    factory.__name__ = type(policy).__name__  # SB3 reads the class name (``_maybe_recommend_cpu``)
    return factory


class ForwardCallback(BaseCallback):
    """Hands an agent's callback events to a user callback that was initialised once with the reconstruction.

    SB3 re-initialises a callback with whichever algorithm ``_setup_learn`` belongs to; a user callback given to
    ``learn`` should instead see the whole reconstruction as ``self.model``.
    """

    def __init__(self, target: BaseCallback) -> None:
        super().__init__()
        self.target = target

    def _init_callback(self) -> None:
        pass

    def _on_rollout_start(self) -> None:
        self.target.on_rollout_start()

    def _on_step(self) -> bool:
        self.target.update_locals(self.locals)
        return self.target.on_step()

    def _on_rollout_end(self) -> None:
        self.target.update_locals(self.locals)
        self.target.on_rollout_end()


class Agent:
    """A learning agent: its name (TensorBoard prefix), discriminator task, simulator and SB3 algorithm.

    :param name: ``"pi_hb"`` or ``"pi_a"``
    :param role: the discriminator task its samples and rewards belong to (``"hb"`` or ``"a"``)
    :param env: its simulator (the algorithm trains on it wrapped in a ``VecMonitor``)
    :param algo: the SB3 algorithm, whose policy is the world's network
    """

    def __init__(self, name: str, role: str, env: SimulatedVecEnv, algo: OnPolicyAlgorithm) -> None:
        self.name, self.role, self.env, self.algo = name, role, env, algo
        self.callback: BaseCallback | None = None
        self.iteration = 0  # updates so far (SB3's ``iteration`` of its learn loop, for ``dump_logs``)

    @classmethod
    def build(cls, name: str, env: SimulatedVecEnv, policy: ActorCriticPolicy, algo_class: type[OnPolicyAlgorithm],
              algo_kwargs: dict[str, Any], seed: int | None, device: th.device, verbose: int) -> Agent:
        """An agent training ``policy`` with ``algo_class`` in ``env``, one rollout = one trajectory length."""
        algo = algo_class(prebuilt(policy), VecMonitor(env), n_steps=int(env.data_spec.lengths.max()), seed=seed,
                          device=device, verbose=verbose, **algo_kwargs)
        return cls(name, env.role, env, algo)

    @property
    def monitor(self) -> VecMonitor:
        return self.algo.env  # type: ignore[return-value]

    def setup_learn(self, total_timesteps: int, callbacks: list[BaseCallback], reset_num_timesteps: bool,
                    tb_log_name: str) -> None:
        """SB3's ``_setup_learn`` (counters, first reset, callbacks), once per ``learn`` of the trainer."""
        _, self.callback = self.algo._setup_learn(total_timesteps, CallbackList(callbacks), reset_num_timesteps,
                                                  tb_log_name, progress_bar=False)
        self.callback.on_training_start(locals(), globals())
        if reset_num_timesteps:
            self.iteration = 0

    def rollout(self) -> bool:
        """Collect one rollout of ``N`` trajectories; the simulator records its samples for the discriminator.

        :return: ``False`` if a callback asked to stop
        """
        assert self.callback is not None, "setup_learn() first"
        self.env.clear_samples()
        return self.algo.collect_rollouts(self.monitor, self.callback, self.algo.rollout_buffer,
                                          n_rollout_steps=self.algo.n_steps)

    def update(self, log_interval: int) -> bool:
        """One update on the last rollout, as SB3's ``learn`` loop does it; guarded against non-finite weights.

        :return: ``False`` if the update left a non-finite parameter (the weights before it are then put back)
        """
        algo = self.algo
        self.iteration += 1
        algo._update_current_progress_remaining(algo.num_timesteps, algo._total_timesteps)
        if log_interval and self.iteration % log_interval == 0:
            algo.dump_logs(self.iteration)
        good = (copy.deepcopy(algo.policy.state_dict()), copy.deepcopy(algo.policy.optimizer.state_dict()))
        algo.train()
        if all(th.isfinite(p).all() for p in algo.policy.parameters()):
            return True
        algo.policy.load_state_dict(good[0])
        algo.policy.optimizer.load_state_dict(good[1])
        return False

    # ------------------------------------------------------------------ checkpoint state
    def get_state(self) -> dict[str, Any]:
        """Counters, the last observations, the monitor's episode statistics and the simulator's state."""
        monitor = self.monitor
        return {
            "iteration": self.iteration,
            "counters": {k: getattr(self.algo, k) for k in _ALGO_COUNTERS},
            "last_obs": np.asarray(self.algo._last_obs),
            "last_episode_starts": np.asarray(self.algo._last_episode_starts),
            "monitor": {"returns": np.asarray(monitor.episode_returns), "lengths": np.asarray(monitor.episode_lengths),
                        "count": int(monitor.episode_count)},
            "env": self.env.get_state(),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue where :meth:`get_state` was taken (after :meth:`setup_learn`, which resets some of it)."""
        self.iteration = int(state["iteration"])
        for k, v in state["counters"].items():
            setattr(self.algo, k, v)
        self.algo._last_obs = np.array(state["last_obs"])
        self.algo._last_episode_starts = np.array(state["last_episode_starts"])
        monitor = self.monitor
        monitor.episode_returns = np.array(state["monitor"]["returns"])
        monitor.episode_lengths = np.array(state["monitor"]["lengths"])
        monitor.episode_count = int(state["monitor"]["count"])
        self.env.set_state(state["env"])
