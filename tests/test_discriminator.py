import numpy as np
import pytest
import torch as th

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


class _FakeEnv:
    def __init__(self, role, samples):
        self.role, self.samples, self.cleared = role, samples, 0

    @property
    def unwrapped(self):
        return self

    def generated_samples(self):
        return self.samples

    def clear_samples(self):
        self.cleared += 1


def test_loss_falls_on_a_separable_toy_and_padding_task_is_separate():
    rng = np.random.default_rng(0)
    n = 2000
    real = (rng.normal(size=(n, 2)).astype(np.float32), rng.normal(size=(n, 1)).astype(np.float32),
            rng.normal(1.0, 0.3, size=(n, 1)).astype(np.float32))
    # generated responses are shifted: separable on a_B (hb task); platform actions shifted for the a task
    gen_hb = (real[0], real[1], rng.normal(-1.0, 0.3, size=(n, 1)).astype(np.float32))
    gen_a = (real[0], real[1] + 2.0, real[2])
    th.manual_seed(0)
    cb = DiscriminatorCallback(CompatibleDiscriminator(2, 1, 1, net_arch=[16, 16]), real, n_generator_steps=1,
                               n_updates=1, batch_size=256, learning_rate=3e-3, seed=0)
    envs = {"hb": _FakeEnv("hb", gen_hb), "a": _FakeEnv("a", gen_a)}
    history = []
    for _ in range(60):
        for role in ("hb", "a"):
            cb.locals = {"env": envs[role]}
            cb._on_rollout_end()
        history.append(cb.n_disc_updates)
    assert cb.n_disc_updates == 60  # one update per pair of rollouts with K = 1
    assert envs["hb"].cleared == 60
    first, last = cb._task_loss("hb")[1], cb.train()
    assert last["loss_hb"] < 0.5 * 1.386  # well below chance level 2 log 2
    assert last["acc_real_hb"] > 0.9 and last["acc_gen_hb"] > 0.9
    assert last["loss_a"] < 0.7
    r_real = cb.reward(*real)
    r_gen = cb.reward(*gen_hb)
    assert r_real.mean() > r_gen.mean() + 1.0  # real-looking pairs earn more
    assert first["loss_hb"] > 0


def test_discriminator_waits_for_k_rollouts_of_every_agent():
    real = tuple(np.zeros((10, d), np.float32) for d in (2, 1, 1))
    cb = DiscriminatorCallback(CompatibleDiscriminator(2, 1, 1), real, n_generator_steps=3, n_updates=1)
    env_hb, env_a = _FakeEnv("hb", real), _FakeEnv("a", real)
    for _k in range(3):
        cb.locals = {"env": env_hb}
        cb._on_rollout_end()
        assert cb.n_disc_updates == 0
        cb.locals = {"env": env_a}
        cb._on_rollout_end()
    assert cb.n_disc_updates == 1


def test_bad_callback_settings():
    real = tuple(np.zeros((4, 1), np.float32) for _ in range(3))
    with pytest.raises(ValueError, match="n_generator_steps: expected >= 1, found 0"):
        DiscriminatorCallback(CompatibleDiscriminator(1, 1, 1), real, n_generator_steps=0)
    with pytest.raises(ValueError, match="tasks: expected a subset"):
        DiscriminatorCallback(CompatibleDiscriminator(1, 1, 1), real, tasks=("x",))
    with pytest.raises(ValueError, match="reward_form: expected one of"):
        DiscriminatorCallback(CompatibleDiscriminator(1, 1, 1), real, reward_form="airl")


def test_logit_form_reaches_the_agents_rewards():
    real = tuple(np.zeros((4, 1), np.float32) for _ in range(3))
    disc = CompatibleDiscriminator(1, 1, 1)
    soft = DiscriminatorCallback(disc, real)
    logit = DiscriminatorCallback(disc, real, reward_form="logit")
    x = np.linspace(-2, 2, 6, dtype=np.float32)[:, None]
    with th.no_grad():
        expected = disc(th.as_tensor(x), th.as_tensor(x), th.as_tensor(x)).numpy().reshape(-1)
    np.testing.assert_allclose(logit.reward(x, x, x), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(soft.reward(x, x, x), np.log1p(np.exp(expected)), rtol=1e-5, atol=1e-6)
