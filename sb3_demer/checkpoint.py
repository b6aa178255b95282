"""Everything a training run needs to continue exactly where it stopped, beyond the networks' weights.

A checkpoint is a normal saved world (:meth:`AdversarialReconstruction.save`) plus ``train_state.json`` (counters,
generator states as JSON), ``train_state.npz`` (the agents' last observations, the simulators' trajectory state)
and ``train_state.pt`` (torch RNG states, loaded with ``weights_only=True``).  It is written only at iteration
boundaries (after the discriminator step), where no rollout or pending sample is in flight, so restoring it and
continuing gives the same computation as never stopping.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

#: trajectory state of a :class:`~wrappers.simulated.SimulatedVecEnv`
_ENV_ARRAYS = ("_obs_raw", "_t", "_length", "_episode")
#: counters of an SB3 ``OnPolicyAlgorithm`` that schedules and logs depend on
_ALGO_COUNTERS = ("num_timesteps", "_total_timesteps", "_n_updates", "_episode_num", "_current_progress_remaining",
                  "_num_timesteps_at_start")


def capture(model: Any, extra: dict[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, Any]]:
    """``(json_state, arrays, tensors)`` of a reconstruction in the middle of ``learn``."""
    state: dict[str, Any] = {"extra": extra, "agents": {}, "np_global": None}
    arrays: dict[str, np.ndarray] = {}
    tensors: dict[str, Any] = {"torch_global": th.get_rng_state()}
    for slot in model.slots:
        algo = slot.model
        env = slot.env.unwrapped
        state["agents"][slot.name] = {
            "iteration": slot.iteration,
            "counters": {k: getattr(algo, k) for k in _ALGO_COUNTERS},
            "env_rng": env._rng.bit_generator.state,
            "monitor": {"episode_count": int(slot.env.episode_count)},
        }
        arrays[f"{slot.name}.last_obs"] = np.asarray(algo._last_obs)
        arrays[f"{slot.name}.last_episode_starts"] = np.asarray(algo._last_episode_starts)
        arrays[f"{slot.name}.monitor_returns"] = np.asarray(slot.env.episode_returns)
        arrays[f"{slot.name}.monitor_lengths"] = np.asarray(slot.env.episode_lengths)
        for name in _ENV_ARRAYS:
            arrays[f"{slot.name}.env{name}"] = np.asarray(getattr(env, name))
        if hasattr(env, "_act_a_n"):
            arrays[f"{slot.name}.env_act_a_n"] = env._act_a_n
        tensors[f"{slot.name}.env_torch_rng"] = env._torch_rng.get_state()
    disc = model.disc_callback
    state["disc"] = {"rng": disc.rng.bit_generator.state, "n_disc_updates": disc.n_disc_updates,
                     "rollouts_since_update": disc.rollouts_since_update}
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state["np_global"] = {"kind": kind, "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)}
    arrays["np_global_keys"] = keys
    return state, arrays, tensors


def restore(model: Any, state: dict[str, Any], arrays: dict[str, np.ndarray], tensors: dict[str, Any]) -> None:
    """Put a captured state back into a freshly built (and weight-loaded) reconstruction."""
    for slot in model.slots:
        s = state["agents"][slot.name]
        algo = slot.model
        env = slot.env.unwrapped
        slot.iteration = int(s["iteration"])
        for k, v in s["counters"].items():
            setattr(algo, k, v)
        algo._last_obs = arrays[f"{slot.name}.last_obs"].copy()
        algo._last_episode_starts = arrays[f"{slot.name}.last_episode_starts"].copy()
        slot.env.episode_returns = arrays[f"{slot.name}.monitor_returns"].copy()
        slot.env.episode_lengths = arrays[f"{slot.name}.monitor_lengths"].copy()
        slot.env.episode_count = s["monitor"]["episode_count"]
        for name in _ENV_ARRAYS:
            setattr(env, name, arrays[f"{slot.name}.env{name}"].copy())
        if f"{slot.name}.env_act_a_n" in arrays:
            env._act_a_n = arrays[f"{slot.name}.env_act_a_n"].copy()
        env._rng.bit_generator.state = s["env_rng"]
        env._torch_rng.set_state(tensors[f"{slot.name}.env_torch_rng"])
    disc = model.disc_callback
    disc.rng.bit_generator.state = state["disc"]["rng"]
    disc.n_disc_updates = int(state["disc"]["n_disc_updates"])
    disc.rollouts_since_update = {k: int(v) for k, v in state["disc"]["rollouts_since_update"].items()}
    g = state["np_global"]
    np.random.set_state((g["kind"], arrays["np_global_keys"], g["pos"], g["has_gauss"], g["cached"]))
    th.set_rng_state(tensors["torch_global"])
