import json
import os

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_demer import DEMER, MAIL, METHODS
from sb3_demer.evaluation.toy import affine_fit
from sb3_demer.experiments import toy as toy_exp
from sb3_demer.worlds import toy


def test_rules_on_known_states():
    # tw=7, r=1, v=9: a_p = (10 - 9) * 1 = 1; a_h = clip((8 - 9 - 0.5) * 1, -1, 0) = -1; a_d = -1 + 1 - 1 = -1
    obs = np.array([[7.0, 1.0, 9.0], [5.0, 1.2, 11.0], [3.0, 0.8, 9.5]], np.float32)
    a_p = toy.pi_p(obs[:, 0], obs[:, 1], obs[:, 2])
    np.testing.assert_allclose(a_p, [1.0, 0.0, 0.8 * 0.5 * 3 / 7], rtol=1e-6)
    a_h, a_d = toy.true_response(obs, a_p[:, None].astype(np.float32))
    np.testing.assert_allclose(a_h[:, 0], [-1.0, -1.0, 0.8 * (8 - 9.5 - a_p[2] / 2) * 3 / 7], rtol=1e-6)
    np.testing.assert_allclose(a_d[:, 0], [-1.0, 1.0 + 0.0 - 1.0, a_p[2] + a_h[2, 0]], rtol=1e-6)
    nxt = toy.toy_transition(obs, a_p[:, None], a_d)
    np.testing.assert_allclose(nxt[:, 0], [1, 6, 4])
    np.testing.assert_allclose(nxt[:, 2], obs[:, 2] + a_d[:, 0])


def test_logged_data_hides_the_confounder():
    data, hidden = toy.generate_toy_data(50, seed=0)
    assert data.dims == (3, 1, 1) and data.horizon == 8 and hidden.shape == (50, 8, 1)
    obs = data.obs
    r_expected = 1 - 0.5 * (obs[:, 0, 2] - 9) / 1.2
    np.testing.assert_allclose(obs[:, 0, 1], r_expected, rtol=1e-5)
    np.testing.assert_allclose(obs[:, :, 0], np.tile([1, 2, 3, 4, 5, 6, 7, 1], (50, 1)))
    # the response is the rule with the hidden action: a_d = dV + a_p + a_h
    np.testing.assert_allclose(data.act_b[..., 0], toy.delta_v(obs[..., 0]) + data.act_a[..., 0] + hidden[..., 0],
                               atol=1e-5)
    assert (hidden < -1e-3).mean() > 0.2  # the confounder matters in the data


def test_true_world_env_passes_checkers():
    env = toy.ToyWorldEnv()
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)


def test_affine_fit_recovers_an_affine_map():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(100, 1))
    y = -3.0 * x[:, 0] + 2.0
    fitted, r, mae = affine_fit(x, y)
    np.testing.assert_allclose(fitted, y, atol=1e-9)
    assert r == pytest.approx(1.0) and mae == pytest.approx(0.0, abs=1e-9)


def test_tiny_experiment_end_to_end(tmp_path):
    cfg = toy_exp.make_config("tiny", out_dir=str(tmp_path), run_name="run")
    run_dir = toy_exp.run_toy(cfg)
    with open(os.path.join(run_dir, "metrics.json")) as f:
        m = json.load(f)
    assert set(m) >= {"config", "runs", "aggregate", "demer_vs_mail", "targets", "figures"}
    assert set(m["runs"]) == {"DEMER", "MAIL", "GAIL", "SUP"}
    for method in ("DEMER", "MAIL", "GAIL", "SUP"):
        run = m["runs"][method]["0"]
        final, untrained = run["final"], run["untrained"]
        assert np.isfinite(final["pi_d_error"])
        if method != "GAIL":  # 4 tiny GAIL iterations do not reliably improve the one-step error yet
            assert final["pi_d_error"] < untrained["pi_d_error"], method
        if method in ("DEMER", "MAIL"):
            assert set(final["rollout_v_error"]) == {"learned", "const_0", "const_0.5", "const_1", "uniform"}
            assert final["pi_p_error"] < untrained["pi_p_error"]
        else:  # no platform policy is learned: only counterfactual programs are rolled out
            assert set(final["rollout_v_error"]) == {"const_0", "const_0.5", "const_1", "uniform"}
            assert "pi_p_error" not in final
        assert len(run["curve"]) >= 2 and run["curve"][0]["timesteps"] == 0 and run["curve"][0]["seconds"] == 0
        assert 0 < run["curve"][-1]["seconds"] <= run["train_seconds"]
        agg = m["aggregate"][method]
        assert {"mean", "std", "n"} <= set(agg["pi_d_error"])
    assert "hidden_corr" in m["runs"]["DEMER"]["0"]["final"] and "hidden_corr" not in m["runs"]["MAIL"]["0"]["final"]
    assert -1.0 <= m["runs"]["DEMER"]["0"]["final"]["hidden_spearman"] <= 1.0
    assert set(m["targets"]) == {"pi_p_error", "pi_d_error", "hidden_abs_corr"}
    demer_final = m["runs"]["DEMER"]["0"]["final"]
    assert demer_final["hidden_abs_corr"] == pytest.approx(abs(demer_final["hidden_corr"]))
    assert set(m["fidelity"]) == {"DEMER", "MAIL", "GAIL", "SUP"}
    assert "| GAIL |" in (tmp_path / "run" / "report.md").read_text()
    for name in ("pi_p.png", "pi_h.png", "pi_d.png", "policy_maps.png", "learning_curves.png",
                 "distribution_a_d.png", "distribution_error_a_d.png"):
        assert os.path.getsize(os.path.join(run_dir, name)) > 1000
    assert os.listdir(os.path.join(run_dir, "tb"))
    demer = DEMER.load(os.path.join(run_dir, "models", "demer_seed0.zip"))
    mail = MAIL.load(os.path.join(run_dir, "models", "mail_seed0.zip"))
    raw = np.array([[3.0, 1.0, 9.0]], np.float32)  # public API in the raw (tw, r, v) layout
    assert demer.predict_action_a(raw).shape == (1, 1) and mail.predict_action_b(raw, np.ones((1, 1))).shape == (1, 1)
    assert "pi_p_error" in toy_exp.summary_table(m)


def test_train_cli_smoke(tmp_path, capsys):
    import train

    # two methods in two worker processes: the parallel path
    assert train.main(["toy", "--preset", "tiny", "--method", "demer", "sup", "--iterations", "1", "--workers", "2",
                       "--out", str(tmp_path), "--run-name", "cli", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "run folder" in out and "tensorboard --logdir" in out
    assert os.path.exists(tmp_path / "cli" / "models" / "demer_seed0.zip")
    assert os.path.exists(tmp_path / "cli" / "models" / "sup_seed0.zip")
    with pytest.raises(SystemExit):
        train.main(["--help"])
    with pytest.raises(SystemExit):
        train.main(["--preset", "huge"])
    with pytest.raises(ValueError, match="preset: expected one of"):
        toy_exp.make_config("huge")


@pytest.mark.parametrize("field, value, match", [
    ("iterations", 0, "iterations: expected an integer >= 1, found 0"),
    ("n_envs", -3, "n_envs: expected an integer >= 1, found -3"),
    ("sub_sampling_factor", 0, "sub_sampling_factor: expected an integer >= 1, found 0"),
    ("disc_learning_rate", 0.0, "disc_learning_rate: expected > 0, found 0.0"),
    ("seeds", (), "seeds: expected at least one seed"),
    ("act_b_margin", -0.1, "act_b_margin: expected a finite value >= 0, found -0.1"),
    ("reward_form", "log", "reward_form: expected one of \\('softplus', 'logit'\\), found 'log'"),
])
def test_bad_settings_are_refused_before_training(field, value, match):
    with pytest.raises(ValueError, match=match):
        toy_exp.make_config("tiny", **{field: value})


def test_training_settings_reach_the_constructors_and_user_kwargs_win():
    cfg = toy_exp.make_config("tiny", sub_sampling_factor=4, disc_learning_rate=5e-4, reward_form="logit",
                              model_kwargs={"agent_kwargs": {"target_kl": 0.02}})
    kw = toy_exp.model_kwargs(cfg, "DEMER")
    assert kw["agent_kwargs"] == {"sub_sampling_factor": 4, "target_kl": 0.02}
    assert kw["disc_kwargs"] == {"learning_rate": 5e-4, "reward_form": "logit"}
    assert cfg.model_kwargs == {"agent_kwargs": {"target_kl": 0.02}}  # the user's dict is not modified
    mine = toy_exp.make_config("tiny", model_kwargs={"agent_kwargs": {"sub_sampling_factor": 2}})
    assert toy_exp.model_kwargs(mine, "MAIL")["agent_kwargs"] == {"sub_sampling_factor": 2}
    # PPO has no Fisher-vector products and SUP no agents: neither gets TRPO's setting
    assert "agent_kwargs" not in toy_exp.model_kwargs(toy_exp.make_config("tiny", algo="PPO"), "DEMER")
    assert toy_exp.model_kwargs(cfg, "SUP") == {"act_b_margin": 0.1}  # no algorithm, agents or discriminator
    model = METHODS["DEMER"](*_tiny_data(), **{**toy_exp.model_kwargs(cfg, "DEMER"), "n_envs": 4})
    assert [a.algo.sub_sampling_factor for a in model.trainer.agents] == [4, 4]
    assert model.trainer.discriminator.optimizer.param_groups[0]["lr"] == 5e-4
    assert model.trainer.discriminator.config.reward_form == "logit"
    defaults = toy_exp.model_kwargs(toy_exp.make_config("default"), "DEMER")
    assert defaults["agent_kwargs"] == {"sub_sampling_factor": 4}
    assert defaults["disc_kwargs"] == {"learning_rate": 1e-3, "reward_form": "softplus"}  # the library's defaults


def _tiny_data():
    data, _ = toy.generate_toy_data(20, seed=0)
    return data, toy.toy_transition


def test_cli_passes_the_discriminator_and_trpo_settings(tmp_path):
    import train

    assert train.main(["toy", "--preset", "tiny", "--method", "demer", "--iterations", "1", "--reward-form", "logit",
                       "--disc-lr", "5e-4", "--sub-sampling-factor", "2", "--act-b-margin", "0", "--out", str(tmp_path),
                       "--run-name", "r",
                       "--no-progress"]) == 0
    with open(tmp_path / "r" / "metrics.json") as f:
        config = json.load(f)["config"]
    assert (config["reward_form"], config["disc_learning_rate"], config["sub_sampling_factor"],
            config["act_b_margin"]) == ("logit", 5e-4, 2, 0.0)
    model = DEMER.load(str(tmp_path / "r" / "models" / "demer_seed0.zip"), data=_tiny_data()[0],
                       transition=toy.toy_transition)
    assert model.trainer.disc_config.reward_form == "logit" and model.world.config.act_b_margin == 0.0
