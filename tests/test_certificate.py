"""The confounding test on logs and the certificate that decides whether a candidate policy may replace the logged one.

Small synthetic logs whose truth is known (:mod:`sb3_demer.worlds.typed`): a response that follows the action
(``b = a + noise``), logged by a policy that explores around 0 from the observation alone, or by one that reads a
hidden per-episode type that also drives the response while the action does little or nothing (confounded).
"""

import numpy as np
import pytest

from sb3_demer import TrajectoryDataset
from sb3_demer.certificate import Certificate, Certifier, logged_rewards
from sb3_demer.confounding import confounding_test, fit_behaviour
from sb3_demer.worlds import recommender as R
from sb3_demer.worlds.typed import persistence, reward, transition, typed_logs

N, T = 300, 6


def logs(confounded: bool, seed: int = 0, effect: float = 0.0) -> TrajectoryDataset:
    """``T``-step episodes: ``b = a + noise`` (unconfounded) or ``b = h + effect a + noise`` with ``a = h + noise``
    (confounded: the action looks more effective than it is because it was aimed at the hidden ``h``)."""
    return typed_logs(N, T, confounded, effect, seed)[0]


class ActionFollows:
    """A world whose response is ``a + bias`` (the truth of the unconfounded logs when ``bias = 0``)."""

    def __init__(self, bias: float = 0.0) -> None:
        self.bias, self.rng = bias, np.random.default_rng(1)

    def __call__(self, obs, act_a):
        return act_a + self.bias + self.rng.normal(0.0, 0.3, act_a.shape)


def quick_behaviour(seed: int):
    """A model of the unconfounded logs' policy (Gaussian noise around 0), fitted in a second."""
    from sb3_demer.uncertainty import BehaviourSupport

    return BehaviourSupport.fit(logs(confounded=False, seed=seed), n_epochs=20, batch_size=512, seed=seed)


def constant(value: float):
    return lambda obs: np.full((obs.shape[0], 1), value, np.float32)


@pytest.fixture(scope="module")
def clean():
    return logs(confounded=False, seed=1)


@pytest.fixture(scope="module")
def clean_certifier(clean):
    return Certifier(clean, ActionFollows(), reward, transition, seed=0)


def test_the_test_finds_an_action_that_was_aimed_at_the_hidden_state():
    result = confounding_test(logs(confounded=True), n_draws=20)
    assert result.confounded and result.z > 5 and result.explained > 0.05
    assert "beyond the observation" in str(result)


def test_the_test_passes_logs_whose_policy_read_the_observation_only():
    results = [confounding_test(logs(confounded=False, seed=s), n_draws=20, behaviour=quick_behaviour(s), seed=s)
               for s in range(5)]
    assert sum(r.confounded for r in results) <= 1  # a 1% test: one false alarm in five is already unlikely
    assert not any(r.deterministic for r in results) and np.median([r.p_value for r in results]) > 0.1


def test_the_test_reports_a_deterministic_logged_policy():
    from sb3_demer.worlds.toy import generate_toy_data

    result = confounding_test(generate_toy_data(300, seed=0)[0])
    assert result.deterministic and not result.confounded
    assert "function of the observation" in str(result)


def test_averaging_the_test_over_splits_makes_its_z_move_less_with_the_seed_and_keeps_clean_logs_clean():
    data = logs(confounded=True)
    behaviour = fit_behaviour(data, 0)  # held fixed: what moves is the split (and the null draws)
    one = [confounding_test(data, n_draws=20, behaviour=behaviour, seed=s) for s in range(6)]
    five = [confounding_test(data, n_draws=20, behaviour=behaviour, seed=s, n_splits=5) for s in range(6)]
    assert all(t.confounded for t in one + five) and all(t.n_splits == 5 for t in five)
    assert np.std([t.z for t in five]) < 0.6 * np.std([t.z for t in one])
    assert abs(np.mean([t.z for t in five]) - np.mean([t.z for t in one])) < 2 * np.std([t.z for t in one])
    assert "5 splits" in str(five[0]) and "splits" not in str(one[0])
    clean = [confounding_test(logs(confounded=False, seed=s), n_draws=20, behaviour=quick_behaviour(s), seed=s,
                              n_splits=3) for s in range(5)]
    assert sum(t.confounded for t in clean) <= 1 and np.median([t.p_value for t in clean]) > 0.1  # still a 1% test
    with pytest.raises(ValueError, match="n_splits: expected a whole number"):
        confounding_test(data, n_splits=0)


def test_the_recommender_confounding_knob_is_detected_at_full_strength_only_when_on():
    def data(c):
        run = R.RecommenderWorld(300, 30, c, seed=0).rollout(None, "train", 0)
        return TrajectoryDataset.from_arrays(run["obs"], run["act_a"], run["act_b"])

    assert confounding_test(data(1.0), n_draws=20).confounded
    assert not confounding_test(data(0.0), n_draws=20).confounded


def test_a_supported_improvement_is_certified_and_a_loss_is_not(clean_certifier):
    good = clean_certifier(constant(0.3))  # in truth 0.3 per step over the logged 0
    assert isinstance(good, Certificate) and good.deploy
    assert good.certified_value == pytest.approx(0.3 * T, abs=0.25)
    assert good.certified_value > good.logged_value["ci_high"]
    worse = clean_certifier(constant(-0.3))
    assert not worse.deploy and worse.certified_value < worse.logged_value["mean"]
    assert worse.choose("candidate", "production") == "production" and good.choose("candidate", "x") == "candidate"


def test_the_best_of_several_candidates_is_chosen_on_bounds_corrected_for_how_many_were_compared(clean_certifier,
                                                                                                 clean):
    from scipy.stats import norm

    from sb3_demer.certificate import interval

    x = np.random.default_rng(0).normal(1.0, 2.0, 400)
    wide, usual = interval(x, 1 - 0.05 / 10), interval(x)
    assert wide["mean"] == usual["mean"] and usual["ci_high"] - usual["mean"] == pytest.approx(1.96 * 2.0 / 20, rel=0.1)
    assert (wide["mean"] - wide["ci_low"]) / (usual["mean"] - usual["ci_low"]) == pytest.approx(
        norm.ppf(1 - 0.025 / 10) / 1.96, rel=1e-9)
    world = ActionFollows()
    certifier = Certifier(clean, world, reward, transition, confounding=clean_certifier.confounding,
                          behaviour=clean_certifier.behaviour, seed=0)
    certs = []
    for compared in (1, 10):
        world.rng = np.random.default_rng(7)  # the same draws of the world's noise for both
        certs.append(certifier(constant(0.3), compared=compared))
    one, of_ten = certs
    margin = [c.worlds[0]["pessimistic"] - c.worlds[0]["replayed"] - c.worlds[0]["improvement"] for c in certs]
    assert margin[1] == pytest.approx(margin[0] * norm.ppf(1 - 0.025 / 10) / 1.96, rel=1e-9)
    assert "Bonferroni over 10 candidates" in of_ten.reason and "Bonferroni" not in one.reason
    chosen, certs = clean_certifier.best({"small": constant(0.1), "large": constant(0.3), "loss": constant(-0.3)})
    assert chosen == "large" and list(certs) == ["small", "large", "loss"]
    assert certs["large"].deploy and not certs["loss"].deploy
    assert all("Bonferroni over 3 candidates" in c.reason for c in certs.values())
    assert clean_certifier.best({"loss": constant(-0.3), "worse": constant(-0.6)})[0] is None
    with pytest.raises(ValueError, match="compared: expected a whole number"):
        clean_certifier(constant(0.3), compared=0)
    with pytest.raises(ValueError, match="candidates: expected at least one"):
        clean_certifier.best({})


class Favours(ActionFollows):
    """A world wrong where one policy acts: ``a + noise``, plus 1 wherever the action is within 0.05 of ``at`` (the
    error a policy search in it would find)."""

    def __init__(self, at: float) -> None:
        super().__init__()
        self.at = at

    def __call__(self, obs, act_a):
        return super().__call__(obs, act_a) + (np.abs(act_a - self.at) < 0.05)


def test_a_candidate_is_not_judged_by_the_world_it_was_trained_in(clean_certifier, clean):
    worlds = [Favours(-0.2), ActionFollows()]  # the candidate below was "trained" in world 0, which overrates it
    certifier = Certifier(clean, worlds, reward, transition, confounding=clean_certifier.confounding,
                          behaviour=clean_certifier.behaviour, seed=0)
    loss = constant(-0.2)  # in truth 0.2 a step below the logged policy
    alone = Certifier(clean, worlds[0], reward, transition, confounding=clean_certifier.confounding,
                      behaviour=clean_certifier.behaviour, seed=0)(loss)
    assert alone.deploy  # its own world certifies it
    judged = certifier(loss, trained_in=0)
    assert not judged.deploy and [row["world"] for row in judged.worlds] == [1]
    nobody = certifier(loss, trained_in=[0, 1])
    assert not nobody.deploy and nobody.certified_value is None
    assert "only the world(s) it was trained in" in nobody.reason
    chosen, certs = certifier.best({"loss": loss, "gain": constant(0.3)}, trained_in={"loss": 0, "gain": 1})
    assert chosen == "gain" and [row["world"] for row in certs["gain"].worlds] == [0]
    with pytest.raises(ValueError, match="trained_in: expected indices of the certifier's 2 world"):
        certifier(loss, trained_in=2)
    with pytest.raises(ValueError, match="trained_in: expected names of candidates"):
        certifier.best({"loss": loss}, trained_in={"other": 0})


def test_an_action_the_logs_never_showed_earns_the_floor(clean_certifier, clean):
    far = clean_certifier(constant(5.0))  # ten logged spreads away: the world's 5 per step is not believed
    assert not far.deploy
    assert far.worlds[0]["promised"] > 4.0 * T and far.worlds[0]["unsupported"] == 1.0
    floor = logged_rewards(clean, reward)[clean.mask].min()
    assert far.worlds[0]["pessimistic"] == pytest.approx(floor * T)


def test_the_baseline_cap_credits_an_unsupported_step_with_the_logged_mean_at_most(clean_certifier, clean):
    capped = Certifier(clean, ActionFollows(), reward, transition, unsupported="logged_mean",
                       confounding=clean_certifier.confounding, behaviour=clean_certifier.behaviour, seed=0)
    far = capped(constant(5.0))
    logged_mean = logged_rewards(clean, reward).sum(0) / clean.mask.sum(0)
    assert far.worlds[0]["pessimistic"] == pytest.approx(logged_mean.sum(), abs=1e-6)
    assert not far.deploy  # no credit for an improvement the logs never showed
    worse = capped(constant(-5.0))  # the world's own (lower) reward is kept where it is below the cap
    assert worse.worlds[0]["pessimistic"] < -4.0 * T
    with pytest.raises(ValueError, match="unsupported: expected one of"):
        Certifier(clean, ActionFollows(), reward, transition, unsupported="mean")


def test_a_world_that_overrates_the_logs_pays_for_it(clean):
    fair = Certifier(clean, ActionFollows(), reward, transition, seed=0)
    rosy = Certifier(clean, ActionFollows(bias=0.5), reward, transition, confounding=fair.confounding,
                     behaviour=fair.behaviour, seed=0)
    assert rosy.optimism[0] == pytest.approx(0.5 * T, abs=0.2)
    cert = rosy(constant(0.3))
    assert cert.worlds[0]["promised"] > fair(constant(0.3)).worlds[0]["promised"] + 2.0
    assert cert.certified_value == pytest.approx(fair(constant(0.3)).certified_value, abs=0.3)


def test_confounded_logs_certify_nothing_whatever_the_world_promises():
    data = logs(confounded=True)
    cert = Certifier(data, ActionFollows(), reward, transition, seed=0)(constant(1.0))
    assert not cert.deploy and cert.certified_value is None
    assert cert.confounding["confounded"] and "no change can be certified" in cert.reason


@pytest.fixture(scope="module")
def deconfounded():
    """Confounded logs whose action does have an effect (``b = h + 0.5 a + noise``, ``a = h + noise``) and a
    deconfounding world with an episode latent fitted to them (seconds)."""
    from sb3_demer import DEMER

    data = logs(confounded=True, effect=0.5)
    world = DEMER(data, transition, deconfound=True, hidden_memory=True, episode_latent=2, hidden_dim=2,
                  net_arch=[32, 32], trainer="likelihood", seed=0).learn(400 * data.n_steps)
    return data, world


def test_a_deconfounding_world_writes_logs_with_the_logged_policys_targeting(deconfounded):
    from sb3_demer.episodes import simulate_logged

    data, world = deconfounded

    real, sim = persistence(data), persistence(simulate_logged(world.world, data, transition, seed=0))
    assert real > 0.25 and sim > 0.6 * real  # the hidden state that the logged policy aimed at persists
    assert np.allclose(simulate_logged(world.world, data, transition, seed=3).act_b,
                       simulate_logged(world.world, data, transition, seed=3).act_b)


def test_on_confounded_logs_only_a_world_that_accounts_for_the_confounding_judges(deconfounded):
    data, world = deconfounded
    certifier = Certifier(data, [world, ActionFollows()], reward, transition, seed=0, on_confounded="check")
    passed = [c["passed"] for c in certifier.checks]
    assert passed == [True, False] and "not a deconfounding world" in certifier.checks[1]["reason"]
    truth = {1.5: 0.5 * 1.5 * T, 0.0: 0.0, -1.5: -0.5 * 1.5 * T}  # each constant's true gain over the logged policy
    certs = {v: certifier(constant(v)) for v in truth}
    assert certs[1.5].deploy and 0.5 * truth[1.5] < certs[1.5].worlds[0]["improvement"] < truth[1.5] + 0.5
    assert not certs[0.0].deploy and not certs[-1.5].deploy
    assert len(certs[1.5].worlds) == 1 and "1 of 2 world(s) account for it" in certs[1.5].reason
    # the confounded world alone: nothing passes, nothing is certified, and the reason says why
    alone = Certifier(data, ActionFollows(), reward, transition, seed=0, on_confounded="check",
                      confounding=certifier.confounding)(constant(1.5))
    assert not alone.deploy and alone.certified_value is None and "no world accounts for it" in alone.reason


def test_the_counterfactual_certificate_judges_each_logged_user_under_both_policies(deconfounded):
    data, world = deconfounded
    certifier = Certifier(data, [world, ActionFollows()], reward, transition, seed=0, on_confounded="counterfactual")
    passed = [c["passed"] for c in certifier.checks]
    assert passed == [True, False] and "no logged user to infer" in certifier.checks[1]["reason"]
    assert "paired by episode" in certifier.checks[0]["reason"] and certifier.users[0].noise.shape == (N, 2)
    logged = logged_rewards(data, reward).sum(1)
    assert abs(certifier.replayed[0].mean() - logged.mean()) < 0.3  # the logged actions replayed on their users
    assert np.corrcoef(certifier.replayed[0], logged)[0, 1] > 0.5  # each user's own: pinned, not drawn at random
    truth = {1.5: 0.5 * 1.5 * T, 0.0: 0.0, -1.5: -0.5 * 1.5 * T}
    certs = {v: certifier(constant(v)) for v in truth}
    assert certs[1.5].deploy and 0.5 * truth[1.5] < certs[1.5].worlds[0]["improvement"] < truth[1.5] + 0.5
    assert not certs[0.0].deploy and not certs[-1.5].deploy


def test_a_world_whose_mean_matches_through_a_few_runaway_episodes_fails_the_check(deconfounded, monkeypatch):
    import sb3_demer.certificate as C
    from sb3_demer.certificate import interval, logged_process_check

    data, world = deconfounded
    test = confounding_test(data, seed=0)
    logged = interval(logged_rewards(data, reward).sum(1))

    def check(sim):  # the world's own logs replaced by ``sim``
        monkeypatch.setattr(C, "simulate_logged", lambda *args, **kwargs: sim)
        return logged_process_check(world, data, test, logged, reward, transition, seed=0)

    itself = check(data)
    assert itself["passed"] and itself["ks"] == 0.0  # the logs themselves account for the logs
    assert itself["parts"] is None  # how it fails is said with the aimed actions found on the logs

    # the same mean: most episodes fall short by 0.8 of the returns' spread, and one in twenty runs away by 15.2
    sd = float(logged_rewards(data, reward).sum(1).std())
    shift = sd * np.where(np.arange(data.n_episodes) % 20 == 0, 15.2, -0.8)[:, None, None] / data.horizon
    runaway = TrajectoryDataset.from_arrays(data.obs, data.act_a, (data.act_b + shift).astype(np.float32))
    result = check(runaway)
    assert abs(result["value"]["mean"] - logged["mean"]) < 1e-3 and "against the logged" in result["reason"]
    assert " (within " in result["reason"]  # the mean passes: the distribution is what fails
    assert not result["passed"] and result["ks_p"] < 0.01 and "otherwise than the logged episodes" in result["reason"]


def test_the_check_says_how_often_the_simulated_logged_policy_aims_and_what_aiming_earns(deconfounded, monkeypatch):
    import sb3_demer.certificate as C
    from sb3_demer.aimed import find_aimed_actions
    from sb3_demer.certificate import interval, logged_process_check

    data, world = deconfounded
    test, found = confounding_test(data, seed=0), find_aimed_actions(data, seed=0)
    logged = interval(logged_rewards(data, reward).sum(1))

    def parts(sim):
        monkeypatch.setattr(C, "simulate_logged", lambda *args, **kwargs: sim)
        result = logged_process_check(world, data, test, logged, reward, transition, seed=0, aimed=found)
        return result["parts"], result["reason"]

    fresh = logs(confounded=True, effect=0.5, seed=5)  # more logs of the same process
    same, reason = parts(fresh)
    real, own = same["logs"], same["simulated"]
    assert 0.05 < real["aimed_share"] < 0.95 and abs(own["aimed_share"] - real["aimed_share"]) < 0.03
    assert f"{100 * own['aimed_share']:.1f}% of its steps look aimed (the logs: {100 * real['aimed_share']:.1f}%)" \
        in reason
    # the aimed steps' responses one lower: the same aiming, earning one less there and the same elsewhere
    aimed = found.aimed(fresh)
    lower = TrajectoryDataset.from_arrays(fresh.obs, fresh.act_a, (fresh.act_b - aimed[..., None]).astype(np.float32))
    less = parts(lower)[0]["simulated"]
    assert less["aimed_share"] == pytest.approx(own["aimed_share"])
    assert less["aimed_reward"] == pytest.approx(own["aimed_reward"] - 1.0, abs=1e-5)
    assert less["other_reward"] == pytest.approx(own["other_reward"])


def test_a_world_whose_replays_match_only_through_errors_that_cancel_fails_the_check(deconfounded, monkeypatch):
    import sb3_demer.evaluation.metrics as M
    from sb3_demer.certificate import interval, logged_users_check

    data, world = deconfounded
    logged = interval(logged_rewards(data, reward).sum(1))
    aimed = (data.act_a[..., 0] > 0.0) & data.mask  # a split of the steps, both parts in most episodes

    def check(replay, **kwargs):  # the world's replays of the logged actions replaced by ``replay``
        monkeypatch.setattr(M, "simulate_open_loop", lambda *args, **kw: replay)
        return logged_users_check(world, data, logged, reward, transition, seed=0, **kwargs)

    same = check(data, aimed=aimed)
    assert same["passed"] and all(p["gap"] == 0.0 and p["passed"] for p in same["parts"].values())
    assert same["parts"]["aimed"]["steps"] == int(aimed.sum()) and "at the aimed steps" in same["reason"]
    # 0.5 too little at every aimed step and as much too much over the episode's other steps (each return unchanged),
    # with the noise of a replay
    n_aimed, n_other = aimed.sum(1, keepdims=True), (data.mask & ~aimed).sum(1, keepdims=True)
    both = (n_aimed > 0) & (n_other > 0)
    shift = np.where(aimed, -0.5, 0.5 * n_aimed / np.maximum(n_other, 1)) * both
    shift = shift + np.random.default_rng(0).normal(0.0, 0.2, shift.shape) * data.mask
    cancel = TrajectoryDataset.from_arrays(data.obs, data.act_a, (data.act_b + shift[..., None]).astype(np.float32))
    result = check(cancel, aimed=aimed)
    assert result["ks_p"] > 0.5 and " (within " in result["reason"]  # the returns match...
    parts = result["parts"]  # ...and each kind of step is off
    assert parts["aimed"]["gap"] < -0.5 and parts["unaimed"]["gap"] > 0.5 and not result["passed"]
    assert "beyond" in result["reason"].split("per episode")[1]
    with pytest.raises(ValueError, match="aimed: expected one flag per logged step"):
        check(data, aimed=aimed[:, :-1])
    found = check(data)  # the aimed steps found on the logs themselves: more than the 1% that aim at nothing
    assert found["passed"] and found["parts"]["aimed"]["steps"] > 0.03 * data.mask.sum()


class RunsAway(ActionFollows):
    """``b = a + noise``, except that a user whose last response was above 1 responds one more than that: a loop the
    logs never show, which carries a candidate that keeps it going to states beyond the logged range."""

    def __call__(self, obs, act_a):
        last = obs[:, 1:2]
        return np.where(last > 1.0, last + 1.0, super().__call__(obs, act_a)).astype(np.float32)


@pytest.mark.parametrize("region", ["neighbours", "box"])
def test_a_world_that_carries_the_candidate_where_the_logs_never_were_vouches_for_nothing_there(clean_certifier, clean,
                                                                                               region):
    kwargs = {"confounding": clean_certifier.confounding, "behaviour": clean_certifier.behaviour, "seed": 0,
              "state_region": region}
    assert Certifier(clean, RunsAway(), reward, transition, **kwargs).states is None  # clean logs: the action's support
    trusting = Certifier(clean, RunsAway(), reward, transition, state_support="never", **kwargs)(constant(0.8))
    bounded = Certifier(clean, RunsAway(), reward, transition, state_support="always", **kwargs)(constant(0.8))
    never, always = trusting.worlds[0], bounded.worlds[0]
    assert never["outside_states"] == 0.0 and never["promised"] > 2.0 * 0.8 * T  # the loop pays: twice the truth
    assert always["promised"] == pytest.approx(never["promised"])
    assert always["outside_states"] > 0.2 and always["unsupported"] >= always["outside_states"]
    assert always["unsupported"] > never["unsupported"] + 0.05  # states the action's support alone let through
    assert bounded.certified_value < trusting.certified_value - 1.0
    assert "in states outside the logs" in bounded.reason
    with pytest.raises(ValueError, match="state_support: expected one of"):
        Certifier(clean, ActionFollows(), reward, transition, state_support="sometimes", **kwargs)
    with pytest.raises(ValueError, match="state_region: expected one of"):
        Certifier(clean, ActionFollows(), reward, transition, **{**kwargs, "state_region": "hull"})


def test_bad_settings_are_named(clean):
    with pytest.raises(ValueError, match="on_confounded: expected one of"):
        Certifier(clean, ActionFollows(), reward, transition, on_confounded="trust")
    with pytest.raises(ValueError, match="support_quantile"):
        Certifier(clean, ActionFollows(), reward, transition, support_quantile=1.5)
    with pytest.raises(ValueError, match="worlds: expected at least one"):
        Certifier(clean, [], reward, transition)
    with pytest.raises(ValueError, match="confounding_splits: expected a whole number >= 1, found 0"):
        Certifier(clean, ActionFollows(), reward, transition, confounding_splits=0)
    with pytest.raises(ValueError, match="alpha"):
        confounding_test(clean, alpha=0.0)


def test_train_platform_policy_certifies_logs_and_saves_the_verdict(clean_certifier, clean, tmp_path):
    from sb3_demer.platform import PlatformPolicy, train_platform_policy
    from sb3_demer.reconstructed_env import ReconstructedVecEnv

    class World(ActionFollows):  # the true response with the logs' statistics: a simulator SB3 can train in
        spec = clean.spec()

        def predict_action_b(self, obs, act_a, deterministic=True, generator=None):
            return self(obs, act_a)

    venv = ReconstructedVecEnv(World(), transition, reward, 8, seed=0)
    policy = train_platform_policy(venv, "PPO", 256, seed=0, algo_kwargs={"n_steps": 16},
                                   certify=clean_certifier)
    assert set(policy.certificate) >= {"deploy", "reason", "certified_value", "logged_value", "worlds"}
    policy.save(tmp_path / "p.zip")
    assert PlatformPolicy.load(tmp_path / "p.zip").certificate == policy.certificate


def test_the_typed_worlds_exact_likelihood_prefers_the_true_effect():
    from sb3_demer.worlds.typed import exact_log_likelihood

    data = logs(confounded=True, effect=0.5, seed=4)
    ll = {e: exact_log_likelihood(data, e) for e in (0.0, 0.5, 1.0)}
    assert ll[0.5] > ll[0.0] + 0.05 and ll[0.5] > ll[1.0] + 0.05
    assert persistence(data) > 0.25 and abs(persistence(logs(confounded=False, seed=4))) < 0.1


def test_the_state_test_can_read_only_the_columns_a_network_of_the_world_reads(clean_certifier, clean, monkeypatch):
    import sb3_demer.certificate as C

    kwargs = {"confounding": clean_certifier.confounding, "behaviour": clean_certifier.behaviour, "seed": 0,
              "state_support": "always"}
    every = Certifier(clean, RunsAway(), reward, transition, **kwargs)(constant(0.8)).worlds[0]
    with pytest.raises(ValueError, match="state_columns='network': world 0 does not say which columns"):
        Certifier(clean, RunsAway(), reward, transition, state_columns="network", **kwargs)
    with pytest.raises(ValueError, match="state_columns: expected one of"):
        Certifier(clean, RunsAway(), reward, transition, state_columns="linear", **kwargs)
    # a world that would read the runaway column (the last response) linearly: past the logs there it states a law
    monkeypatch.setattr(C, "network_columns", lambda world: np.array([True, False]))
    read = Certifier(clean, RunsAway(), reward, transition, state_columns="network", **kwargs)
    assert read.supports[0] is not read.support and read.supports[0].states is not None
    cert = read(constant(0.8))
    narrow = cert.worlds[0]
    assert every["outside_states"] > 0.2 and narrow["outside_states"] < 0.02
    assert every["trusted"] == 0.0  # where the state test reads every column, nothing is trusted past the logs
    assert narrow["trusted"] == pytest.approx(every["outside_states"] - narrow["outside_states"], abs=0.02)
    assert f"{100 * narrow['trusted']:.1f}% past the logs only in columns a world reads linearly" in cert.reason
    assert narrow["pessimistic"] > every["pessimistic"] + 1.0
    monkeypatch.setattr(C, "network_columns", lambda world: np.array([False, False]))  # no network reads any
    assert Certifier(clean, RunsAway(), reward, transition, state_columns="network", **kwargs).supports[0].states is None
