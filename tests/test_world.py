"""The rebuilt world as its own object: prediction-only loading, format-1 files, SB3 interop, threads, SUP resume."""

import ast
import os
import pathlib
import zipfile
from dataclasses import FrozenInstanceError

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_demer import DEMER, MAIL, SUP, ReconstructedWorld, WorldConfig, load_any
from sb3_demer.config import AdversarialConfig
from sb3_demer.platform import train_platform_policy
from sb3_demer.worlds import toy
from tests.conftest import StopAtEpoch, small_model_kwargs

DATA = pathlib.Path(__file__).parent / "data"
ROOT = pathlib.Path(__file__).parent.parent


def test_loading_to_predict_builds_no_trainer(toy_data, tmp_path):
    train, test, _ = toy_data
    model = DEMER(train, toy.toy_transition, **small_model_kwargs())
    model.learn(model.steps_per_iteration)
    model.save(tmp_path / "w.zip")
    loaded = DEMER.load(tmp_path / "w.zip")
    assert loaded._trainer is None  # no agent, simulator or discriminator until learn() asks for one
    world = ReconstructedWorld.load(tmp_path / "w.zip", transition=toy.toy_transition)
    obs, act_a, act_b = test.flat()
    for other in (loaded, world):
        np.testing.assert_array_equal(other.predict_action_b(obs, act_a), model.predict_action_b(obs, act_a))
        np.testing.assert_array_equal(other.log_prob_b(obs, act_a, act_b, n_samples=8),
                                      model.log_prob_b(obs, act_a, act_b, n_samples=8))
    assert world.num_timesteps == model.num_timesteps and world.method == "DEMER" and world.learns_platform
    # saving a loaded, untrained model keeps the file's training state
    loaded.save(tmp_path / "again.zip")
    with zipfile.ZipFile(tmp_path / "w.zip") as a, zipfile.ZipFile(tmp_path / "again.zip") as b:
        assert set(a.namelist()) == set(b.namelist())


def test_format_1_files_load_with_the_same_predictions():
    expected = np.load(DATA / "v1_predictions.npz")
    obs, act_a, act_b = expected["obs"], expected["act_a"], expected["act_b"]
    demer = DEMER.load(DATA / "v1_demer.zip", transition=toy.toy_transition)
    np.testing.assert_allclose(demer.predict_action_a(obs), expected["demer_a"], rtol=1e-6)
    np.testing.assert_allclose(demer.predict_action_b(obs, act_a), expected["demer_b"], rtol=1e-6)
    np.testing.assert_allclose(demer.predict_hidden(obs, act_a), expected["demer_h"], rtol=1e-6)
    np.testing.assert_allclose(demer.log_prob_b(obs, act_a, act_b, n_samples=16), expected["demer_lp"], rtol=1e-5)
    assert demer.world.config == WorldConfig(method="DEMER", hidden_dim=1, net_arch=(8, 8))
    sup = load_any(DATA / "v1_sup.zip")
    assert isinstance(sup, SUP)
    np.testing.assert_allclose(sup.predict_action_b(obs, act_a), expected["sup_b"], rtol=1e-6)
    np.testing.assert_allclose(sup.log_prob_b(obs, act_a, act_b), expected["sup_lp"], rtol=1e-5)


def test_format_1_files_continue_training_and_checkpoints_are_refused(toy_data, tmp_path):
    data, _ = toy.generate_toy_data(30, seed=0)
    demer = DEMER.load(DATA / "v1_demer.zip", data=data, transition=toy.toy_transition)
    assert demer.num_timesteps == 128  # the counters the file recorded
    demer.learn(demer.steps_per_iteration, reset_num_timesteps=False)
    assert demer.num_timesteps == 2 * 128 and demer.trainer.config.n_envs == 8
    checkpoint = tmp_path / "v1_checkpoint.zip"
    with zipfile.ZipFile(DATA / "v1_demer.zip") as src, zipfile.ZipFile(checkpoint, "w") as dst:
        for name in src.namelist():
            dst.writestr(name, src.read(name))
        dst.writestr("train_state.json", "{}")
    with pytest.raises(ValueError, match="format-1 checkpoint; resume it with the sb3_demer version that wrote it"):
        demer.learn(10, resume_from=checkpoint)


def test_sb3_evaluate_policy_and_eval_callback_take_the_learned_platform_policy(toy_data, tmp_path):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    true_world = DummyVecEnv([toy.ToyWorldEnv])
    mean, std = evaluate_policy(model, true_world, n_eval_episodes=3, deterministic=True)
    assert np.isfinite(mean) and std >= 0
    action, state = model.predict(np.array([1.0, 1.0, 9.0], np.float32), deterministic=True)
    assert action.shape == (1,) and state is None  # one observation in, one action out, as SB3's predict
    assert model.predict(np.ones((4, 3), np.float32))[0].shape == (4, 1)
    evaluate_policy(model.world, model.world.make_vec_env(4, reward_fn=lambda o, a, b: b[:, 0]), n_eval_episodes=4)
    eval_cb = EvalCallback(true_world, eval_freq=8, n_eval_episodes=2, best_model_save_path=str(tmp_path),
                           log_path=str(tmp_path), verbose=0)
    model.learn(model.steps_per_iteration, callback=eval_cb)
    # on_step runs 4 rollouts x 8 steps = 32 times: evaluations at calls 8, 16, 24, 32, on the simulated-step axis
    assert eval_cb.evaluations_timesteps == [128, 256, 384, 512] and np.isfinite(eval_cb.best_mean_reward)
    assert isinstance(DEMER.load(tmp_path / "best_model"), DEMER)  # EvalCallback saved through model.save
    with pytest.raises(NotImplementedError, match="SUP learns no platform policy"):
        SUP(toy_data[0], toy.toy_transition, seed=0).predict(np.ones(3))


def test_platform_policy_predict_follows_sb3(toy_data):
    model = MAIL(toy_data[0], toy.toy_transition, **small_model_kwargs())
    venv = model.make_vec_env(8, reward_fn=lambda o, a, b: b[:, 0], seed=0)
    policy = train_platform_policy(venv, total_timesteps=256, seed=0, algo_kwargs={"n_steps": 8, "batch_size": 64})
    obs = np.ones((5, 3), np.float32)
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], policy(obs))
    assert policy.predict(obs[0], deterministic=True)[0].shape == (1,)
    mean, _ = evaluate_policy(policy, DummyVecEnv([toy.ToyWorldEnv]), n_eval_episodes=2)
    assert np.isfinite(mean)


def test_learn_uses_one_torch_thread_by_default_and_restores_the_setting(toy_data):
    class Threads(BaseCallback):
        seen: set = set()

        def _on_step(self):
            self.seen.add(th.get_num_threads())
            return True

    th.set_num_threads(2)
    try:
        for n_threads, expected in ((1, {1}), (None, {2})):
            cb = Threads()
            cb.seen = set()
            model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(n_threads=n_threads))
            model.learn(model.steps_per_iteration, callback=cb)
            assert cb.seen == expected and th.get_num_threads() == 2
    finally:
        th.set_num_threads(1)
    with pytest.raises(ValueError, match="n_threads: expected an integer >= 1 or None, found 0"):
        DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(n_threads=0))


def test_sup_checkpoint_resume_is_bit_identical(toy_data, tmp_path):
    train = toy_data[0]
    budget = 12 * train.n_steps
    full = SUP(train, toy.toy_transition, seed=0, patience=50).learn(budget)
    cut = SUP(train, toy.toy_transition, seed=0, patience=50)
    cut.learn(budget, checkpoint_dir=str(tmp_path), checkpoint_every=2, callback=StopAtEpoch(5))
    assert cut.n_epochs_trained == 5
    resumed = SUP(train, toy.toy_transition, seed=0, patience=50)
    resumed.learn(1, resume_from=tmp_path / "latest.zip")  # the checkpoint's target, from epoch 4
    assert resumed.n_epochs_trained == full.n_epochs_trained and resumed.num_timesteps == full.num_timesteps
    for a, b in zip(resumed.world.joint_policy.parameters(), full.world.joint_policy.parameters(), strict=True):
        assert th.equal(a, b)
    other = SUP(train, toy.toy_transition, seed=0, patience=3)
    with pytest.raises(ValueError, match=r"other settings \['patience'\]"):
        other.learn(1, resume_from=tmp_path / "latest.zip")
    full.save(tmp_path / "world.zip")
    with pytest.raises(ValueError, match="is a saved world, not a checkpoint written by learn"):
        other.learn(1, resume_from=tmp_path / "world.zip")


def test_configurations_are_frozen_and_validated_once():
    cfg = AdversarialConfig(n_envs=np.int64(4))
    assert cfg.n_envs == 4 and type(cfg.n_envs) is int
    with pytest.raises(FrozenInstanceError):
        cfg.n_envs = 8  # type: ignore[misc]
    with pytest.raises(ValueError, match="AdversarialConfig: unknown setting"):
        AdversarialConfig.from_dict({"n_env": 4})
    assert AdversarialConfig(n_envs=4).differing(AdversarialConfig(n_envs=8)) == ["n_envs"]
    with pytest.raises(ValueError, match=r"n_updates: expected an integer >= 1, found 0"):
        DEMER(toy.generate_toy_data(10)[0], toy.toy_transition, disc_kwargs={"n_updates": 0})
    with pytest.raises(ValueError, match=r"DiscriminatorConfig: unknown setting\(s\) \['n_update'\]"):
        DEMER(toy.generate_toy_data(10)[0], toy.toy_transition, disc_kwargs={"n_update": 3})
    with pytest.raises(TypeError, match=r"SUP \(it trains by maximum likelihood.*\): unexpected argument\(s\) 'n_envs'"):
        SUP(toy.generate_toy_data(10)[0], toy.toy_transition, n_envs=4)
    with pytest.raises(TypeError, match=r"'likelihod_lr' \(did you mean 'likelihood_lr'\?\)"):
        DEMER(toy.generate_toy_data(10)[0], toy.toy_transition, likelihod_lr=1e-3)


def test_method_constructors_are_derived_from_the_configuration_fields():
    import dataclasses
    import inspect

    from sb3_demer import GAIL, MAIL, BCConfig, DiscriminatorConfig, WorldConfig
    from sb3_demer.config import MethodOptions, RuntimeConfig

    params = inspect.signature(DEMER).parameters
    for cls in (WorldConfig, AdversarialConfig, MethodOptions, RuntimeConfig):
        for f in dataclasses.fields(cls):
            if f.name == "method":
                continue
            assert f.name in params and f.name in DEMER.__doc__, f.name  # a keyword option, documented
            if f.name != "hidden_dim" and f.default is not dataclasses.MISSING:
                assert params[f.name].default == f.default, f.name
    assert params["hidden_dim"].default is None  # the dimension of a_A (paper section 3)
    assert "hidden_dim" not in inspect.signature(MAIL).parameters and "learn_platform" not in \
        inspect.signature(GAIL).parameters
    sup = inspect.signature(SUP).parameters
    assert {f.name for f in dataclasses.fields(BCConfig)} <= set(sup) and "n_envs" not in sup and "recipe" in sup
    assert ":param gradient_penalty:" in DiscriminatorConfig.__doc__  # the configurations' docs, from their fields


def _classes(path):
    tree = ast.parse(path.read_text())
    return [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(tree) if isinstance(n, ast.ClassDef)]


def test_layout_keeps_classes_small_and_the_method_registry_single():
    import train
    from sb3_demer import METHODS
    from sb3_demer.config import METHOD_NAMES
    from sb3_demer.experiments.settings import VARIANTS

    long = [(p.name, c, n) for p in (ROOT / "sb3_demer").rglob("*.py") for c, n in _classes(p) if n > 350]
    assert not long, long
    assert tuple(METHODS) == METHOD_NAMES
    for task in train.TASKS:
        choices = next((a.choices for a in train.build_parser().task_parsers[task]._actions if a.dest == "method"),
                       None)
        if choices is None:  # fit: the recipe names the method
            continue
        assert {c.upper() for c in choices} - {"ALL", *(v.upper() for v in VARIANTS)} == set(METHOD_NAMES)
    assert os.path.exists(ROOT / "docs" / "design.md")


def test_a_world_keeps_its_feature_names_checks_new_data_and_reads_dataframes(tmp_path):
    import pandas as pd

    from sb3_demer import SUP, TrajectoryDataset
    from sb3_demer.worlds import driver as W

    df = W.DriverWorld(scale=0.02, horizon=4, seed=0).generate_logs("train")
    cols = {"obs": list(W.OBS_NAMES), "act_a": list(W.ACT_A_NAMES), "act_b": list(W.ACT_B_NAMES)}
    data = TrajectoryDataset.from_dataframe(df, episode="driver_id", step="day", **cols)
    model = SUP(data, W.driver_transition, seed=0, net_arch=[8])
    model.learn(data.n_steps)
    model.save(tmp_path / "w.zip")
    world = ReconstructedWorld.load(tmp_path / "w.zip", transition=W.driver_transition)
    assert world.spec.feature_names == {k: tuple(v) for k, v in cols.items()}
    rows = df.sample(7, random_state=0)
    by_name = world.predict_action_b(rows, rows)  # one frame holds obs and act_a
    by_position = world.predict_action_b(rows[cols["obs"]].to_numpy(), rows[cols["act_a"]].to_numpy())
    np.testing.assert_array_equal(by_name, by_position)
    np.testing.assert_array_equal(world.log_prob_b(rows, rows, rows),
                                  world.log_prob_b(rows[cols["obs"]].to_numpy(), rows[cols["act_a"]].to_numpy(),
                                                   rows[cols["act_b"]].to_numpy()))
    with pytest.raises(ValueError, match=r"obs: expected columns .*, missing \['tenure'\]"):
        world.predict_action_b(rows.drop(columns="tenure"), rows)
    swapped = TrajectoryDataset.from_dataframe(df, episode="driver_id", step="day", obs=cols["obs"],
                                               act_a=cols["act_a"][::-1], act_b=cols["act_b"])
    with pytest.raises(ValueError, match=r"act_a: expected columns \['target', 'bonus'\] as the saved world, found "
                                         r"\['bonus', 'target'\] \(the same names in another order\)"):
        SUP.load(tmp_path / "w.zip", data=swapped, transition=W.driver_transition)
    unnamed = SUP(TrajectoryDataset.from_arrays(data.obs, data.act_a, data.act_b, data.lengths), W.driver_transition,
                  net_arch=[8])
    with pytest.raises(ValueError, match="obs: a DataFrame is read by the feature names"):
        unnamed.predict_action_b(pd.DataFrame(rows), rows)


def test_every_kind_of_world_is_a_world_and_says_what_it_offers():
    from sb3_demer import DEMER, SUP, Ensemble
    from sb3_demer.interfaces import DiscriminatorHolder, MemberWorlds, PlatformModel, World
    from sb3_demer.worlds import toy

    data = toy.generate_toy_data(20)[0]
    demer, sup = DEMER(data, toy.toy_transition, n_envs=4), SUP(data, toy.toy_transition)
    ensemble = Ensemble.from_members([sup, SUP(data, toy.toy_transition, seed=1)])
    for world in (demer, demer.world, sup, sup.world, ensemble):
        assert isinstance(world, World)
    assert isinstance(demer, PlatformModel) and isinstance(demer, DiscriminatorHolder)
    assert isinstance(ensemble, MemberWorlds) and not isinstance(demer, MemberWorlds)
    assert not isinstance(sup.world, DiscriminatorHolder)
