"""Does a deconfounding world account for the confounding, and can the certificate then judge in it?
``python -m benchmarks.deconfounding [--seeds 0 1 2] [--epochs 400]``.

Synthetic logs whose truth is known exactly (:mod:`sb3_demer.worlds.typed`): each episode (user) has a hidden type
``h ~ N(0, 1)`` that persists; the logged policy aims at it, ``a = h + N(0, 0.5^2)``, and the response is
``b = h + effect a + N(0, 0.3^2)`` (``effect`` 0.5); the observation is the step and the last response; 300 episodes
of 6 steps.  Every model of the
response given the action sees a slope of about 1.3 where the truth is 0.5.  Per seed (the logs' and the fit's):

* the held-out conditional log-likelihood of ``b`` per step of the deconfounding DEMER without and with the
  episode latent (``episode_latent=True``), and with it and a two-component mixture as the model of the logged
  policy (``platform_components=2``; the logged policy here is one Gaussian), and with 8 hidden types kept for the
  episode or forming a chain (``hidden_types=8``; the type here is continuous), beside the exact one (a Kalman
  filter of the true model);
* whether the world's own logged-policy model reproduces the logs' persistence: the coefficient of ``a_t`` on the
  mean of the responses before ``t - 1`` (the truth's is clearly positive; a world whose hidden state does not
  persist gives about 0);
* :func:`~sb3_demer.certificate.logged_process_check` and the certificate with ``on_confounded="check"`` for
  constant policies, beside their true gain over the logged policy (``effect * value * T`` per episode).

Prints a markdown table and writes ``deconfounding.json`` beside this file.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
N, T, EFFECT = 300, 6, 0.5
CANDIDATES = (1.5, 0.5, 0.0, -1.5)
#: the deconfounding worlds compared: variants of sb3_demer.experiments.settings.VARIANTS
WORLDS = ("DEMER-dc", "DEMER-ep", "DEMER-mix", "DEMER-types", "DEMER-hmm", "DEMER-unaimed")


def one_seed(seed: int, epochs: int, worlds: tuple[str, ...] = WORLDS) -> dict[str, Any]:
    from sb3_demer import DEMER
    from sb3_demer.certificate import Certifier
    from sb3_demer.confounding import confounding_test
    from sb3_demer.episodes import simulate_logged
    from sb3_demer.experiments.settings import VARIANTS
    from sb3_demer.worlds.typed import exact_log_likelihood, persistence, reward, transition, typed_logs

    train, _ = typed_logs(N, T, True, EFFECT, seed)
    test, _ = typed_logs(N, T, True, EFFECT, seed + 1000)
    conf = confounding_test(train, seed=seed)
    out: dict[str, Any] = {"exact_ll": exact_log_likelihood(test, EFFECT), "persistence_logs": persistence(test),
                           "confounding_z": conf.z}
    for name in worlds:
        t0 = time.perf_counter()
        kwargs = VARIANTS[name].kwargs  # a_H of 2 dimensions, or the types' one-hot code
        world = DEMER(train, transition, hidden_dim=kwargs.get("hidden_types", 2), net_arch=[32, 32],
                      trainer="likelihood", seed=seed, **kwargs).learn(epochs * train.n_steps)
        seconds = time.perf_counter() - t0
        ll = world.sequence_log_prob_b(test, n_samples=256, seed=seed)
        certifier = Certifier(test, world, reward, transition, seed=seed, on_confounded="check")
        certs = {v: certifier(lambda o, v=v: np.full((o.shape[0], 1), v, np.float32)) for v in CANDIDATES}
        out[name] = {"seconds": seconds, "test_ll": float(ll[test.mask].mean()),
                     "persistence_sim": persistence(simulate_logged(world.world, test, transition, seed=seed)),
                     "check": certifier.checks[0],
                     "certificates": {str(v): {"true_gain": EFFECT * v * T, "deploy": c.deploy,
                                               "improvement": c.worlds[0]["improvement"] if c.worlds else None}
                                      for v, c in certs.items()}}
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import torch as th

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--epochs", type=int, default=400, help="the likelihood trainer's budget, in passes over the logs")
    p.add_argument("--worlds", nargs="+", choices=WORLDS, default=list(WORLDS),
                   help="the worlds to fit; the others' rows already in --out are kept")
    p.add_argument("--out", default=os.path.join(HERE, "deconfounding.json"))
    args = p.parse_args(argv)
    th.set_num_threads(1)
    results = {}
    if os.path.exists(args.out) and set(args.worlds) != set(WORLDS):
        with open(args.out) as f:
            results = json.load(f)
    for s in args.seeds:
        results[str(s)] = {**results.get(str(s), {}), **one_seed(s, args.epochs, tuple(args.worlds))}
    print("| seed | world | held-out LL (exact) | persistence sim (logs) | check | certified gain for a = "
          + " / ".join(f"{v:g}" for v in CANDIDATES) + " (truth) |\n|---|---|---|---|---|---|")
    for s, r in results.items():
        for name in (w for w in WORLDS if w in r):
            w = r[name]
            gains = " / ".join("refused" if not c["deploy"] else f"{c['improvement']:.2f}"
                               for c in w["certificates"].values())
            truth = " / ".join(f"{c['true_gain']:g}" for c in w["certificates"].values())
            print(f"| {s} | {name} | {w['test_ll']:.3f} ({r['exact_ll']:.3f}) | {w['persistence_sim']:.2f} "
                  f"({r['persistence_logs']:.2f}) | {'passes' if w['check']['passed'] else 'fails'} | {gains} "
                  f"({truth}) |", flush=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2, default=float)
    return results


if __name__ == "__main__":
    main()
