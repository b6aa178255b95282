"""A world whose hidden state is one of K types kept for the episode (``WorldConfig.hidden_types``)."""

import numpy as np
import pytest
import torch as th

from sb3_demer import DEMER, MAIL, SUP
from sb3_demer.evaluation.metrics import episode_outcomes
from sb3_demer.policies import HiddenTypes
from sb3_demer.training.likelihood import filtered_log_likelihood, normalised_episodes
from sb3_demer.training.types import episode_summaries, kmeans
from sb3_demer.worlds.typed import reward, transition, typed_logs

TYPES = {"trainer": "likelihood", "hidden_memory": True, "deconfound": True, "net_arch": [16, 16], "seed": 0}
KEPT = {**TYPES, "episode_latent": True}


def test_the_noise_draws_each_type_with_its_probability_and_zero_noise_the_most_probable():
    th.manual_seed(0)
    pi_h = HiddenTypes(3, 4, [8], th.nn.Tanh)
    context = th.randn(2, 3)
    probs = pi_h.log_probs(context).exp()
    eps = th.randn(20_000, 2, 4, generator=th.Generator().manual_seed(1))
    drawn = pi_h(context, eps)
    assert drawn.shape == (20_000, 2, 4) and th.all(drawn.sum(-1) == 1)
    assert th.allclose(drawn.mean(0), probs, atol=0.015)
    mode = pi_h(context, th.zeros(2, 4))
    assert th.equal(mode.argmax(-1), probs.argmax(-1))
    with pytest.raises(ValueError, match="hidden_types: expected at least 2 types"):
        HiddenTypes(3, 1, [8], th.nn.Tanh)


@pytest.mark.parametrize("kept", [True, False])
def test_the_likelihood_is_the_sum_over_the_types_paths(kept):
    """Kept: a sum over the types of whole episodes; a chain: over every path of types (2 types, 3 steps)."""
    import itertools

    data, _ = typed_logs(12, 3, True, 0.5, seed=0)
    model = DEMER(data, transition, hidden_types=2, **(KEPT if kept else TYPES))
    policy, platform = model.world.joint_policy, model.world.platform_policy
    ep = normalised_episodes(model.spec, data)
    ext, n, eye = policy.mlp_extractor, ep.obs.shape[0], th.eye(2)
    with th.no_grad():
        steps = filtered_log_likelihood(policy, ep, 64, th.Generator().manual_seed(0), platform)
        paths = []
        for path in itertools.product(range(2), repeat=1 if kept else ep.obs.shape[1]):
            total, memory = th.zeros(n), th.zeros(n, policy.memory_dim)
            for t in range(ep.obs.shape[1]):
                k = path[0] if kept else path[t]
                code = eye[k].expand(n, 2)
                if t == 0 or not kept:  # pi_h's probability of the type given the observation and the previous one
                    context = ext.hidden_context(th.cat([ep.obs[:, t], ep.act_a[:, t], memory], 1))
                    total = total + ext.confounder.log_probs(context)[:, k]
                obs_act = th.cat([ep.obs[:, t], ep.act_a[:, t]], 1)
                total = total + policy._get_action_dist_from_latent(ext.actor_given_hidden(obs_act, code)).log_prob(
                    ep.act_b[:, t]) + platform.get_distribution(th.cat([ep.obs[:, t], code], 1)).log_prob(
                    ep.act_a[:, t])
                memory = policy.memory_of(code)
            paths.append(total)
    th.testing.assert_close(steps.sum(1), th.logsumexp(th.stack(paths), 0), rtol=1e-5, atol=1e-4)


def test_a_world_of_types_credits_the_action_with_its_effect_where_the_logged_policy_aimed_at_the_type():
    """Logs whose policy aims at a type of -1 or 1 (``a = h + noise``, ``b = h + 0.5 a + noise``): a model of the
    response given the action sees a slope of about 1.3; a world of two types kept for the episode finds 0.5."""
    data, types = typed_logs(200, 6, True, 0.5, seed=0, binary=True)
    ep = normalised_episodes(DEMER(data, transition, hidden_types=2, **KEPT).spec, data)
    labels = kmeans(episode_summaries(ep), 2, th.Generator().manual_seed(0)).numpy()
    assert max(np.mean(labels == (types > 0)), np.mean(labels != (types > 0))) > 0.95  # the clusters are the types

    def slope(model):
        returns = {v: episode_outcomes(model, lambda o, v=v: np.full((o.shape[0], 1), v, np.float32), reward,
                                       data.obs[:, 0], data.lengths, transition, seed=0)["returns"].mean()
                   for v in (1.0, -1.0)}
        return (returns[1.0] - returns[-1.0]) / (2 * data.horizon)

    world = DEMER(data, transition, hidden_types=2, **KEPT).learn(60 * data.n_steps)
    sup = SUP(data, transition, net_arch=[16, 16], seed=0).learn(30 * data.n_steps)
    assert slope(sup) > 1.1
    assert abs(slope(world) - 0.5) < 0.3
    prior = world.world.joint_policy.mlp_extractor.confounder.log_probs(th.zeros(1, 2 + 3)).exp()
    assert prior.max() < 0.8  # both types kept
    # in simulation each episode keeps one type, a one-hot code
    _, hidden = world.world.predict_episodes(data, deterministic=False, generator=th.Generator().manual_seed(1))
    assert np.all(np.sort(hidden[data.mask], 1) == [0.0, 1.0])
    chain = DEMER(data, transition, hidden_types=2, **TYPES).learn(60 * data.n_steps)  # the type may change
    assert slope(chain) < slope(sup) - 0.3  # on these logs it removes less of the bias than the kept type
    _, path = chain.world.predict_episodes(data, deterministic=False, generator=th.Generator().manual_seed(1))
    switches = (path[:, 2:, 0] != path[:, 1:-1, 0])[data.mask[:, 2:]]
    assert switches.mean() < 0.1  # it learned that the types persist
    later = data.mask[:, 1:]  # (the first step reports the most probable type; its draw is kept from then on)
    assert np.all(hidden[:, 1:][later] == np.repeat(hidden[:, 1:2], data.horizon - 1, 1)[later])
    assert 0.2 < hidden[:, 1, 0].mean() < 0.8


def test_a_saved_world_of_types_loads_with_the_same_likelihood(tmp_path):
    data, _ = typed_logs(30, 4, True, 0.5, seed=0)
    model = DEMER(data, transition, hidden_types=3, likelihood_kwargs={"type_init_epochs": 2}, **TYPES)
    model.learn(3 * data.n_steps)
    model.save(tmp_path / "types.zip")
    loaded = DEMER.load(tmp_path / "types.zip", transition=transition)
    assert loaded.world.config.hidden_types == 3 and loaded.hidden_dim == 3
    np.testing.assert_allclose(loaded.sequence_log_prob_b(data, seed=0), model.sequence_log_prob_b(data, seed=0))


def test_bad_settings_of_hidden_types_are_refused_with_the_field_named():
    data, _ = typed_logs(10, 3, True, 0.5, seed=0)
    base = {k: v for k, v in TYPES.items() if k != "hidden_memory"}
    with pytest.raises(ValueError, match="hidden_types: .* needs hidden_memory=True"):
        DEMER(data, transition, hidden_types=3, **{**base, "deconfound": False})
    with pytest.raises(ValueError, match="hidden_dim: .* expected hidden_dim = hidden_types = 3, found 2"):
        DEMER(data, transition, hidden_types=3, hidden_dim=2, **KEPT)
    with pytest.raises(ValueError, match="hidden_types: expected 0 .* or at least 2 types, found 1"):
        DEMER(data, transition, hidden_types=1, **TYPES)
    with pytest.raises(ValueError, match="episode_latent: the type is kept whole or not at all"):
        DEMER(data, transition, hidden_types=3, episode_latent=1, **TYPES)
    with pytest.raises(ValueError, match="posterior: .* hidden_types=3"):
        DEMER(data, transition, hidden_types=3, likelihood_kwargs={"posterior": True}, **TYPES)
    with pytest.raises(ValueError, match="hidden_types: the likelihood sums over the types"):
        DEMER(data, transition, hidden_types=3, hidden_memory=True, trainer="adversarial", seed=0)
    with pytest.raises(ValueError, match="hidden_types: the types start from a clustering .* at least 12"):
        DEMER(data, transition, hidden_types=12, **TYPES)
    with pytest.raises(ValueError, match="hidden_types: MAIL has no hidden confounder"):
        MAIL(data, transition, hidden_types=3)


def test_a_chain_of_types_that_evolves_by_itself_reads_its_previous_type_alone(tmp_path):
    """``hidden_transition="exogenous"``: pi_h's type probabilities do not move with the observation or the platform's
    action (which a simulated policy controls), they move with the previous type; the setting survives save and load."""
    data, _ = typed_logs(20, 3, True, 0.5, seed=0)
    own = DEMER(data, transition, hidden_types=3, hidden_transition="exogenous", **TYPES)
    observed = DEMER(data, transition, hidden_types=3, **TYPES)
    gen = th.Generator().manual_seed(0)
    obs_act = th.randn(2, own.world.joint_policy.mlp_extractor.obs_act_dim, generator=gen)
    for model, moves_with_obs in ((own, False), (observed, True)):
        policy = model.world.joint_policy
        ext = policy.mlp_extractor
        memory = policy.memory_of(th.eye(3)[[0, 0]])
        probs = ext.confounder.log_probs(ext.hidden_context(th.cat([obs_act, memory], 1))).exp()
        assert th.allclose(probs[0], probs[1]) is not moves_with_obs  # two observations, the same previous type
        other = policy.memory_of(th.eye(3)[[1, 1]])
        moved = ext.confounder.log_probs(ext.hidden_context(th.cat([obs_act, other], 1))).exp()
        assert not th.allclose(moved[0], probs[0], atol=1e-4)  # another previous type, another next type's law
    own.learn(data.n_steps)
    own.save(tmp_path / "own.zip")
    loaded = DEMER.load(tmp_path / "own.zip", transition=transition)
    assert loaded.world.config.hidden_transition == "exogenous" and loaded.world.joint_policy.mlp_extractor.hidden_own
    np.testing.assert_allclose(loaded.sequence_log_prob_b(data, seed=0), own.sequence_log_prob_b(data, seed=0))
    with pytest.raises(ValueError, match="hidden_transition: .* expected hidden_memory=True, found hidden_memory=Fal"):
        DEMER(data, transition, hidden_transition="exogenous", trainer="likelihood", seed=0)
    with pytest.raises(ValueError, match="hidden_transition: expected one of"):
        DEMER(data, transition, hidden_types=3, hidden_transition="steered", **TYPES)
