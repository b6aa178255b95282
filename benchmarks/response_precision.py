"""How precisely the recommender's logs identify the response to the slates a certificate would have to judge:
``python -m benchmarks.response_precision [--seeds 6] [--users 1000 4000 16000] [--iterations 3000]``.

The best case no rebuilt world can beat: the users' hidden state is *known*.  Each seed draws fresh logs of the
confounded recommender (:class:`~sb3_demer.worlds.recommender.RecommenderWorld`, confounding 0.2, 30-slate sessions),
recovers every logged step's interest and boredom (the boredom is a function of the past slates), and fits the click
response ``P(click | interest, boredom, a_A)`` on the steps whose slate was not aimed at the interest, the logs'
natural experiment, with the library's :class:`~sb3_demer.policies.VaryingCoefficients` under each ``action_effect``:
coefficients any function of the (known) hidden state, the action read linearly, additively or through learned
features; any function of the state and the action together (``"mlp"``); or linear in the slate's shares
(``"exposure"``, what ``action_effect="mapped"`` with :func:`~sb3_demer.worlds.recommender.slate_shares` reads),
the map from scores to slates that the platform's own ranking defines.  Then it runs the true
users, their interest and boredom evolving as in the true world, with the fitted response in place of the true one,
and values policies in that world: the logged policy, the heuristic, ``tilt
[-1, 0]`` (:class:`~benchmarks.support_frontier.ClickFollowing`) and random scores, each paired with the truth on the
same users and draws.  The error of ``tilt [-1, 0]`` less the logged policy is what a certificate judges; the
frontier's certificate needs it within about 0.15 clicks (docs/deconfounding.md).

Prints a markdown table and writes ``response_precision.json`` beside this file (``--out`` to change).  About five
minutes on two cores with the defaults; nothing else should train meanwhile.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any, Callable

import numpy as np
import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from benchmarks.support_frontier import ClickFollowing
from sb3_demer.config import ADDITIVE_KNOTS
from sb3_demer.policies import VaryingCoefficients
from sb3_demer.worlds import recommender as R

HERE = os.path.dirname(os.path.abspath(__file__))
#: the forms compared: ``WorldConfig.action_effect``'s, and ``"exposure"``: linear in the slate's shares, the known
#: map from the scores to what the user is shown (the platform's own ranking), which no world here is given
EFFECTS = ("mlp", "linear", "additive", "factored", "exposure")
CONFOUNDING, HORIZON = 0.2, 30
SCALE = 1.0 / np.sqrt(3.0)  # the spread of a uniform score: the world normalises the scores by the logs' spread


def boredom_path(act_a: np.ndarray) -> np.ndarray:
    """Each step's boredom ``(n, T)`` before its slate, from the slates ``(n, T, K)`` (it starts at 0)."""
    top = R.shares(act_a.reshape(-1, R.N_TOPICS)).max(axis=1).reshape(act_a.shape[:2])
    out = np.zeros(act_a.shape[:2])
    for t in range(1, act_a.shape[1]):
        out[:, t] = 0.8 * out[:, t - 1] + 0.2 * top[:, t - 1]
    return out


def unaimed_rows(n_users: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The logs' unaimed steps: interest ``(m,)``, boredom ``(m,)``, scores ``(m, K)`` and clicks ``(m, K)``."""
    run = R.RecommenderWorld(n_users, HORIZON, CONFOUNDING, seed).rollout(None, "train", seed)
    interest, act_a = run["interest"], run["act_a"]
    target = R.focused(interest.reshape(-1)).reshape(act_a.shape)
    aimed = np.abs(act_a - target).max(axis=2) < 0.5  # the aim's noise is 0.1; a uniform slate is this close ~1e-5
    keep = ~aimed
    return interest[keep], boredom_path(act_a)[keep], act_a[keep], run["act_b"][keep]


class FittedResponse(nn.Module):
    """Click logits ``c(h) + W(h) f(a_A)``, ``h = <1, one-hot interest, boredom>`` known, ``f`` by the effect."""

    def __init__(self, effect: str) -> None:
        super().__init__()
        k, h, self.effect = R.N_TOPICS, R.N_TOPICS + 2, effect
        if effect == "mlp":  # any function of the known state and the action: the logs hold no confounding here
            self.net: nn.Module = nn.Sequential(*create_mlp(h + k, -1, [64, 64], nn.Tanh))
            self.head = nn.Linear(64, k)
            return
        self.net = VaryingCoefficients(h, k, nn.Identity(), ADDITIVE_KNOTS if effect == "additive" else (),
                                       features=k if effect == "factored" else 0)
        self.head = nn.Linear(h * (1 + self.net.basis_dim), k)

    def rows(self, interest: np.ndarray, boredom: np.ndarray, act_a: np.ndarray) -> th.Tensor:
        h = np.concatenate([np.ones((len(interest), 1)), np.eye(R.N_TOPICS)[interest], boredom[:, None]], axis=1)
        act = R.N_TOPICS * R.shares(act_a) if self.effect == "exposure" else np.clip(act_a, -1, 1) / SCALE
        return th.as_tensor(np.concatenate([h, act], axis=1), dtype=th.float32)

    def forward(self, rows: th.Tensor) -> th.Tensor:
        return self.head(self.net(rows))

    @th.no_grad()
    def probabilities(self, act_a: np.ndarray, interest: np.ndarray, boredom: np.ndarray) -> np.ndarray:
        return th.sigmoid(self(self.rows(interest, boredom, act_a))).numpy().astype(np.float64)


def fit(effect: str, data: tuple[np.ndarray, ...], seed: int, iterations: int = 3000, batch: int = 1024
        ) -> FittedResponse:
    """Adam on the clicks' cross-entropy, the best of every 100 iterations on a held-out tenth kept."""
    th.manual_seed(seed)
    interest, boredom, act_a, act_b = data
    model = FittedResponse(effect)
    x, y = model.rows(interest, boredom, act_a), th.as_tensor(act_b, dtype=th.float32)
    order = np.random.default_rng(seed).permutation(len(x))
    val, train = order[: len(x) // 10], order[len(x) // 10:]
    opt = th.optim.Adam(model.parameters(), lr=3e-3)
    loss_fn, best, state = nn.functional.binary_cross_entropy_with_logits, np.inf, None
    for it in range(iterations):
        idx = th.as_tensor(train[np.random.default_rng((seed, it)).integers(0, len(train), batch)])
        loss = loss_fn(model(x[idx]), y[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if it % 100 == 99:
            with th.no_grad():
                held = float(loss_fn(model(x[val]), y[val]))
            if held < best:
                best, state = held, {k: v.clone() for k, v in model.state_dict().items()}
    model.load_state_dict(state)
    return model


def value(response: Callable[..., np.ndarray], policy: Any, users: int, seed: int) -> float:
    """Expected clicks per session of ``policy`` (``None``: the logged policy) among ``users`` true users whose
    clicks come from ``response(act_a, interest, boredom)``; the same draws for every response."""
    world = R.RecommenderWorld(users, HORIZON, CONFOUNDING, seed)
    rng = np.random.default_rng((seed, 7))
    state, obs, total = world.initial_state(users, rng), world.initial_obs(users), 0.0
    for _ in range(HORIZON):
        a = R.logged_policy(obs, state["interest"], CONFOUNDING, rng) if policy is None else \
            np.clip(np.asarray(policy(obs), np.float32), -1, 1)
        p = response(a, state["interest"], state["boredom"])
        total += float(p.sum())
        clicks = (rng.random(p.shape) < R.click_probabilities(a, state["interest"], state["boredom"])).astype(
            np.float32)  # the observation follows the true clicks: the fitted response only values them
        state["boredom"] = 0.8 * state["boredom"] + 0.2 * R.shares(a).max(axis=1)
        state["interest"] = np.where(rng.random(users) < R.SWITCH, rng.integers(0, R.N_TOPICS, users),
                                     state["interest"])
        obs = world.transition(obs, a, clicks)
    return total / users


POLICIES: dict[str, Callable[[int], Any]] = {
    "logged": lambda seed: None,
    "heuristic": lambda seed: ClickFollowing(1.0, -1.0, -1.0, seed=seed),
    "tilt [-1, 0]": lambda seed: ClickFollowing(1.0, -1.0, 0.0, seed=seed),
    "random": lambda seed: R.RandomPolicy(seed),
}


def measure(n_users: int, seed: int, eval_users: int = 2000, iterations: int = 3000) -> dict[str, Any]:
    """One seed's logs: every effect's values of :data:`POLICIES` beside the truth."""
    data = unaimed_rows(n_users, seed)
    out: dict[str, Any] = {"users": n_users, "seed": seed, "iterations": iterations,
                           "unaimed_steps": int(len(data[0]))}
    responses = {"truth": R.click_probabilities,
                 **{e: fit(e, data, seed, iterations).probabilities for e in EFFECTS}}
    for name, response in responses.items():
        out[name] = {p: value(response, make(seed), eval_users, 100 + seed) for p, make in POLICIES.items()}
    return out


def table(results: list[dict[str, Any]]) -> str:
    rows = ["| logs (users) | effect | tilt [-1, 0] less logged: error, mean (sd) over seeds | heuristic: error | "
            "logged: error |", "|---|---|---|---|---|"]
    for users in sorted({r["users"] for r in results}):
        runs = [r for r in results if r["users"] == users]
        for effect in EFFECTS:
            def err(f: Callable[[dict[str, float]], float]) -> np.ndarray:
                return np.array([f(r[effect]) - f(r["truth"]) for r in runs])

            cells = [err(lambda v: v["tilt [-1, 0]"] - v["logged"]), err(lambda v: v["heuristic"]),
                     err(lambda v: v["logged"])]
            rows.append(f"| {users} | {effect} | " + " | ".join(
                f"{e.mean():+.2f} ({e.std(ddof=1) if len(e) > 1 else 0.0:.2f})" for e in cells) + " |")
    truth = np.mean([r["truth"]["tilt [-1, 0]"] - r["truth"]["logged"] for r in results])
    return "\n".join(rows) + f"\n\nTruth: tilt [-1, 0] less logged {truth:+.2f} clicks per session (mean over runs)."


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=6, help="logs drawn per size (default 6)")
    parser.add_argument("--users", type=int, nargs="+", default=[1000, 4000, 16000],
                        help="logged sessions per seed (default 1000 4000 16000)")
    parser.add_argument("--iterations", type=int, default=3000, help="Adam steps per fit (default 3000)")
    parser.add_argument("--out", default=os.path.join(HERE, "response_precision.json"))
    args = parser.parse_args(argv)
    results = [measure(users, seed, iterations=args.iterations) for users in args.users for seed in range(args.seeds)]
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)
    print(table(results))


if __name__ == "__main__":
    main()
