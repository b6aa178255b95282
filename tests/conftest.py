import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_demer.worlds import toy


@pytest.fixture(autouse=True)
def _single_thread():
    th.set_num_threads(1)


@pytest.fixture(scope="session")
def toy_data():
    """(train, test, test_hidden) of the artificial world, small."""
    train, _ = toy.generate_toy_data(120, seed=0)
    test, test_hidden = toy.generate_toy_data(40, seed=1)
    return train, test, test_hidden


def small_model_kwargs(**overrides):
    """Tiny, fast settings for trainer tests."""
    kwargs = {"n_envs": 16, "n_generator_steps": 2, "net_arch": [16, 16], "seed": 0,
              "disc_kwargs": {"n_updates": 2, "batch_size": 64}}
    kwargs.update(overrides)
    return kwargs


def all_params(model):
    """Every trained parameter of an adversarial reconstruction (both agents' policies and D), flat."""
    nets = [model.world.joint_policy, model.world.platform_policy, model.trainer.discriminator.discriminator]
    return th.cat([p.detach().flatten() for net in nets if net is not None for p in net.parameters()])


def ragged_arrays(seed=0, n=6, horizon=5):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, horizon, 2)).astype(np.float32)
    act_a = rng.normal(size=(n, horizon, 1)).astype(np.float32)
    act_b = rng.normal(size=(n, horizon, 3)).astype(np.float32)
    lengths = rng.integers(1, horizon + 1, size=n)
    return obs, act_a, act_b, lengths


class StopAtEpoch(BaseCallback):
    """Stops a likelihood or behaviour-cloning training after ``epoch`` epochs (their ``on_step`` comes once per
    epoch, with the run's state in ``locals["run"]``)."""

    def __init__(self, epoch):
        super().__init__()
        self.epoch = epoch

    def _on_step(self):
        return self.locals["run"]["epoch"] < self.epoch
