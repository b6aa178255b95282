"""The driver experiment: its settings are checked up front and a tiny run writes every promised output."""

import json
import os
import re

import numpy as np
import pytest

from sb3_demer.experiments import driver as D
from sb3_demer.worlds import driver as W


def test_bad_settings_fail_before_anything_runs(tmp_path):
    with pytest.raises(ValueError, match="preset: expected one of"):
        D.make_config("huge")
    with pytest.raises(ValueError, match="methods: expected a subset"):
        D.make_config("tiny", methods=("DEMER", "MAIL", "BC"))
    with pytest.raises(ValueError, match="evaluators"):
        D.make_config("tiny", methods=("DEMER", "SUP"))
    with pytest.raises(ValueError, match="scale: expected > 0"):
        D.make_config("tiny", scale=0.0)
    with pytest.raises(ValueError, match="policy_timesteps: expected an integer >= 1"):
        D.make_config("tiny", policy_timesteps=0)
    with pytest.raises(ValueError, match="unknown driver setting"):
        D.make_config("tiny", n_seeds=3)


def test_logs_written_as_parquet_read_back_as_the_world_logged_them(tmp_path):
    cfg = D.make_config("tiny", out_dir=str(tmp_path))
    paths = D.write_logs(cfg, str(tmp_path))
    train, test = D.read_logs(paths["train"]), D.read_logs(paths["test"])
    run = D.log_world(cfg).rollout(None, "train", seed=cfg.data_seed)
    np.testing.assert_allclose(train.obs, run["obs"], rtol=1e-6)
    np.testing.assert_allclose(train.act_b, run["act_b"], rtol=1e-6)
    assert test.n_episodes == train.n_episodes and not np.allclose(test.act_b, train.act_b)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("driver")
    cfg = D.make_config("tiny", out_dir=str(out), run_name="tiny")
    run_dir = D.run_driver(cfg)
    with open(os.path.join(run_dir, "metrics.json")) as f:
        return run_dir, json.load(f)


def test_tiny_run_writes_models_policies_figures_and_tensorboard(tiny_run):
    run_dir, metrics = tiny_run
    for m in ("sup", "gail", "mail", "demer"):
        assert os.path.isfile(os.path.join(run_dir, "models", f"{m}_train.zip"))
        assert os.path.isfile(os.path.join(run_dir, "policies", f"{m}.zip"))
    for m in ("mail", "demer"):
        assert os.path.isfile(os.path.join(run_dir, "models", f"{m}_test.zip"))
    assert os.path.isfile(os.path.join(run_dir, "policies", "oracle.zip"))
    for fig in metrics["figures"]:
        assert os.path.getsize(os.path.join(run_dir, fig)) > 1000, fig
    tb_runs = os.listdir(os.path.join(run_dir, "tb"))
    assert any(r.startswith("DEMER_train") for r in tb_runs) and any(r.startswith("policy_oracle") for r in tb_runs)
    report = open(os.path.join(run_dir, "report.md")).read()
    assert "ΔFOs %" in report and "| Total |" in report and "Spearman vs true" in report
    assert "### Multi-step fidelity" in report
    dyn = metrics["fidelity"]["DEMER"]["dynamics"]
    assert set(dyn) == {"fos", "hours", "tdi"} and len(dyn["hours"]["autocorr_error"]) == 3


def test_tiny_run_measures_every_policy_in_every_world(tiny_run):
    _, metrics = tiny_run
    ev = metrics["evaluation"]
    policies = {"logged", "oracle", "SUP", "GAIL", "MAIL", "DEMER"}
    assert set(ev["true_returns"]) == policies
    assert {"EvalEnv-MAIL", "EvalEnv-DEMER"} <= set(ev["sim_returns"])
    for returns in ev["sim_returns"].values():
        assert set(returns) == policies and all(np.isfinite(v) for v in returns.values())
    assert all(-1.0 <= v <= 1.0 for v in ev["ranking_spearman"].values())
    assert set(ev["ab_test"]) == policies - {"logged"}
    for res in ev["ab_test"].values():
        assert set(res["cities"]) == {c.name for c in W.CITIES}
        assert res["total"]["fos"]["ci_low"] <= res["total"]["fos"]["delta_pct"] <= res["total"]["fos"]["ci_high"]
    # the oracle share is the simulator policy's true gain over the oracle's, when the oracle gains at all
    gain = ev["true_returns"]["oracle"] - ev["true_returns"]["logged"]
    for p, share in ev["oracle_share"].items():
        if gain > 0:
            assert share == pytest.approx((ev["true_returns"][p] - ev["true_returns"]["logged"]) / gain)
        else:
            assert share is None
    fid = metrics["fidelity"]
    assert set(fid) == {"SUP", "GAIL", "MAIL", "DEMER"}
    assert all(np.isfinite(r["log_likelihood"]["test"]["response"]) for r in fid.values())
    assert set(metrics["targets"]) >= {"best_test_log_likelihood", "trend_pearson_fos", "oracle_share"}


def test_tiny_run_measures_counterfactual_fidelity(tiny_run):
    run_dir, metrics = tiny_run
    cf = metrics["counterfactual"]
    assert set(cf["worlds"]) == {"SUP", "GAIL", "MAIL", "DEMER", "true world"}
    assert cf["offsets"] == {"0": [-4.0, -2.0, 0.0, 2.0, 4.0], "1": [-8.0, -4.0, 0.0, 4.0, 8.0]}
    for per_dim in cf["worlds"].values():
        for rows in per_dim.values():
            assert set(rows) == {"A", "B", "C", "all"}
            assert all(np.isfinite(r) for r in rows["all"]["reward"]) and len(rows["all"]["act_b"]) == 5
    assert cf["slopes"]["true world"]["1/all"]["error"] == 0.0
    errors = metrics["evaluation"]["return_errors"]
    assert set(errors) == set(metrics["evaluation"]["sim_returns"])
    assert all(e["mean_abs_relative_error"] >= 0 for e in errors.values())
    assert "dose_response.png" in metrics["figures"]
    assert "Counterfactual fidelity" in open(os.path.join(run_dir, "report.md")).read()


@pytest.mark.parametrize("argv, message", [
    (["driver", "--preset", "default"], "argument --preset: invalid choice: 'default'"),  # a toy preset
    (["driver", "--preset", "tiny", "--seed", "1", "2"], "unrecognized arguments: 2"),
    (["driver", "--preset", "tiny", "--timesteps", "100"], "unrecognized arguments: --timesteps"),
    (["driver", "--preset", "tiny", "--reward-form", "logit"], "unrecognized arguments: --reward-form"),
    (["toy", "--preset", "tiny", "--policy-timesteps", "5"], "unrecognized arguments: --policy-timesteps"),
    (["toy", "--preset", "tiny", "--iterations", "0"], "argument --iterations: expected an integer >= 1, found 0"),
    (["driver", "--preset", "tiny", "--ensemble", "1"], "ensemble_size: expected 0 \\(none\\) or at least 2"),
    (["driver", "--preset", "tiny", "--penalty-coefs", "1"], "penalty_coefs: the penalty weight is chosen"),
])
def test_cli_refuses_settings_with_a_usage_error(argv, message, capsys):
    import train

    with pytest.raises(SystemExit) as exit_info:
        train.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: train.py " + argv[0])
    assert re.search(message, err), err


def test_cli_refuses_an_unknown_task_and_abbreviated_flags(capsys):
    import train

    for argv, message in ((["refit", "x.parquet", "--act-a", "discount"], "task: expected one of toy, driver"),
                          (["fit", "x.parquet", "--act-a", "discount"], "episode, step, obs, act_b, transition, reward: "
                                                                        "required"),
                          (["toy", "--act-a", "1"], "unrecognized arguments: --act-a 1"),  # not --act-a-margin
                          (["driver", "--likelihood", "1"], "unrecognized arguments: --likelihood 1")):
        with pytest.raises(SystemExit) as exit_info:
            train.main(argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


def test_cli_help_is_per_task(capsys):
    import train

    for task, has, lacks in (("driver", "--policy-space", "--reward-form"), ("toy", "--reward-form", "--ensemble"),
                             ("fit", "--transition", "--preset")):
        with pytest.raises(SystemExit):
            train.main([task, "--help"])
        out = capsys.readouterr().out
        assert has in out and lacks not in out and "``" not in out


def test_cli_flags_are_derived_from_the_settings_and_help_imports_no_torch():
    import subprocess
    import sys

    import train
    from sb3_demer.experiments.settings import TRAINING_FIELDS
    from sb3_demer.options import cli_help, public_name

    parser = train.build_parser()
    for task in ("toy", "driver", "sessions", "recommender"):
        actions = {a.dest: a for a in parser.task_parsers[task]._actions}
        for cls, f in TRAINING_FIELDS:  # every training option is a flag, the configuration field's doc its help
            assert public_name(f) in actions, (task, f.name)
            assert cli_help(f.metadata["doc"]) in actions[public_name(f)].help, (task, f.name)
    # a flag parses into the settings (any case for a choice) and on into the method's constructor arguments
    args = parser.parse_args(["driver", "--disc-all-rollouts", "--algo", "ppo", "--policy-algo", "trpo", "--penalties",
                              "support", "--likelihood-only", "--no-progress"])
    out = train._overrides(args)
    assert (out["disc_all_rollouts"], out["algo"], out["policy_algo"], out["penalties"], out["trainer"],
            out["progress_bar"]) == (True, "PPO", "TRPO", ("support",), "likelihood", False)
    assert D.make_config("tiny", **out).penalties == ("support",)
    code = "import sys, train; train.build_parser(only=''); assert 'torch' not in sys.modules, 'torch imported'"
    done = subprocess.run([sys.executable, "-c", code], cwd=os.path.dirname(os.path.abspath(train.__file__)),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr

def test_pessimistic_policies_are_chosen_without_the_true_world_and_reported(tmp_path):
    # on the persistent variant of the world (its hidden pressure carries over from day to day)
    cfg = D.make_config("tiny", out_dir=str(tmp_path), run_name="pess", ensemble_size=2, penalty_coefs=(2.0,),
                        hidden="persistent")
    run_dir = D.run_driver(cfg)
    with open(os.path.join(run_dir, "metrics.json")) as f:
        metrics = json.load(f)
    assert metrics["config"]["hidden"] == "persistent"
    assert os.path.isfile(os.path.join(run_dir, "models", "demer_train_member1.zip"))
    assert os.path.isfile(os.path.join(run_dir, "models", "behaviour_support.zip"))  # fitted once, read by each job
    selection = metrics["penalty_selection"]
    assert set(selection) == {"SUP+ens", "DEMER+ens", "DEMER+disc", "DEMER+support", "SUP+behaviour",
                              "DEMER+behaviour"}
    for name, rec in selection.items():
        assert set(rec["candidates"]) == {"0", "2"}
        best = max(rec["candidates"], key=lambda c: rec["candidates"][c]["lower_bound"])
        assert rec["chosen_coef"] == float(best)
        assert name in metrics["evaluation"]["true_returns"] and name in metrics["evaluation"]["overrating"]
    assert set(metrics["counterfactual"]["uncertainty_ranking"]) == set(selection)
    report = open(os.path.join(run_dir, "report.md")).read()
    assert "## Pessimistic policies" in report and "## Targets (pessimism)" in report

    # the other policy space on the same worlds: no reconstruction is trained again
    free = D.make_config("tiny", out_dir=str(tmp_path), run_name="free", ensemble_size=2, penalty_coefs=(2.0,),
                         policy_space="free", worlds_from=run_dir, hidden="persistent")
    with open(os.path.join(D.run_driver(free), "metrics.json")) as f:
        timings = json.load(f)["timings"]
    assert not any(k.startswith(("recon", "member")) for k in timings) and "policy:oracle:test" in timings
    with pytest.raises(ValueError, match="worlds_from: .* other world settings: ensemble_size 2 \\(this run 3\\)"):
        D.make_config("tiny", ensemble_size=3, worlds_from=run_dir, hidden="persistent")
    with pytest.raises(ValueError, match="other world settings: hidden 'persistent' \\(this run 'daily'\\)"):
        D.make_config("tiny", ensemble_size=2, worlds_from=run_dir)


def test_pessimism_settings_are_checked_up_front():
    with pytest.raises(ValueError, match="ensemble_size: expected 0 \\(none\\) or at least 2 members, found 1"):
        D.make_config("tiny", ensemble_size=1)
    with pytest.raises(ValueError, match="penalty_coefs: the penalty weight is chosen on the ensemble"):
        D.make_config("tiny", penalty_coefs=(1.0,))
    with pytest.raises(ValueError, match="penalties: expected a subset"):
        D.make_config("tiny", ensemble_size=2, penalties=("variance",))
    with pytest.raises(ValueError, match="ensemble_methods: expected a subset of methods"):
        D.make_config("tiny", methods=("MAIL", "DEMER"), ensemble_size=2)
    with pytest.raises(ValueError, match="worlds_from: expected a finished driver run folder"):
        D.make_config("tiny", worlds_from="/nonexistent")


def test_experiment_settings_take_the_components_options_with_their_docs_not_copies():
    import dataclasses

    from sb3_demer.config import AdversarialConfig, DiscriminatorConfig, MethodOptions, WorldConfig
    from sb3_demer.experiments import recommender, sessions, toy
    from sb3_demer.options import public_name

    components = {public_name(f): f for cls in (AdversarialConfig, WorldConfig, DiscriminatorConfig, MethodOptions)
                  for f in dataclasses.fields(cls)}
    components["disc_learning_rate"] = next(f for f in dataclasses.fields(DiscriminatorConfig)
                                            if f.name == "learning_rate")
    for cls in (toy.ToyConfig, D.DriverConfig, sessions.SessionsConfig, recommender.RecommenderConfig):
        for f in dataclasses.fields(cls):
            # a component's option in an experiment: its doc, derived (an experiment's seed is its own: it seeds the
            # reconstructions, the policies and the evaluations)
            if f.name in components and f.name != "seed":
                assert f.metadata["doc"] == components[f.name].metadata["doc"], (cls.__name__, f.name)
