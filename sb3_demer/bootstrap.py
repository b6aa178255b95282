"""Batched value bootstrap at time limits, for VecEnvs whose trajectories end together.

SB3's ``collect_rollouts`` bootstraps the value of every truncated trajectory (GitHub issue #633) with one
``predict_values`` call *per trajectory*.  When all ``N`` simulated trajectories reach the horizon at the same
step, that is ``N`` tiny forward passes, about an eighth of a DEMER iteration's time at ``N = 200, T = 8``.

:class:`BatchedTimeoutBootstrap` does the same arithmetic in one call: in ``on_step`` (called by SB3 after
``env.step`` and before the rewards are stored) it adds ``gamma * V(terminal_observation)`` to the rewards of the
truncated trajectories, in place, and then sets their ``TimeLimit.truncated`` flag to ``False`` so that SB3's own
loop skips them (the ``terminal_observation`` stays in the info).  ``tests/test_bootstrap.py`` checks that the
stored rewards equal SB3's own.
"""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback


class BatchedTimeoutBootstrap(BaseCallback):
    """Bootstraps all truncated trajectories of a step with one value prediction (see module docstring)."""

    def _init_callback(self) -> None:
        pass  # shared by several agents; it reads the agent from the rollout's locals

    def _on_step(self) -> bool:
        dones, infos, rewards = self.locals["dones"], self.locals["infos"], self.locals["rewards"]
        idx = [i for i in np.flatnonzero(dones)
               if infos[i].get("terminal_observation") is not None and infos[i].get("TimeLimit.truncated", False)]
        if not idx:
            return True
        algo = self.locals["self"]
        terminal = np.stack([infos[i]["terminal_observation"] for i in idx])
        with th.no_grad():
            values = algo.policy.predict_values(algo.policy.obs_to_tensor(terminal)[0]).cpu().numpy().reshape(-1)
        rewards[idx] += algo.gamma * values
        for i in idx:
            infos[i]["TimeLimit.truncated"] = False
            infos[i]["TimeLimit.bootstrapped"] = True
        return True
