"""End to end on your own logs, with a small shop that writes its own: load, reconstruct, check, train, deploy.

A shop offers each customer a daily discount (the platform action ``a_A``); the customer spends (the response
``a_B``).  How much depends on the customer's loyalty and last spend (logged) and on a mood the shop never logged,
which the discount itself lifts: a hidden confounder.  The script

1. writes 14 days of logs of 400 customers under the shop's current rule to ``<out>/shop_logs.parquet`` (the
   format your own logs would have: one row per customer and day);
2. loads them with ``TrajectoryDataset.from_parquet`` and holds out 20% of the customers;
3. reconstructs the shop with SUP (behaviour cloning) and DEMER, saves DEMER's world and loads it back;
4. answers "how good is my reconstruction": ``fidelity_report`` on the held-out customers (log-likelihood, trend
   correlation and distribution of the spend);
5. trains a discount policy with SB3's PPO inside DEMER's world and compares what the world promises with what
   the true shop pays (only possible here because the shop is simulated).

    python examples/shop.py              # under a minute on 2 cores
    python examples/shop.py --quick      # a smoke run (seconds): what CI runs
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch as th

from sb3_demer import DEMER, SUP, ReconstructedWorld, TrajectoryDataset
from sb3_demer.evaluation.metrics import fidelity_markdown, fidelity_report, policy_return
from sb3_demer.platform import train_platform_policy

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from shop_model import (  # noqa: E402 (the shop's module beside this script, as train.py fit imports it)
    ACT_A,
    ACT_B,
    OBS,
    TrueShop,
    logged_rule,
    shop_reward,
    shop_transition,
    write_logs,
)


# ---------------------------------------------------------------------------------------------------- the workflow
def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny budgets: a smoke run of every step")
    parser.add_argument("--out", default=os.path.join("logs", "shop_example"), help="output folder")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    n_customers, iterations, sup_epochs, policy_steps = (60, 2, 5, 2_048) if args.quick else (400, 40, 100, 60_000)

    # 1-2. logs in, as you would load your own
    logs = os.path.join(args.out, "shop_logs.parquet")
    write_logs(logs, n_customers, days=14)
    data = TrajectoryDataset.from_parquet(logs, episode="customer_id", step="day", obs=OBS, act_a=ACT_A, act_b=ACT_B)
    train, test = data.split(test_fraction=0.2, seed=0)
    print(f"logs: {data}\ntrain: {train.n_episodes} customers, test: {test.n_episodes} customers")

    # 3. two reconstructions through one interface
    sup = SUP(train, shop_transition, seed=0)
    sup.learn(sup_epochs * train.n_steps)
    demer = DEMER(train, shop_transition, n_envs=16 if args.quick else 50, seed=0,
                  tensorboard_log=os.path.join(args.out, "tb"))
    demer.learn(iterations * demer.steps_per_iteration, progress_bar=not args.quick)
    demer.save(os.path.join(args.out, "shop_demer.zip"))
    world = ReconstructedWorld.load(os.path.join(args.out, "shop_demer.zip"), transition=shop_transition)

    # 4. how good is my reconstruction? (held-out customers)
    report = fidelity_report({"SUP": sup, "DEMER": world}, train, test, shop_transition, {"spend": 0},
                             os.path.join(args.out, "fidelity"), n_samples=16 if args.quick else 64)
    print("\n" + fidelity_markdown(report, ["spend"]))

    # 5. a new discount policy trained in the rebuilt shop, then checked in the true one
    venv = world.make_vec_env(64, reward_fn=shop_reward, seed=0)
    policy = train_platform_policy(venv, algo="PPO", total_timesteps=policy_steps, seed=0)
    init_obs, lengths = test.obs[:, 0], test.lengths
    rule = lambda obs: logged_rule(obs, np.random.default_rng(0))  # noqa: E731
    returns = {name: {"DEMER's world": policy_return(world, pol, shop_reward, init_obs, lengths, shop_transition),
                      "true shop": policy_return(TrueShop(), pol, shop_reward, init_obs, lengths, shop_transition)}
               for name, pol in (("logged rule", rule), ("PPO in DEMER's world", policy))}
    print("mean 14-day margin per customer:")
    for name, r in returns.items():
        simulated, true = r["DEMER's world"], r["true shop"]
        print(f"  {name:22s} DEMER's world {simulated:7.2f}   true shop {true:7.2f}")
    print(f"\nfidelity report: {os.path.join(args.out, 'fidelity', 'report.md')}")
    return {"fidelity": report, "returns": returns}


if __name__ == "__main__":
    main()
