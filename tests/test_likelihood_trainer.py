"""The likelihood trainer (``trainer="likelihood"``): DEMER's networks fitted by maximum marginal likelihood of the
logs, no simulation; held-out selection, early stop, TensorBoard, save/load and exact resume."""

import numpy as np
import pytest
import torch as th
from conftest import StopAtEpoch, small_model_kwargs
from stable_baselines3.common.callbacks import BaseCallback
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_demer import DEMER, MAIL, LikelihoodConfig
from sb3_demer.training import LikelihoodTrainer
from sb3_demer.training.likelihood import marginal_nll, normalised_steps
from sb3_demer.worlds import toy

LIK = {"net_arch": [16, 16], "seed": 0, "trainer": "likelihood"}


def _params(model):
    nets = [model.world.joint_policy, model.world.platform_policy]
    return th.cat([p.detach().flatten() for net in nets if net is not None for p in net.parameters()])


def test_it_raises_the_marginal_likelihood_of_both_agents_without_simulating(toy_data, tmp_path):
    train = toy_data[0]
    model = DEMER(train, toy.toy_transition, tensorboard_log=str(tmp_path),
                  likelihood_kwargs={"batch_size": 64, "learning_rate": 1e-2}, **LIK)
    trainer = model.trainer
    assert isinstance(trainer, LikelihoodTrainer) and set(trainer.policies) == {"pi_hb", "pi_a"}
    assert not hasattr(trainer, "agents") and not hasattr(trainer, "discriminator")  # nothing simulated
    steps = tuple(th.as_tensor(x) for x in normalised_steps(model.spec, train))
    gen = lambda: th.Generator().manual_seed(5)  # noqa: E731
    before_b = marginal_nll(model.world.joint_policy, "hb", *steps, model.hidden_dim, 32, gen()).item()
    before_a = marginal_nll(model.world.platform_policy, "a", *steps, 0, 1).item()
    model.learn(8 * train.n_steps)
    after_b = marginal_nll(model.world.joint_policy, "hb", *steps, model.hidden_dim, 32, gen()).item()
    after_a = marginal_nll(model.world.platform_policy, "a", *steps, 0, 1).item()
    assert after_b < before_b - 0.5 and after_a < before_a - 0.5
    # total_timesteps counts logged samples: whole epochs over the training split (the held-out part excluded)
    assert model.num_timesteps == trainer.n_epochs_trained * model.steps_per_iteration
    assert model.steps_per_iteration < train.n_steps and model.num_timesteps >= 8 * train.n_steps
    assert model.best_val_nll == pytest.approx(trainer._val_nll("pi_hb"))  # the kept iterate is the best one
    ea = EventAccumulator(str(tmp_path / "DEMER_1"))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    for name in ("pi_hb", "pi_a"):
        assert {f"likelihood/{name}_train_nll", f"likelihood/{name}_val_nll"} <= tags
    vals = [e.value for e in ea.Scalars("likelihood/pi_hb_val_nll")]
    assert len(vals) == trainer.n_epochs_trained and min(vals) == pytest.approx(model.best_val_nll)


def test_each_network_stops_on_its_own_patience_and_keeps_its_best_parameters(toy_data):
    class Record(BaseCallback):
        def _on_step(self):
            run = self.locals["run"]
            self.rows = [*getattr(self, "rows", []), (dict(run["stale"]), dict(run["best_val"]))]
            return True

    rec = Record()
    model = DEMER(toy_data[0], toy.toy_transition, likelihood_kwargs={"patience": 1, "learning_rate": 0.05}, **LIK)
    model.learn(10_000 * toy_data[0].n_steps, callback=rec)  # the budget is not what stops it
    final_stale, final_best = rec.rows[-1]
    assert all(s >= 1 for s in final_stale.values())
    assert model.trainer.n_epochs_trained < 10_000
    assert final_best["pi_hb"] == pytest.approx(model.trainer._val_nll("pi_hb"))
    assert final_best["pi_a"] == pytest.approx(model.trainer._val_nll("pi_a"))


@pytest.mark.parametrize("hidden_memory, posterior", [(False, False), (True, False), (True, True)])
def test_save_load_and_resume_are_exact(toy_data, tmp_path, hidden_memory, posterior):
    train = toy_data[0]
    kwargs = {**LIK, "hidden_memory": hidden_memory, "likelihood_kwargs": {"patience": 50, "posterior": posterior}}
    budget = 6 * train.n_steps
    full = DEMER(train, toy.toy_transition, **kwargs).learn(budget)
    cut = DEMER(train, toy.toy_transition, **kwargs)
    cut.learn(budget, checkpoint_dir=str(tmp_path), checkpoint_every=1, callback=StopAtEpoch(3))
    assert cut.trainer.n_epochs_trained == 3
    resumed = DEMER(train, toy.toy_transition, **kwargs)
    resumed.learn(1, resume_from=tmp_path / "latest.zip")  # the checkpoint's target, from epoch 3
    assert resumed.num_timesteps == full.num_timesteps and resumed.best_val_nll == full.best_val_nll
    th.testing.assert_close(_params(resumed), _params(full), rtol=0, atol=0)

    full.save(tmp_path / "world.zip")
    back = DEMER.load(tmp_path / "world.zip", data=train, transition=toy.toy_transition)
    obs, act_a, act_b = toy_data[1].flat()
    score = (lambda m: m.sequence_log_prob_b(toy_data[1])) if hidden_memory else (  # noqa: E731
        lambda m: m.log_prob_b(obs, act_a, act_b))
    assert np.array_equal(score(back), score(full))
    assert np.array_equal(back.predict_action_a(obs), full.predict_action_a(obs))
    assert isinstance(back.trainer, LikelihoodTrainer) and back.trainer.config == full.likelihood_config
    assert back.trainer.num_timesteps == full.num_timesteps
    other = DEMER(train, toy.toy_transition, **{**kwargs, "likelihood_kwargs": {"patience": 3, "posterior": posterior}})
    with pytest.raises(ValueError, match=r"other settings \['patience'\]"):
        other.learn(1, resume_from=tmp_path / "latest.zip")


def test_mail_and_the_rebuilt_world_host_a_platform_policy(toy_data):
    from stable_baselines3 import PPO

    model = MAIL(toy_data[0], toy.toy_transition, **LIK)
    assert model.hidden_dim == 0 and set(model.trainer.policies) == {"pi_hb", "pi_a"}
    model.learn(2 * toy_data[0].n_steps)
    venv = model.make_vec_env(8, lambda o, a, b: b[:, 0], seed=0)
    PPO("MlpPolicy", venv, n_steps=16, batch_size=32, seed=0).learn(128)


def test_bad_settings_are_refused_before_training(toy_data):
    train = toy_data[0]
    with pytest.raises(ValueError, match="trainer: expected one of"):
        DEMER(train, toy.toy_transition, trainer="mle")
    with pytest.raises(ValueError, match="likelihood_kwargs: settings of the likelihood trainer"):
        DEMER(train, toy.toy_transition, likelihood_kwargs={"patience": 3})
    with pytest.raises(ValueError, match="patience: expected an integer >= 1"):
        DEMER(train, toy.toy_transition, likelihood_kwargs={"patience": 0}, **LIK)
    with pytest.raises(ValueError, match="LikelihoodConfig: unknown setting"):
        DEMER(train, toy.toy_transition, likelihood_kwargs={"epochs": 3}, **LIK)
    with pytest.raises(ValueError, match="posterior: a learned posterior proposes the hidden action's draws; it needs "
                                         "a hidden confounder, found hidden_dim=0"):
        MAIL(train, toy.toy_transition, likelihood_kwargs={"posterior": True}, **LIK)
    with pytest.raises(ValueError, match=r"val_fraction: expected a value in \(0, 1\)"):
        LikelihoodConfig(val_fraction=1.0)
    model = DEMER(train, toy.toy_transition, **LIK)
    with pytest.raises(ValueError, match="pretrain_bc: a world trained by maximum likelihood"):
        model.pretrain_bc(1)
    with pytest.raises(ValueError, match="penalty: 'discriminator' needs an adversarial world"):
        model.discriminator_score()


# ------------------------------------------------------------------------------------------ the deconfounding world
def _recommender_logs(n_users=30, horizon=5, confounding=0.5):
    """Click logs of the confounded recommender (``MultiBinary`` clicks) and its transition."""
    from sb3_demer import TrajectoryDataset
    from sb3_demer.worlds import recommender as R

    frame = R.RecommenderWorld(n_users, horizon, confounding, seed=0).generate_logs("train", seed=0)
    data = TrajectoryDataset.from_dataframe(frame, episode="session_id", step="step", obs=list(R.OBS_NAMES),
                                            act_a=list(R.ACT_A_NAMES), act_b=list(R.ACT_B_NAMES))
    return data, R.RecommenderTransition(horizon)


def test_the_deconfounding_world_draws_the_hidden_state_before_the_platform_and_pi_a_reads_it():
    data, transition = _recommender_logs()
    model = DEMER(data, transition, deconfound=True, hidden_memory=True, **LIK)
    joint, platform = model.world.joint_policy, model.world.platform_policy
    assert platform.observation_space.shape == (data.dims[0] + model.hidden_dim,)  # <o_A, a_H>
    # pi_h never reads a_A: the same noise and memory give the same hidden action whatever the platform did
    n, d_obs, width = 7, data.dims[0], model.spec.act_a_width
    gen = th.Generator().manual_seed(0)
    obs, mem, eps = th.randn(n, d_obs, generator=gen), th.randn(n, model.hidden_dim + 1, generator=gen), \
        th.randn(n, model.hidden_dim, generator=gen)
    h = [joint.mlp_extractor.hidden_action(th.cat([obs, th.randn(n, width, generator=gen), mem, eps], 1))
         for _ in range(2)]
    th.testing.assert_close(h[0], h[1])
    with pytest.raises(ValueError, match="deconfound: a deconfounding world is fitted to whole logged episodes"):
        DEMER(data, transition, deconfound=True, hidden_memory=True)
    with pytest.raises(ValueError, match="deconfound: .* needs hidden_memory=True"):
        DEMER(data, transition, deconfound=True, **LIK)


def test_the_joint_filter_weighs_particles_by_both_logged_actions_by_hand():
    from sb3_demer.training.likelihood import filtered_log_likelihood, normalised_episodes
    from wrappers.common import agent_actions

    data, transition = _recommender_logs(n_users=4, horizon=1)
    model = DEMER(data, transition, deconfound=True, hidden_memory=True, **LIK)
    joint, platform = model.world.joint_policy, model.world.platform_policy
    ep = normalised_episodes(model.spec, data)
    s = 5
    got = {c: filtered_log_likelihood(joint, ep, s, th.Generator().manual_seed(3), platform, conditional=c)[:, 0]
           for c in (False, True)}
    # by hand, with the same noise: one step, S particles from the zero memory
    eps = th.randn(s, 4, model.hidden_dim, generator=th.Generator().manual_seed(3))
    rows = []
    for k in range(s):
        feats = th.cat([ep.obs[:, 0], ep.act_a[:, 0], th.zeros(4, model.hidden_dim + 1), eps[k]], 1)
        latent, hidden = joint.mlp_extractor.actor_and_hidden(feats)
        lb = joint._get_action_dist_from_latent(latent).log_prob(agent_actions(joint.action_space, ep.act_b[:, 0]))
        la = platform.get_distribution(th.cat([ep.obs[:, 0], hidden], 1)).log_prob(ep.act_a[:, 0])
        rows.append((la, lb))
    la, lb = (th.stack(x) for x in zip(*rows, strict=True))
    lme = lambda x: th.logsumexp(x, 0) - np.log(s)  # noqa: E731
    th.testing.assert_close(got[False], lme(la + lb))
    th.testing.assert_close(got[True], lme(la + lb) - lme(la))
    assert th.all(got[True] <= 0.0)  # a probability of binary clicks


def test_a_deconfounding_world_trains_saves_loads_and_hosts_a_platform_policy(tmp_path):
    data, transition = _recommender_logs()
    model = DEMER(data, transition, deconfound=True, hidden_memory=True, **LIK).learn(4 * data.n_steps)
    assert set(model.trainer.policies) == {"pi_hb"}  # pi_a is fitted inside the joint likelihood
    model.save(tmp_path / "dc.zip")
    back = DEMER.load(tmp_path / "dc.zip", transition=transition)
    assert back.world.config.deconfound
    ll = back.sequence_log_prob_b(data)
    assert np.array_equal(ll, model.sequence_log_prob_b(data)) and np.all(ll[data.mask] <= 0)
    obs, act_a, _ = data.flat()
    assert back.predict_action_a(obs).shape == act_a.shape and np.isfinite(back.log_prob_a(obs, act_a)).all()
    venv = back.make_vec_env(4, lambda o, a, b: b.sum(axis=1).astype(float), seed=0)
    venv.reset()
    _, rewards, _, _ = venv.step(np.zeros((4, act_a.shape[1]), np.float32))
    assert rewards.shape == (4,) and np.all((rewards >= 0) & (rewards <= act_a.shape[1]))


def test_a_proposal_that_is_the_prior_changes_nothing_and_a_learned_one_estimates_the_same_likelihood():
    from torch import nn

    from sb3_demer.training.likelihood import filtered_log_likelihood, normalised_episodes
    from sb3_demer.training.posterior import HiddenPosterior

    data, transition = _recommender_logs(n_users=6, horizon=3)
    model = DEMER(data, transition, hidden_memory=True, **LIK)
    joint, ep = model.world.joint_policy, normalised_episodes(model.spec, data)
    ext = joint.mlp_extractor

    class Prior(nn.Module):  # q = pi_h: the bootstrap filter again
        def forward(self, obs_act, act_b, memory):
            return ext.confounder.gaussian(ext.hidden_context(th.cat([obs_act, memory], dim=1)))

    class Wider(Prior):  # shifted and wider than the prior: importance weights of finite variance
        def forward(self, obs_act, act_b, memory):
            mean, log_std = super().forward(obs_act, act_b, memory)
            return mean + 0.3, log_std + 0.5

    run = lambda q, s=7: filtered_log_likelihood(joint, ep, s, th.Generator().manual_seed(1), proposal=q)  # noqa: E731
    with th.no_grad():
        th.testing.assert_close(run(Prior()), run(None))
        # another proposal estimates the same first-step likelihood (before any resampling), many particles
        a, b = run(None, 20000)[:, 0], run(Wider(), 20000)[:, 0]
        assert th.allclose(a, b, atol=0.02), (a, b)
        q = HiddenPosterior(ext.obs_act_dim, model.spec.act_b_width, ext.memory_dim, model.hidden_dim, [8], nn.Tanh)
        assert th.isfinite(run(q)).all() and (run(q) <= 0).all()  # binary clicks: log-probabilities


def test_without_a_memory_a_proposal_that_is_the_prior_changes_nothing_and_another_estimates_the_same_likelihood(
        toy_data):
    from torch import nn

    model = DEMER(toy_data[0], toy.toy_transition, **LIK)
    joint = model.world.joint_policy
    ext = joint.mlp_extractor
    obs, act_a, act_b = (th.as_tensor(x[:64]) for x in normalised_steps(model.spec, toy_data[0]))

    class Prior(nn.Module):  # q = pi_h: the plain Monte-Carlo average again
        def forward(self, obs_act, act_b, memory):
            return ext.confounder.gaussian(ext.hidden_context(obs_act))

    class Wider(Prior):  # shifted and wider than the prior: importance weights of finite variance
        def forward(self, obs_act, act_b, memory):
            mean, log_std = super().forward(obs_act, act_b, memory)
            return mean + 0.3, log_std + 0.5

    run = lambda q, s=7: marginal_nll(joint, "hb", obs, act_a, act_b, model.hidden_dim, s,  # noqa: E731
                                      th.Generator().manual_seed(1), q)
    with th.no_grad():
        th.testing.assert_close(run(Prior()), run(None))
        assert abs(run(None, 20000).item() - run(Wider(), 20000).item()) < 0.02
    # trained with the learned posterior (the importance-weighted bound), saved with the trainer's state
    model = DEMER(toy_data[0], toy.toy_transition, **{**LIK, "likelihood_kwargs": {"posterior": True}})
    assert model.trainer._proposal is not None and model.trainer._proposal.net[0].in_features == \
        ext.obs_act_dim + model.spec.act_b_width
    before = model.trainer._val_nll("pi_hb")
    model.learn(3 * toy_data[0].n_steps)
    assert model.best_val_nll < before


def test_an_episode_latent_keeps_the_first_steps_hidden_action_in_its_dimensions_only():
    data, transition = _recommender_logs()
    model = DEMER(data, transition, deconfound=True, hidden_memory=True, episode_latent=3, **LIK)
    ext, hid, width = model.world.joint_policy.mlp_extractor, model.hidden_dim, data.dims[0] + model.spec.act_a_width
    assert hid == 5  # the kept dimensions 0-2, the others drawn at every step
    gen = th.Generator().manual_seed(0)
    x, before = th.randn(6, width, generator=gen), th.randn(6, hid, generator=gen)
    later = th.cat([before, th.ones(6, 1)], 1)  # the memory after a first step
    draws = [ext.hidden_action(th.cat([th.randn(6, width, generator=gen), later, th.randn(6, hid, generator=gen)], 1))
             for _ in range(2)]  # whatever the observation and the noise
    for h in draws:
        th.testing.assert_close(h[:, :3], before[:, :3])
    assert not th.allclose(draws[0][:, 3:], draws[1][:, 3:])
    first = [ext.hidden_action(th.cat([x, th.zeros(6, hid + 1), th.randn(6, hid, generator=gen)], 1)) for _ in range(2)]
    assert not th.allclose(first[0][:, :3], first[1][:, :3])  # drawn from pi_h at the first step
    # along logged episodes, sampled: the first step's draw (its mean is reported there) stays for the episode
    _, hidden = model.world.predict_episodes(data, deterministic=False, generator=th.Generator().manual_seed(1))
    later = data.mask[:, 1:]
    kept = hidden[:, 1:, :3]
    assert np.allclose(kept[later], np.repeat(hidden[:, 1:2, :3], data.horizon - 1, 1)[later])
    assert hidden[:, 1, :3].std(0).min() > 1e-3 and hidden[:, 1:, 3:][later].std(0).min() > 1e-3
    with pytest.raises(ValueError, match="episode_latent: .* needs hidden_memory=True"):
        DEMER(data, transition, episode_latent=2, **LIK)
    with pytest.raises(ValueError, match="episode_latent: expected at most hidden_dim = 5"):
        DEMER(data, transition, hidden_memory=True, episode_latent=6, **LIK)
