"""Which observation columns the responses build: the transition probed on the logs.

Where the observation holds the responses' own history (a recommender's recent clicks, a shop's last purchases), a
response model that reads it learns that past responses predict the next ones, and in the logs they do, because
they tell who the user is.  In simulation that reading feeds on itself: a click the world drew by chance raises the
clicks it draws next, and a policy that shows again what was clicked is promised a user who grows ever keener.  Past
responses are evidence of a hidden state, not (only) a cause; a world with a hidden state that carries what they
tell can read the rest of the observation alone (``WorldConfig.response_obs="exogenous"``).

:func:`endogenous_columns` finds the columns the responses build, from the known transition alone: a column of the
next observation that changes when the logged responses are shuffled across rows depends on the response, and so
does one that changes when the columns already found are shuffled (the response's history carried on).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_demer.data import TrajectoryDataset


def endogenous_columns(transition: Any, data: TrajectoryDataset, n_rows: int = 4096, seed: int = 0) -> np.ndarray:
    """Booleans ``(obs_dim,)``: the observation columns that the transition computes from the responses, directly
    or through columns that do, found on up to ``n_rows`` logged steps.

    :param transition: ``transition(obs, act_a, act_b) -> next obs``, batched (the world's predefined transition)
    :param data: logged episodes whose steps the transition is probed on
    """
    obs, act_a, act_b = data.flat()
    rng = np.random.default_rng(seed)
    rows = rng.choice(obs.shape[0], size=min(n_rows, obs.shape[0]), replace=False)
    obs, act_a, act_b = obs[rows], act_a[rows], act_b[rows]
    base = np.asarray(transition(obs, act_a, act_b), np.float64)
    shuffle = rng.permutation(len(rows))

    def moved(next_obs: Any) -> np.ndarray:
        return ~np.isclose(np.asarray(next_obs, np.float64), base, rtol=1e-6, atol=1e-8).all(axis=0)

    found = moved(transition(obs, act_a, act_b[shuffle]))
    while True:
        mixed = obs.copy()
        mixed[:, found] = obs[shuffle][:, found]
        grown = found | moved(transition(mixed, act_a, act_b))
        if np.array_equal(grown, found):
            return found
        found = grown


def read_exogenous(world: Any, data: TrajectoryDataset) -> np.ndarray | None:
    """With ``world.config.response_obs == "exogenous"``: make the world's ``pi_h`` and ``pi_b`` read only the
    observation columns that its transition computes without the responses (probed on ``data``) and return them,
    booleans ``(obs_dim,)``; otherwise ``None``.  Trainers call it before training.

    :raises ValueError: without a transition, or where every column is built from the responses
    """
    if world.config.response_obs != "exogenous":
        return None
    if world.transition is None:
        raise ValueError("response_obs: finding the columns the responses build needs the transition, found None")
    read = ~endogenous_columns(world.transition, data)
    if not read.any():
        names = (world.spec.feature_names or {}).get("obs", tuple(range(world.spec.obs_dim)))
        raise ValueError(f"response_obs: the transition builds every observation column ({list(names)}) from the "
                         f"responses, so pi_h and pi_b would read nothing of it; use response_obs='all'")
    world.joint_policy.mlp_extractor.read_only(read)
    return read


__all__ = ["endogenous_columns", "read_exogenous"]
