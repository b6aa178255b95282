"""The small shop of ``examples/shop.py`` as a module of its own: what ``train.py fit`` needs from a user (the known
transition and the platform's reward, ``examples/shop.toml`` names them) and, because this shop is simulated, its
truth (the customers' response with the hidden mood, the shop's logged rule) to check the fitted policy against.

    python examples/shop_model.py                              # writes examples/shop_logs.parquet (400 x 14 days)
    python examples/shop_model.py score logs/<run>/policy.zip  # a fitted policy's true return beside the logged rule's
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pandas as pd

OBS, ACT_A, ACT_B = ["loyalty", "last_spend"], ["discount"], ["spend"]
MAX_DISCOUNT = 0.5


# ---------------------------------------------------------------------------------------------------- the shop
def shop_transition(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """Known dynamics (batched): loyalty grows on days with a purchase, decays otherwise; the spend is remembered."""
    bought = (act_b[:, 0] > 5.0).astype(np.float32)
    loyalty = np.clip(0.9 * obs[:, 0] + 0.1 * bought, 0.0, 1.0)
    return np.stack([loyalty, act_b[:, 0]], axis=1).astype(np.float32)


def shop_reward(obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray) -> np.ndarray:
    """The shop's margin: 40% of the spend, less the discount given on it."""
    return act_b[:, 0] * (0.4 - act_a[:, 0])


def true_spend(obs: np.ndarray, discount: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The customers' true response, with the hidden mood (never logged) that the discount lifts."""
    mood = rng.normal(0.8 * discount[:, 0] + 0.5 * (obs[:, 0] - 0.5), 0.3)
    spend = 6.0 + 12.0 * obs[:, 0] + 0.2 * obs[:, 1] + 14.0 * discount[:, 0] + 8.0 * mood + rng.normal(0, 2.0, len(obs))
    return np.maximum(spend, 0.0)[:, None].astype(np.float32)


def logged_rule(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The shop's current discount rule, with some exploration: more discount for less loyal customers."""
    d = 0.3 - 0.25 * obs[:, 0] + rng.normal(0, 0.05, len(obs))
    return np.clip(d, 0.0, MAX_DISCOUNT)[:, None].astype(np.float32)


def start_states(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.stack([rng.uniform(0.1, 0.9, n), rng.uniform(0.0, 20.0, n)], axis=1).astype(np.float32)


def write_logs(path: str, n_customers: int, days: int, seed: int = 0) -> pd.DataFrame:
    """Run the shop under its logged rule and write one row per customer and day (the hidden mood is not kept)."""
    rng = np.random.default_rng(seed)
    obs = start_states(n_customers, rng)
    rows = []
    for day in range(days):
        discount = logged_rule(obs, rng)
        spend = true_spend(obs, discount, rng)
        rows.append(pd.DataFrame({"customer_id": [f"c{i:04d}" for i in range(n_customers)], "day": day,
                                  "loyalty": obs[:, 0], "last_spend": obs[:, 1], "discount": discount[:, 0],
                                  "spend": spend[:, 0]}))
        obs = shop_transition(obs, discount, spend)
    df = pd.concat(rows, ignore_index=True)
    df.to_parquet(path, index=False)
    return df


class TrueShop:
    """The true customers as a batched response ``(obs, act_a) -> act_b`` (what ``policy_return`` evaluates in)."""

    def __init__(self, seed: int = 1) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        return true_spend(obs, np.clip(act_a, 0.0, MAX_DISCOUNT), self.rng)


def true_return(policy, n_customers: int = 2000, days: int = 14, seed: int = 7) -> float:
    """The true shop's mean 14-day margin per customer under ``policy`` (batched ``obs -> discount``; ``None``: the
    logged rule), on fresh customers."""
    rng = np.random.default_rng(seed)
    obs, total = start_states(n_customers, rng), np.zeros(n_customers)
    for _ in range(days):
        discount = logged_rule(obs, rng) if policy is None else \
            np.clip(np.asarray(policy(obs), np.float32).reshape(n_customers, 1), 0.0, MAX_DISCOUNT)
        spend = true_spend(obs, discount, rng)
        total += shop_reward(obs, discount, spend)
        obs = shop_transition(obs, discount, spend)
    return float(total.mean())


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "score":
        from sb3_demer.platform import PlatformPolicy

        policy = PlatformPolicy.load(sys.argv[2])
        print(f"true 14-day margin per customer: policy {true_return(policy):.2f}, logged rule {true_return(None):.2f}")
    else:
        out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                                 "shop_logs.parquet")
        write_logs(out, 400, days=14)
        print(f"wrote {out}")
