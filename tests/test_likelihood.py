"""The likelihood grounding of adversarial training: marginal likelihood, the term, model selection, warm start."""

import numpy as np
import pytest
import torch as th

from sb3_demer import DEMER, MAIL
from sb3_demer.training.likelihood import marginal_nll, nll, validation_nll
from sb3_demer.worlds import toy
from tests.conftest import all_params, small_model_kwargs

GROUNDED = {"likelihood_lr": 3e-3, "likelihood_steps": 5, "likelihood_batch_size": 128, "likelihood_samples": 8,
            "val_fraction": 0.2, "select_every": 1}


def _steps(model):
    return tuple(th.as_tensor(x) for x in model.trainer._fit_steps)


def test_marginal_likelihood_is_the_worlds_monte_carlo_log_prob(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    test = toy_data[1]
    obs, act_a, act_b = test.flat()
    s = model.spec
    normalised = (th.as_tensor(s.obs_norm.normalize(obs)), th.as_tensor(s.act_a_norm.normalize(act_a)),
                  th.as_tensor(s.act_b_norm.normalize(act_b)))
    # the same draws of eps (same generator seed and shape): the normalised density differs by the Jacobian only
    ours = validation_nll(model.world.joint_policy, normalised, 1, n_samples=32, seed=5, chunk=10**6)
    world = -model.log_prob_b(obs, act_a, act_b, n_samples=32, seed=5).mean()
    assert ours == pytest.approx(world - float(np.log(s.act_b_norm.std).sum()), rel=1e-5)
    # without a hidden action the marginal is the plain Gaussian likelihood
    mail = MAIL(toy_data[0], toy.toy_transition, **small_model_kwargs())
    args = (mail.world.joint_policy, "hb", *normalised[:3], 0)
    assert marginal_nll(*args, 16).item() == pytest.approx(nll(*args).item(), rel=1e-6)


def test_likelihood_term_raises_the_logged_likelihood_and_is_logged(toy_data, tmp_path):
    plain = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    grounded = DEMER(toy_data[0], toy.toy_transition, tensorboard_log=str(tmp_path),
                     **small_model_kwargs(**GROUNDED))
    for model in (plain, grounded):
        model.learn(3 * model.steps_per_iteration)
    obs, act_a, act_b = toy_data[1].flat()
    assert grounded.log_prob_b(obs, act_a, act_b).mean() > plain.log_prob_b(obs, act_a, act_b).mean() + 0.1
    assert set(grounded.trainer.likelihood.last) == {"pi_hb", "pi_a"}
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(tmp_path / "DEMER_1"))
    ea.Reload()
    assert {"likelihood/pi_hb_nll", "likelihood/pi_a_nll", "likelihood/val_nll"} <= set(ea.Tags()["scalars"])


def test_model_selection_ends_on_the_best_held_out_iterate(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(**GROUNDED))
    model.learn(4 * model.steps_per_iteration)
    trainer = model.trainer
    assert trainer._val[0].shape[0] == 24 * toy.HORIZON  # 20% of 120 episodes held out
    assert trainer._fit_steps[0].shape[0] == 96 * toy.HORIZON  # the discriminator and the term see the rest
    now = validation_nll(model.world.joint_policy, trainer._val, 1, 8, seed=0)
    assert now == pytest.approx(trainer.best_val_nll, rel=1e-6)


def test_warm_start_fits_actors_then_critics_and_discriminator_before_the_first_update(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(bc_warmstart_epochs=3))
    first = model.pretrain_bc(1)
    again = model.pretrain_bc(5)
    assert again["pi_hb"] < first["pi_hb"] and again["pi_a"] < first["pi_a"]
    fresh = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(bc_warmstart_epochs=3))
    warm_up = 2 * 2 * 16 * 8  # two rollouts per agent, counted as simulated steps
    fresh.learn(warm_up + 1)
    # one discriminator step in the warm-up, one after the first iteration
    assert fresh.trainer.discriminator.n_disc_updates == 2
    assert [a.iteration for a in fresh.trainer.agents] == [2, 2]
    assert fresh.num_timesteps == 2 * 2 * 16 * 8 + fresh.steps_per_iteration


@pytest.mark.parametrize("hidden_memory", [False, True])
def test_grounded_run_resumes_bit_identically(toy_data, tmp_path, hidden_memory):
    # with a hidden memory the simulators' memories and the particle filter's generator are in the checkpoint too
    from stable_baselines3.common.callbacks import BaseCallback

    class StopAt(BaseCallback):
        def _on_step(self):
            return self.model.num_timesteps < 2 * self.model.steps_per_iteration + 40

    kwargs = small_model_kwargs(**GROUNDED, bc_warmstart_epochs=1, hidden_memory=hidden_memory)
    full = DEMER(toy_data[0], toy.toy_transition, **kwargs)
    total = 4 * full.steps_per_iteration
    full.learn(total)
    cut = DEMER(toy_data[0], toy.toy_transition, **kwargs)
    cut.learn(total, checkpoint_dir=str(tmp_path), checkpoint_every=1, callback=StopAt())
    resumed = DEMER(toy_data[0], toy.toy_transition, **kwargs)
    resumed.learn(total, resume_from=str(tmp_path / "latest.zip"))
    assert resumed.num_timesteps == full.num_timesteps
    assert resumed.trainer.best_val_nll == full.trainer.best_val_nll
    th.testing.assert_close(all_params(resumed), all_params(full), rtol=0, atol=0)


def test_bad_likelihood_settings_are_refused():
    data = toy.generate_toy_data(10)[0]
    with pytest.raises(ValueError, match="likelihood_lr: expected a finite value >= 0, found -1"):
        DEMER(data, toy.toy_transition, likelihood_lr=-1)
    with pytest.raises(ValueError, match=r"val_fraction: expected a value in \[0, 1\), found 1.0"):
        DEMER(data, toy.toy_transition, val_fraction=1.0)
    with pytest.raises(ValueError, match="likelihood_samples: expected an integer >= 1, found 0"):
        DEMER(data, toy.toy_transition, likelihood_samples=0)


def test_experiments_pass_grounding_to_the_adversarial_methods_only(tmp_path):
    import json

    import train
    from sb3_demer.experiments import toy as toy_exp
    from sb3_demer.experiments.settings import grounding_kwargs

    cfg = toy_exp.make_config("tiny", likelihood_lr=1e-3, val_fraction=0.25)
    assert grounding_kwargs(cfg) == {"likelihood_lr": 1e-3, "val_fraction": 0.25}
    assert toy_exp.model_kwargs(cfg, "DEMER")["likelihood_lr"] == 1e-3
    assert "likelihood_lr" not in toy_exp.model_kwargs(cfg, "SUP")
    assert grounding_kwargs(toy_exp.make_config("tiny")) == {}  # the paper's algorithm by default
    with pytest.raises(ValueError, match=r"val_fraction: expected a value in \[0, 1\)"):
        toy_exp.make_config("tiny", val_fraction=1.5)
    assert train.main(["toy", "--preset", "tiny", "--method", "demer", "--iterations", "2", "--likelihood-lr", "1e-3",
                       "--likelihood-steps", "2", "--val-fraction", "0.2", "--bc-warmstart", "1", "--out",
                       str(tmp_path), "--run-name", "g", "--no-progress"]) == 0
    with open(tmp_path / "g" / "metrics.json") as f:
        config = json.load(f)["config"]
    assert (config["likelihood_lr"], config["likelihood_steps"], config["val_fraction"],
            config["bc_warmstart_epochs"]) == (1e-3, 2, 0.2, 1)
    saved = DEMER.load(tmp_path / "g" / "models" / "demer_seed0.zip", data=toy.generate_toy_data(200, seed=1234)[0],
                       transition=toy.toy_transition)
    assert saved.trainer.config.likelihood_lr == 1e-3 and saved.trainer.config.val_fraction == 0.2


def test_likelihood_only_ablation_makes_no_policy_gradient_update(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(**GROUNDED, adversarial_updates=False))
    critic = [p.detach().clone() for n, p in model.world.joint_policy.named_parameters() if "value" in n]
    model.learn(2 * model.steps_per_iteration)
    assert [a.iteration for a in model.trainer.agents] == [0, 0]  # no SB3 update
    after = [p for n, p in model.world.joint_policy.named_parameters() if "value" in n]
    assert all(th.equal(a, b) for a, b in zip(critic, after, strict=True))  # critics untouched, actors fitted
    assert model.trainer.likelihood.last["pi_hb"] < 2.0
    with pytest.raises(ValueError, match="adversarial_updates: False leaves nothing to train"):
        DEMER(toy_data[0], toy.toy_transition, adversarial_updates=False)
