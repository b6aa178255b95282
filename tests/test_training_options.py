"""The adversarial trainer's options beyond the paper: the discriminator's gradient penalty and all-rollout samples,
``pi_a``'s standard-deviation floor and training margin, replayed programs, random starts, the terminal end."""

import math

import numpy as np
import pytest
import torch as th

from sb3_demer import DEMER, GAIL
from sb3_demer.config import DiscriminatorConfig
from sb3_demer.discriminator import CompatibleDiscriminator, DiscriminatorCallback
from sb3_demer.worlds import toy
from tests.conftest import small_model_kwargs


def _separable(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    real = (rng.normal(size=(n, 2)).astype(np.float32), rng.normal(size=(n, 1)).astype(np.float32),
            rng.normal(1.0, 0.3, size=(n, 1)).astype(np.float32))
    gen = {"hb": (real[0], real[1], rng.normal(-1.0, 0.3, size=(n, 1)).astype(np.float32)),
           "a": (real[0], real[1] + 2.0, real[2])}
    return real, gen


def test_gradient_penalty_of_a_linear_discriminator_is_its_weight_norm_minus_one():
    disc = CompatibleDiscriminator(2, 1, 1, net_arch=[])  # one linear layer: the gradient is its weight row
    with th.no_grad():
        disc.net[0].weight.copy_(th.tensor([[3.0, 0.0, 4.0, 12.0, 7.0]]))  # obs (2), a_A, a_B, task flag
    real, gen = _separable(64)
    cb = DiscriminatorCallback(disc, real, config=DiscriminatorConfig(gradient_penalty=1.0), seed=0)
    as_t = lambda xs: [th.as_tensor(x) for x in xs]  # noqa: E731
    hb = cb.gradient_penalty(as_t(real), as_t(gen["hb"]))
    a = cb.gradient_penalty(as_t(real[:2]), as_t(gen["a"][:2]))  # the padded task: a_B is no input
    assert hb.item() == pytest.approx((13.0 - 1.0) ** 2)  # ||(3, 0, 4, 12)|| = 13
    assert a.item() == pytest.approx((5.0 - 1.0) ** 2)  # ||(3, 0, 4)|| = 5


def _input_gradient_norm(cb, real, gen):
    mixed = [(0.5 * th.as_tensor(r) + 0.5 * th.as_tensor(g)).requires_grad_(True) for r, g in zip(real, gen, strict=True)]
    grads = th.autograd.grad(cb.discriminator(*mixed).sum(), mixed)
    return th.cat(grads, dim=1).norm(dim=1).mean().item()


def test_gradient_penalty_keeps_the_discriminator_near_unit_slope():
    real, gen = _separable()
    norms = {}
    for weight in (0.0, 10.0):
        th.manual_seed(0)
        cb = DiscriminatorCallback(CompatibleDiscriminator(2, 1, 1, net_arch=[32, 32]), real,
                                   config=DiscriminatorConfig(n_updates=1, batch_size=256, learning_rate=3e-3,
                                                              gradient_penalty=weight), seed=0)
        for _ in range(150):
            stats = cb.train(gen)
        norms[weight] = _input_gradient_norm(cb, real, gen["hb"])
        assert ("gradient_penalty_hb" in stats) == (weight > 0)
        assert stats["acc_real_hb"] > 0.9 and stats["acc_gen_hb"] > 0.9  # it still tells them apart
    assert abs(norms[10.0] - 1) < 0.5 < abs(norms[0.0] - 1), norms


@pytest.mark.parametrize("all_rollouts", [False, True])
def test_discriminator_learns_from_the_last_or_all_k_rollouts(toy_data, monkeypatch, all_rollouts):
    model = DEMER(toy_data[0], toy.toy_transition,
                  **small_model_kwargs(n_generator_steps=3, disc_kwargs={"n_updates": 1, "batch_size": 64,
                                                                         "all_rollouts": all_rollouts}))
    seen = []
    train = model.trainer.discriminator.train
    monkeypatch.setattr(model.trainer.discriminator, "train",
                        lambda samples: seen.append({k: v[0].shape[0] for k, v in samples.items()}) or train(samples))
    model.learn(2 * model.steps_per_iteration)
    one_rollout = 16 * toy.HORIZON
    expected = one_rollout * (3 if all_rollouts else 1)
    assert seen == [{"hb": expected, "a": expected}] * 2


def test_platform_std_floor_holds_through_warm_start_and_training(toy_data, tmp_path):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(platform_min_std=1.5, bc_warmstart_epochs=2),
                  tensorboard_log=str(tmp_path))
    log_std = model.world.platform_policy.log_std
    assert th.exp(log_std).max().item() == pytest.approx(1.0)  # SB3's initial std, below the floor
    model.learn(2 * model.steps_per_iteration)
    assert (th.exp(log_std) >= 1.5 - 1e-5).all()
    joint = model.world.joint_policy.log_std  # the floor is pi_a's only
    plain = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    plain.learn(2 * plain.steps_per_iteration)
    assert (th.exp(plain.world.platform_policy.log_std) < 1.5).all()
    assert th.exp(joint).min().item() < 1.5
    with pytest.raises(ValueError, match="platform_min_std: expected a finite value >= 0, found -1"):
        DEMER(toy_data[0], toy.toy_transition, platform_min_std=-1)


def test_act_a_margin_widens_pi_a_training_box_but_not_its_predictions(toy_data, tmp_path):
    train = toy_data[0]
    model = DEMER(train, toy.toy_transition, **small_model_kwargs(act_a_margin=0.5))
    spec = model.spec
    low, high = spec.act_a_norm.normalize(spec.act_a_low), spec.act_a_norm.normalize(spec.act_a_high)
    policy_env = model.trainer.agents[1].env
    np.testing.assert_allclose(policy_env.action_space.low, low - 0.5 * (high - low), rtol=1e-6)
    np.testing.assert_allclose(policy_env.action_space.high, high + 0.5 * (high - low), rtol=1e-6)
    np.testing.assert_allclose(model.world.platform_policy.action_space.high, policy_env.action_space.high)
    np.testing.assert_allclose(spec.act_a_high, train.spec().act_a_high)  # the saved range is the logged one
    with th.no_grad():
        model.world.platform_policy.action_net.bias.fill_(100.0)
    obs = train.flat()[0][:5]
    np.testing.assert_allclose(model.predict_action_a(obs), np.repeat(spec.act_a_high[None], 5, 0), rtol=1e-5)
    model.save(str(tmp_path / "m.zip"))
    back = DEMER.load(str(tmp_path / "m.zip"), transition=toy.toy_transition)
    assert back.world.config.act_a_margin == 0.5
    np.testing.assert_allclose(back.world.platform_policy.action_space.high, policy_env.action_space.high)


def test_replay_and_random_starts_reach_the_simulators_and_train(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition,
                  **small_model_kwargs(replay_fraction=0.25, random_starts=True, terminal_at_end=True))
    joint, policy = (a.env for a in model.trainer.agents)
    assert joint.replay_slots.sum() == 4 and not joint.replay_slots[4:].any()
    np.testing.assert_array_equal(joint.start_obs, toy_data[0].obs)
    assert policy.start_obs is not None and joint.terminal_at_end and policy.terminal_at_end
    model.learn(model.steps_per_iteration)
    assert model.num_timesteps == model.steps_per_iteration
    assert {"replay_fraction": 0.25, "random_starts": True, "terminal_at_end": True}.items() <= \
        model.trainer.settings().items()  # part of the resume check and the hyper-parameter table
    gail = GAIL(toy_data[0], toy.toy_transition, **small_model_kwargs(random_starts=True))
    assert gail.trainer.agents[0].env.replay_slots.all()  # GAIL replays every logged program anyway


def test_experiments_and_the_command_line_pass_the_options_on(tmp_path):
    import json

    import train
    from sb3_demer.experiments import toy as toy_exp
    from sb3_demer.experiments.settings import training_kwargs

    cfg = toy_exp.make_config("tiny", replay_fraction=0.5, gradient_penalty=2.0, act_a_margin=0.1)
    assert training_kwargs(cfg) == {"replay_fraction": 0.5, "act_a_margin": 0.1,
                                    "disc_kwargs": {"gradient_penalty": 2.0}}
    kwargs = toy_exp.model_kwargs(cfg, "DEMER")
    assert kwargs["disc_kwargs"] == {"learning_rate": cfg.disc_learning_rate, "reward_form": cfg.reward_form,
                                     "gradient_penalty": 2.0}  # merged with the experiment's own
    assert not {"replay_fraction", "act_a_margin", "disc_kwargs"} & set(toy_exp.model_kwargs(cfg, "SUP"))
    with pytest.raises(ValueError, match="gradient_penalty: expected a finite value >= 0, found -1"):
        toy_exp.make_config("tiny", gradient_penalty=-1.0)
    assert train.main(["toy", "--preset", "tiny", "--method", "demer", "--iterations", "1", "--platform-min-std",
                       "0.5", "--replay-fraction", "0.5", "--random-starts", "--terminal-at-end", "--act-a-margin",
                       "0.1", "--gradient-penalty", "1", "--disc-all-rollouts", "--out", str(tmp_path),
                       "--run-name", "o", "--no-progress"]) == 0
    with open(tmp_path / "o" / "metrics.json") as f:
        config = json.load(f)["config"]
    assert {k: config[k] for k in ("platform_min_std", "replay_fraction", "random_starts", "terminal_at_end",
                                   "act_a_margin", "gradient_penalty", "disc_all_rollouts")} == {
        "platform_min_std": 0.5, "replay_fraction": 0.5, "random_starts": True, "terminal_at_end": True,
        "act_a_margin": 0.1, "gradient_penalty": 1.0, "disc_all_rollouts": True}
    saved = DEMER.load(tmp_path / "o" / "models" / "demer_seed0.zip", data=toy.generate_toy_data(200, seed=1234)[0],
                       transition=toy.toy_transition)
    assert saved.trainer.config.replay_fraction == 0.5 and saved.trainer.disc_config.all_rollouts
    assert math.isclose(saved.world.config.act_a_margin, 0.1)
