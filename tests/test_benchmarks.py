"""The benchmark implementations run and do the same work as the trainer (their timings live in benchmarks/)."""

import numpy as np
import torch as th

from benchmarks.floor import FloorDEMER
from benchmarks.naive import NaiveDEMER
from sb3_demer import DEMER
from sb3_demer.worlds import toy
from tests.conftest import small_model_kwargs


def test_naive_and_floor_iterations_update_every_part(toy_data):
    world = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(net_arch=[64, 64]))
    naive = NaiveDEMER(world)
    before = [p.detach().clone() for p in naive.joint.policy.parameters()]
    naive.iteration()
    assert world.trainer.discriminator.n_disc_updates == 1
    # K = 2 generator steps of N = 16 trajectories x 8 steps per agent
    assert naive.joint.num_timesteps == naive.policy_a.num_timesteps == 2 * 16 * 8
    assert any(not th.equal(a, b) for a, b in zip(before, naive.joint.policy.parameters(), strict=True))
    assert len(naive.samples["a"]) == 16 * 8

    floor = FloorDEMER(world)
    before = [p.detach().clone() for p in floor.pb.parameters()]
    floor.iteration()
    assert world.trainer.discriminator.n_disc_updates == 2
    assert floor.samples["hb"][0].shape == (16 * 8, 3)
    assert any(not th.equal(a, b) for a, b in zip(before, floor.pb.parameters(), strict=True))
    assert all(np.isfinite(p.detach().numpy()).all() for p in floor.pa.parameters())
