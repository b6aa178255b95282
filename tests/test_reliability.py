"""Checkpoints and resuming, numerical guards, safe loading and determinism."""

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import zipfile

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_demer import DEMER
from sb3_demer.experiments import toy as toy_exp
from sb3_demer.worlds import toy
from tests.conftest import all_params, small_model_kwargs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))




class StopAt(BaseCallback):
    def __init__(self, steps):
        super().__init__()
        self.steps = steps

    def _on_step(self):
        return self.model.num_timesteps < self.steps


def test_resumed_run_matches_an_uninterrupted_one(toy_data, tmp_path):
    train = toy_data[0]
    full = DEMER(train, toy.toy_transition, **small_model_kwargs())
    total = 4 * full.steps_per_iteration
    full.learn(total, checkpoint_dir=str(tmp_path / "full"), checkpoint_every=1)

    cut = DEMER(train, toy.toy_transition, **small_model_kwargs())
    cut.learn(total, checkpoint_dir=str(tmp_path / "cut"), checkpoint_every=1,
              callback=StopAt(2 * cut.steps_per_iteration + 40))  # stops inside iteration 3
    assert cut.num_timesteps < 3 * cut.steps_per_iteration

    resumed = DEMER(train, toy.toy_transition, **small_model_kwargs())
    resumed.learn(total, resume_from=str(tmp_path / "cut" / "latest.zip"))
    assert resumed.num_timesteps == full.num_timesteps == total
    for a, b in zip(resumed.trainer.agents, full.trainer.agents, strict=True):
        assert a.algo.num_timesteps == b.algo.num_timesteps and a.iteration == b.iteration
        assert a.algo._n_updates == b.algo._n_updates
    th.testing.assert_close(all_params(resumed), all_params(full), rtol=0, atol=0)


def test_resume_refuses_other_settings_and_plain_worlds(toy_data, tmp_path):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    model.learn(model.steps_per_iteration, checkpoint_dir=str(tmp_path))
    other = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs(n_generator_steps=3))
    with pytest.raises(ValueError, match=r"other settings \['n_generator_steps'\]"):
        other.learn(10, resume_from=str(tmp_path / "latest.zip"))
    model.save(tmp_path / "world.zip")
    with pytest.raises(ValueError, match="is a saved world, not a checkpoint"):
        model.learn(10, resume_from=str(tmp_path / "world.zip"))


KILL_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    import torch; torch.set_num_threads(1)
    from stable_baselines3.common.callbacks import BaseCallback
    from sb3_demer import DEMER
    from sb3_demer.worlds import toy
    from tests.conftest import all_params, small_model_kwargs
    out, mode = sys.argv[1], sys.argv[2]
    data, _ = toy.generate_toy_data(120, seed=0)
    model = DEMER(data, toy.toy_transition, tensorboard_log=out, **small_model_kwargs())
    total = 5 * model.steps_per_iteration

    class Kill(BaseCallback):
        def _on_step(self):
            if self.model.num_timesteps >= 3 * self.model.steps_per_iteration + 50:
                os.kill(os.getpid(), signal.SIGKILL)
            return True

    if mode == "kill":
        model.learn(total, checkpoint_dir=os.path.join(out, "ckpt"), checkpoint_every=1, callback=Kill())
    else:
        model.learn(total, checkpoint_dir=os.path.join(out, "ckpt"), resume_from=os.path.join(out, "ckpt", "latest.zip"))
        print("DONE", model.num_timesteps, total)
""")


def test_sigkill_then_resume_continues_counters_and_curves(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(KILL_SCRIPT)
    env = {**os.environ, "PYTHONPATH": ROOT}
    killed = subprocess.run([sys.executable, str(script), str(tmp_path), "kill"], env=env, cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    ckpt = tmp_path / "ckpt" / "latest.zip"
    assert ckpt.exists() and not (tmp_path / "ckpt" / "latest.zip.tmp").exists()
    done = subprocess.run([sys.executable, str(script), str(tmp_path), "resume"], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    steps, total = done.stdout.split("DONE")[1].split()
    assert int(steps) == int(total)
    # one TensorBoard run, continued: the discriminator's update counter is logged 1, 2, ..., 5 without a gap
    ea = EventAccumulator(str(tmp_path / "DEMER_1"))
    ea.Reload()
    counts = sorted({int(e.value) for e in ea.Scalars("disc/n_updates")})
    assert counts == [1, 2, 3, 4, 5]
    assert len(os.listdir(tmp_path)) == 3  # run.py, ckpt/, DEMER_1/: no second run folder


def test_interrupted_checkpoint_write_keeps_the_previous_one(toy_data, tmp_path, monkeypatch):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    path = tmp_path / "latest.zip"
    model.save(path)
    before = path.read_bytes()

    def broken_save(*args, **kwargs):
        raise KeyboardInterrupt("killed while writing")

    monkeypatch.setattr(th, "save", broken_save)
    with pytest.raises(KeyboardInterrupt):
        model.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    DEMER.load(path)


def test_non_finite_update_stops_with_the_agent_named(toy_data, tmp_path):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    joint_algo = model.trainer.agents[0].algo
    original = joint_algo.train

    def poisoned_train():
        original()
        with th.no_grad():
            joint_algo.policy.action_net.weight.fill_(float("nan"))

    joint_algo.train = poisoned_train
    with pytest.raises(FloatingPointError, match=r"pi_hb: non-finite parameters after its update 1 at num_timesteps 128"):
        model.learn(model.steps_per_iteration, checkpoint_dir=str(tmp_path))
    good = DEMER.load(tmp_path / "last_good.zip")
    assert all(th.isfinite(p).all() for p in good.world.joint_policy.parameters())
    assert all(th.isfinite(p).all() for p in model.world.joint_policy.parameters())


class _Payload:
    def __reduce__(self):
        return (os.system, (f"touch {os.environ.get('SB3_DEMER_PWNED', '/tmp/pwned')}",))


def test_loading_never_runs_code_from_the_file(toy_data, tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    monkeypatch.setenv("SB3_DEMER_PWNED", str(marker))
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    path = tmp_path / "w.zip"
    model.save(path)
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(evil, "w") as dst:
        for name in src.namelist():
            dst.writestr(name, pickle.dumps(_Payload()) if name == "joint.pt" else src.read(name))
    with pytest.raises(ValueError, match="not a complete, safe sb3_demer file"):
        DEMER.load(evil)
    assert not marker.exists()
    old = tmp_path / "old.zip"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(old, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "meta.json":
                meta = json.loads(data)
                meta["format_version"] = 99
                data = json.dumps(meta).encode()
            dst.writestr(name, data)
    with pytest.raises(ValueError, match=r"expected format_version in \[1, 2\], found 99"):
        DEMER.load(old)


def test_bad_inputs_at_prediction_and_in_the_rebuilt_world(toy_data):
    model = DEMER(toy_data[0], toy.toy_transition, **small_model_kwargs())
    with pytest.raises(ValueError, match="obs: expected finite values"):
        model.predict_action_a(np.array([[1.0, np.nan, 9.0]]))
    env = model.make_env(reward_fn=lambda o, a, b: b[:, 0] * np.nan)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="reward_fn: expected 1 finite rewards \\(one per row\\), found shape \\(1,\\) with 1 non-finite"):
        env.step(env.action_space.sample())
    with pytest.raises(TypeError, match="reward_fn: expected a callable"):
        model.make_env(reward_fn=3)


def _strip_times(obj):
    if isinstance(obj, dict):
        return {k: _strip_times(v) for k, v in obj.items() if k not in ("seconds", "train_seconds", "wall_seconds")
                and not k.startswith("train_seconds")}
    if isinstance(obj, list):
        return [_strip_times(v) for v in obj]
    return obj


def test_same_seed_same_toy_metrics(tmp_path):
    runs = []
    for name in ("a", "b"):
        cfg = toy_exp.make_config("tiny", out_dir=str(tmp_path), run_name=name, methods=("DEMER", "SUP"))
        with open(os.path.join(toy_exp.run_toy(cfg), "metrics.json")) as f:
            m = json.load(f)
        m.pop("config")
        runs.append(_strip_times(m))
    assert runs[0] == runs[1]
