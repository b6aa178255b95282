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
