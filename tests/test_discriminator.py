import numpy as np
import pytest
import torch as th

from sb3_demer.config import DiscriminatorConfig
from sb3_demer.discriminator import CompatibleDiscriminator, DiscriminatorCallback, reward_from_logits


def test_reward_is_minus_log_one_minus_d():
    logits = th.linspace(-6, 6, 25)
    d = th.sigmoid(logits)
    th.testing.assert_close(reward_from_logits(logits), -th.log(1 - d), rtol=1e-5, atol=1e-6)


def test_logit_reward_form_is_log_d_minus_log_one_minus_d():
    logits = th.linspace(-6, 6, 25)
    d = th.sigmoid(logits)
    th.testing.assert_close(reward_from_logits(logits, form="logit"), th.log(d) - th.log(1 - d), rtol=1e-4, atol=1e-5)
    # where D confidently rejects, the paper's reward is flat and the logit's slope is not
    x = th.tensor([-6.0], requires_grad=True)
    (g_soft,) = th.autograd.grad(reward_from_logits(x).sum(), x)
    (g_logit,) = th.autograd.grad(reward_from_logits(x, form="logit").sum(), x)
    assert g_soft.item() < 0.01 and g_logit.item() == pytest.approx(1.0)
    assert reward_from_logits(th.tensor([-1e9, 1e9]), max_logit=20.0, form="logit").tolist() == [-20.0, 20.0]
    with pytest.raises(ValueError, match="reward_form: expected one of \\('softplus', 'logit'\\), found 'log'"):
        reward_from_logits(logits, form="log")


def test_reward_is_bounded_at_saturation():
    r = reward_from_logits(th.tensor([-1e9, -50.0, 50.0, 1e9, float("inf")]), max_logit=20.0)
    assert th.isfinite(r).all()
    assert r.min() >= 0 and r.max() <= 20.0 + 1e-6


def test_loss_falls_on_a_separable_toy_and_padding_task_is_separate():
    rng = np.random.default_rng(0)
    n = 2000
    real = (rng.normal(size=(n, 2)).astype(np.float32), rng.normal(size=(n, 1)).astype(np.float32),
            rng.normal(1.0, 0.3, size=(n, 1)).astype(np.float32))
    # generated responses are shifted: separable on a_B (hb task); platform actions shifted for the a task
    gen = {"hb": (real[0], real[1], rng.normal(-1.0, 0.3, size=(n, 1)).astype(np.float32)),
           "a": (real[0], real[1] + 2.0, real[2])}
    th.manual_seed(0)
    cb = DiscriminatorCallback(CompatibleDiscriminator(2, 1, 1, net_arch=[16, 16]), real,
                               config=DiscriminatorConfig(n_updates=1, batch_size=256, learning_rate=3e-3), seed=0)
    first = cb.train(gen)
    for _ in range(60):
        last = cb.train(gen)
    assert cb.n_disc_updates == 61  # one per call: the trainer calls it once every K generator steps
    assert first["loss_hb"] > last["loss_hb"]
    assert last["loss_hb"] < 0.5 * 1.386  # well below chance level 2 log 2
    assert last["acc_real_hb"] > 0.9 and last["acc_gen_hb"] > 0.9
    # the a task's classes overlap (unit Gaussians 2 apart: at best ~84% accuracy), so its loss stays higher
    assert last["loss_a"] < 0.9 and last["acc_real_a"] > 0.7 and last["acc_gen_a"] > 0.7
    r_real = cb.reward(*real)
    r_gen = cb.reward(*gen["hb"])
    assert r_real.mean() > r_gen.mean() + 1.0  # real-looking pairs earn more


def test_discriminator_step_needs_every_task_and_its_state_round_trips():
    real = tuple(np.zeros((10, d), np.float32) for d in (2, 1, 1))
    cb = DiscriminatorCallback(CompatibleDiscriminator(2, 1, 1), real, config=DiscriminatorConfig(n_updates=1),
                               seed=3)
    with pytest.raises(ValueError, match=r"samples: expected generated samples for the tasks \['hb', 'a'\], "
                                         r"missing \['a'\]"):
        cb.train({"hb": real})
    state = cb.get_state()
    first = cb.train({"hb": real, "a": real})
    cb.set_state(state)
    cb.load_state_dicts(cb.state_dicts())
    assert cb.n_disc_updates == 0 and cb.rng.integers(1000) == np.random.default_rng(3).integers(1000)
    assert set(first) == {f"{k}_{t}" for k in ("loss", "acc_real", "acc_gen", "mean_reward") for t in ("hb", "a")}


def test_bad_discriminator_settings():
    real = tuple(np.zeros((4, 1), np.float32) for _ in range(3))
    with pytest.raises(ValueError, match="n_updates: expected an integer >= 1, found 0"):
        DiscriminatorConfig(n_updates=0)
    with pytest.raises(ValueError, match="learning_rate: expected a finite value > 0, found -1"):
        DiscriminatorConfig(learning_rate=-1)
    with pytest.raises(ValueError, match="tasks: expected a subset"):
        DiscriminatorCallback(CompatibleDiscriminator(1, 1, 1), real, tasks=("x",))
    with pytest.raises(ValueError, match="reward_form: expected one of"):
        DiscriminatorConfig(reward_form="airl")
    with pytest.raises(ValueError, match=r"DiscriminatorConfig: unknown setting\(s\) \['n_generator_steps'\]"):
        DiscriminatorConfig.from_dict({"n_generator_steps": 3})


def test_logit_form_reaches_the_agents_rewards():
    real = tuple(np.zeros((4, 1), np.float32) for _ in range(3))
    disc = CompatibleDiscriminator(1, 1, 1)
    soft = DiscriminatorCallback(disc, real)
    logit = DiscriminatorCallback(disc, real, config=DiscriminatorConfig(reward_form="logit"))
    x = np.linspace(-2, 2, 6, dtype=np.float32)[:, None]
    with th.no_grad():
        expected = disc(th.as_tensor(x), th.as_tensor(x), th.as_tensor(x)).numpy().reshape(-1)
    np.testing.assert_allclose(logit.reward(x, x, x), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(soft.reward(x, x, x), np.log1p(np.exp(expected)), rtol=1e-5, atol=1e-6)
