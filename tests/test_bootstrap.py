import numpy as np

from sb3_demer import DEMER
from sb3_demer.worlds import toy
from tests.conftest import small_model_kwargs


def test_batched_bootstrap_stores_the_same_rewards_as_sb3(toy_data):
    buffers = []
    for batched in (False, True):
        model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
        model.trainer.batched_bootstrap = batched
        model.learn(1)  # stops after the first iteration
        buffers.append({a.name: (a.algo.rollout_buffer.rewards.copy(), a.algo.rollout_buffer.returns.copy())
                        for a in model.trainer.agents})
    for name in buffers[0]:
        for a, b in zip(buffers[0][name], buffers[1][name], strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)  # batched vs per-row matmul rounding
    assert buffers[1]["pi_hb"][0].shape == (toy.HORIZON, 16)
