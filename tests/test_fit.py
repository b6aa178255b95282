"""``train.py fit``: the user's own logs in one command, the recipes it names, and its usage errors."""

import os
import shutil

import numpy as np
import pandas as pd
import pytest

import train
from sb3_demer.fit import FitConfig
from sb3_demer.platform import PlatformPolicy
from sb3_demer.recipes import RECIPES, get_recipe

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLES = os.path.join(ROOT, "examples")
TINY = ["--epochs", "3", "--policy-timesteps", "512", "--members", "2", "--no-progress"]
FLAGS = ["--episode", "customer_id", "--step", "day", "--obs", "loyalty", "last_spend", "--act-a", "discount",
         "--act-b", "spend"]


def callables(transition="shop_transition", reward="shop_reward"):
    model = os.path.join(EXAMPLES, "shop_model.py")
    return ["--transition", f"{model}:{transition}", "--reward", f"{model}:{reward}"]


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    code = train.main(["fit", "--config", os.path.join(EXAMPLES, "shop.toml"), "--out", str(out), "--run-name", "r",
                       *TINY])
    return code, out / "r"


def test_fit_on_the_example_writes_every_file_it_promises(fitted, capsys):
    code, run = fitted
    assert code == 0
    for name in ("ensemble.zip", "policy.zip", "report.md", "metrics.json", "config.toml", "policy_values.png",
                 "fidelity/report.md", "fidelity/distribution_spend.png"):
        assert (run / name).is_file(), name
    assert any(files for _, _, files in os.walk(run / "tb"))
    report = (run / "report.md").read_text()
    assert "Is the new policy recommended over the logged one?" in report and "held-out" in report
    import json

    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["certificate"]["deploy"] in (True, False) and len(metrics["values"]) == 2
    assert metrics["recipe"]["name"] == "recommended"


def test_the_policy_loads_and_sb3_evaluates_it(fitted):
    from stable_baselines3.common.evaluation import evaluate_policy

    from sb3_demer.ensemble import Ensemble

    _, run = fitted
    policy = PlatformPolicy.load(run / "policy.zip")
    assert policy.certificate is not None and "reason" in policy.certificate
    import importlib.util

    spec = importlib.util.spec_from_file_location("shop_model", os.path.join(EXAMPLES, "shop_model.py"))
    shop = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(shop)
    world = Ensemble.load(run / "ensemble.zip", transition=shop.shop_transition)
    env = world.make_env(shop.shop_reward)
    mean, _ = evaluate_policy(policy, env, n_eval_episodes=2)
    assert np.isfinite(mean)


def test_the_written_configuration_reruns_the_same_job(fitted):
    _, run = fitted
    again = FitConfig.from_toml(str(run / "config.toml"))
    first = FitConfig.from_toml(os.path.join(EXAMPLES, "shop.toml"), {"epochs": 3, "policy_timesteps": 512,
                                                                        "members": 2, "progress_bar": False,
                                                                        "out": str(run.parent), "run_name": "r"})
    assert again == first


def test_csv_logs_and_flags_alone_give_the_same_job(tmp_path):
    df = pd.read_parquet(os.path.join(EXAMPLES, "shop_logs.parquet"))
    df.iloc[: 14 * 40].to_csv(tmp_path / "logs.csv", index=False)
    code = train.main(["fit", str(tmp_path / "logs.csv"), *FLAGS, *callables(), "--recipe", "likelihood",
                       "--out", str(tmp_path), "--run-name", "csv", *TINY[:4], "--no-progress"])
    assert code == 0 and (tmp_path / "csv" / "world.zip").is_file()  # the likelihood recipe: one world


@pytest.mark.parametrize("change, message", [
    (["--obs", "loyalty", "mood"], "--obs: column 'mood' is not in"),
    (["--transition", "no_such_module_xyz:step"], "transition: cannot import module 'no_such_module_xyz'"),
    (callables(reward="no_such_reward"), "reward: module"),
    (callables(transition="shop_reward"), "transition: "),
])
def test_bad_inputs_are_usage_errors_naming_the_culprit(tmp_path, capsys, change, message):
    args = ["fit", os.path.join(EXAMPLES, "shop_logs.parquet"), *FLAGS, *callables(), *change, "--out", str(tmp_path)]
    with pytest.raises(SystemExit) as exit_info:
        train.main(args)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not os.listdir(tmp_path)  # nothing trained, nothing written


def test_a_transition_that_fails_on_the_logs_is_named(tmp_path, capsys):
    module = tmp_path / "bad.py"
    module.write_text("def step(obs, act_a, act_b):\n    raise KeyError('budget')\n")
    args = ["fit", os.path.join(EXAMPLES, "shop_logs.parquet"), *FLAGS, "--transition", f"{module}:step",
            "--reward", callables()[3], "--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit) as exit_info:
        train.main(args)
    assert exit_info.value.code == 2
    assert f"transition: {module}:step fails on the logs' first 8 rows (KeyError" in capsys.readouterr().err


def test_a_config_with_an_unknown_key_or_a_missing_one_is_refused(tmp_path, capsys):
    shutil.copy(os.path.join(EXAMPLES, "shop.toml"), tmp_path / "c.toml")
    text = (tmp_path / "c.toml").read_text()
    (tmp_path / "c.toml").write_text(text.replace("seed = 0", "seeds = 0"))
    with pytest.raises(SystemExit):
        train.main(["fit", "--config", str(tmp_path / "c.toml")])
    assert "config: unknown key(s) ['seeds'] in [run]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["fit", os.path.join(EXAMPLES, "shop_logs.parquet")])
    assert "episode, step, obs, act_a, act_b, transition, reward: required" in capsys.readouterr().err


def test_recipes_set_the_world_and_the_caller_wins():
    from sb3_demer import DEMER, SUP
    from sb3_demer.worlds.toy import generate_toy_data, toy_transition

    data, _ = generate_toy_data(20)
    assert DEMER(data, toy_transition, recipe="likelihood").likelihood_config is not None
    grounded = DEMER(data, toy_transition, recipe="grounded", likelihood_steps=2)
    assert grounded.config.likelihood_lr == 1e-3 and grounded.config.likelihood_steps == 2
    assert DEMER(data, toy_transition, recipe="paper").config.likelihood_lr == 0.0  # the defaults
    assert isinstance(SUP(data, toy_transition, recipe="recommended"), SUP)
    with pytest.raises(ValueError, match="recipe: expected one of"):
        DEMER(data, toy_transition, recipe="best")
    assert {"paper", "grounded", "likelihood", "recommended"} <= set(RECIPES)
    assert "ensemble of 3" in get_recipe("recommended").describe()


def test_every_task_takes_recipe_and_its_flags_win():
    parser = train.build_parser()
    args = parser.parse_args(["toy", "--recipe", "grounded", "--likelihood-steps", "2"])
    out = train._overrides(args)
    assert out["likelihood_lr"] == 1e-3 and out["likelihood_steps"] == 2 and out["val_fraction"] == 0.1
    for task in ("driver", "sessions", "recommender"):
        args = parser.parse_args([task, "--recipe", "likelihood"])
        assert train._overrides(args)["trainer"] == "likelihood"


def test_a_file_runs_once_per_version_however_often_it_is_loaded(tmp_path):
    import os

    from sb3_demer.fit import load_callable

    runs, rules = tmp_path / "runs.txt", tmp_path / "rules.py"
    body = "open({runs!r}, 'a').write('x')\ndef reward(obs, act_a, act_b):\n    return act_b[:, 0] * {k}\n"
    rules.write_text(body.format(runs=str(runs), k=1))
    first, again = load_callable(f"{rules}:reward", "reward"), load_callable(f"{rules}:reward", "reward")
    assert first is again and runs.read_text() == "x"  # loaded twice, run once
    rules.write_text(body.format(runs=str(runs), k=3))
    os.utime(rules, ns=(os.stat(rules).st_atime_ns, os.stat(rules).st_mtime_ns + 10**9))  # a later version
    changed = load_callable(f"{rules}:reward", "reward")
    assert runs.read_text() == "xx" and changed(None, None, np.ones((2, 1))).tolist() == [3.0, 3.0]


def test_a_module_of_the_current_folder_is_importable_by_name(tmp_path, monkeypatch):
    from sb3_demer.fit import load_callable

    (tmp_path / "my_shop_rules.py").write_text("def reward(obs, act_a, act_b):\n    return act_b[:, 0]\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("sys.path", [p for p in __import__("sys").path if p != str(tmp_path)])
    fn = load_callable("my_shop_rules:reward", "reward")
    assert fn(np.zeros((2, 1)), np.zeros((2, 1)), np.ones((2, 1))).tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="reward: expected MODULE:NAME"):
        load_callable("my_shop_rules.reward", "reward")
