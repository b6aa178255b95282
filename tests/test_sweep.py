"""Sweeps on Ray Tune (``sb3_demer.tune``) on a real two-node Ray cluster started on this machine, and what works
without Ray."""

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from sb3_demer.tune import RAY_MISSING, bootstrap_interval, interquartile_mean
from sb3_demer.worlds import toy

RAY_BIN = os.path.join(os.path.dirname(sys.executable), "ray")


# ------------------------------------------------------------------------------------------ without Ray
def test_interquartile_mean_and_bootstrap_interval_by_hand():
    assert interquartile_mean([1, 2, 3, 4]) == pytest.approx(2.5)  # the middle two
    assert interquartile_mean([0, 10, 20, 30, 1000]) == pytest.approx(20.0)  # 1.25 points each side trimmed
    assert interquartile_mean([5]) == 5
    low, high = bootstrap_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    assert 1.0 < low < 3.0 < high < 5.0
    assert bootstrap_interval([2.0]) == (2.0, 2.0)


def test_a_clear_message_names_the_extra_when_ray_is_missing(monkeypatch, capsys):
    import train
    from sb3_demer.experiments import toy as toy_exp
    from sb3_demer.tune import require_ray

    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(ImportError, match=r'pip install -e "\.\[ray\]"'):
        require_ray()
    with pytest.raises(ImportError, match="Ray Tune is not installed"):
        toy_exp.make_config("tiny", engine="ray")
    with pytest.raises(SystemExit) as exit_info:
        train.main(["sweep", "--iterations", "1"])
    assert exit_info.value.code == 2 and RAY_MISSING in capsys.readouterr().err
    with pytest.raises(ValueError, match="address: a Ray cluster needs engine 'ray'"):
        toy_exp.make_config("tiny", address="auto")
    toy_exp.make_config("tiny")  # everything else works without it


# ------------------------------------------------------------------------------------------ a two-node cluster
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A head node and a worker node (real Ray processes, one CPU each), stopped at the end.

    Ray 2.61 starts clusters with token authentication on: the cluster gets a token of its own, written to a
    temporary file and named by Ray's own variables (``RAY_AUTH_MODE``, ``RAY_AUTH_TOKEN_PATH``) for the nodes and
    for this process, which connects to it; nothing in the home folder is read or written.
    """
    ray = pytest.importorskip("ray")
    port = _free_port()
    token = tmp_path_factory.mktemp("ray_auth") / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token)}
    with pytest.MonkeyPatch.context() as mp:
        for key, value in auth.items():
            mp.setenv(key, value)
        yield from _two_nodes(ray, port, {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})


def _two_nodes(ray, port, env):
    """Start the head and a worker node with `env`, yield `(address, node ids)`, stop them."""
    common = ["--num-cpus=1", "--node-ip-address=127.0.0.1", "--object-store-memory=200000000",
              "--disable-usage-stats"]
    subprocess.run([RAY_BIN, "start", "--head", f"--port={port}", "--include-dashboard=false", *common],
                   check=True, env=env, capture_output=True)
    address = f"127.0.0.1:{port}"
    try:
        subprocess.run([RAY_BIN, "start", f"--address={address}", *common], check=True, env=env, capture_output=True)
        ray.init(address=address, logging_level="ERROR")
        deadline = time.time() + 60
        while len([n for n in ray.nodes() if n["Alive"]]) < 2 and time.time() < deadline:
            time.sleep(0.5)
        nodes = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
        ray.shutdown()
        assert len(nodes) == 2, nodes
        yield address, nodes
    finally:
        subprocess.run([RAY_BIN, "stop", "--force"], env=env, capture_output=True)


def _small(**overrides):
    return {"n_envs": 16, "n_generator_steps": 2, "net_arch": [16, 16],
            "disc_kwargs": {"n_updates": 2, "batch_size": 64}, **overrides}


def test_trials_run_on_both_nodes_and_a_failing_trial_is_reported(cluster, tmp_path):
    from sb3_demer import DEMER
    from sb3_demer.tune import run_sweep

    address, nodes = cluster
    data = toy.generate_toy_data(100, seed=0)[0]
    result = run_sweep("DEMER", data, toy.toy_transition, 8 * 512, seeds=(0, 1), address=address,
                       param_space={"net_arch": [[16, 16], [0]]}, method_kwargs=_small(), report_every=2,
                       out_dir=str(tmp_path), run_name="s")
    rows = {(tuple(r["settings"]["net_arch"]), r["seed"]): r for r in result.trials}
    assert len(rows) == 4
    for seed in (0, 1):
        good, bad = rows[(16, 16), seed], rows[(0,), seed]
        assert good["status"] == "TERMINATED" and np.isfinite(good["val_nll"]) and good["unit"] == 8
        assert bad["status"] == "ERROR" and "net_arch: expected a non-empty list" in bad["error"]
    assert {r["node_id"] for r in result.trials} == nodes  # the trials ran on both nodes
    assert result.groups[0]["n"] == 2 and result.groups[0]["config"] == "net_arch=[16, 16]"
    assert result.best["val_nll"] == min(rows[(16, 16), s]["val_nll"] for s in (0, 1))
    run_dir = tmp_path / "s"
    for name in ("trials.csv", "results.json", "summary.md", "best_config.json", "best_model.zip"):
        assert (run_dir / name).exists(), name
    assert json.loads((run_dir / "best_config.json").read_text()) == {"net_arch": [16, 16],
                                                                       "seed": result.best["seed"]}
    assert "failed:" in (run_dir / "summary.md").read_text()
    best = DEMER.load(run_dir / "best_model.zip", transition=toy.toy_transition)
    assert best.num_timesteps == 8 * 512
    assert any((run_dir / r["trial"] / "tb").iterdir() for r in result.trials if r["status"] == "TERMINATED")


def _trial_workers(trial: str) -> list[int]:
    """The pids of the Ray worker processes training ``trial`` (Tune runs each in a working folder of its name)."""
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cwd, cmd = os.readlink(f"/proc/{pid}/cwd"), open(f"/proc/{pid}/cmdline").read()
        except OSError:
            continue
        if os.path.basename(cwd) == trial and cmd.startswith("ray::ImplicitFunc.train"):
            pids.append(int(pid))
    return pids


def _kill_first_trial_after(run_dir, n_checkpoints, killed):
    """Background: when a trial's ``n_checkpoints``-th checkpoint reaches the run folder, SIGKILL its worker (once).

    Tune copies each reported checkpoint to the run folder at once (its progress files only at the end), and runs
    each trial in a working folder named like the trial's folder, which is how its worker is found.
    """
    deadline = time.time() + 300
    while time.time() < deadline and not killed:
        for checkpoint in sorted(run_dir.glob(f"*/checkpoint_{n_checkpoints - 1:06d}")):
            trial = checkpoint.parent.name
            for pid in _trial_workers(trial):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:  # it has just finished: try the other trial
                    continue
                killed.append(trial)
                return
        time.sleep(0.05)


def test_a_killed_trial_resumes_from_its_checkpoint_and_ends_where_an_unkilled_one_does(cluster, tmp_path):
    from sb3_demer.tune import run_sweep

    address, _ = cluster
    data = toy.generate_toy_data(100, seed=0)[0]
    killed = []
    killer = threading.Thread(target=_kill_first_trial_after, args=(tmp_path / "k", 2, killed), daemon=True)
    killer.start()
    # two trials of the same configuration and seed: one is killed mid-way, the other is not
    result = run_sweep("DEMER", data, toy.toy_transition, 20 * 512, seeds=(3,), num_samples=2, address=address,
                       method_kwargs=_small(), report_every=2, max_failures=2, out_dir=str(tmp_path), run_name="k")
    killer.join(timeout=1)
    assert len(killed) == 1
    rows = {r["trial"]: r for r in result.trials}
    victim, other = rows[killed[0]], next(r for name, r in rows.items() if name != killed[0])
    assert victim["status"] == other["status"] == "TERMINATED"
    # it went on from a checkpoint it had reported, not from the start: the second, or the first where the kill came
    # before Tune had taken in the second (the file reaches the run folder first; under load the race shows)
    assert victim["start_unit"] in (2, 4) and other["start_unit"] == 0
    assert victim["unit"] == other["unit"] == 20 and victim["num_timesteps"] == 20 * 512
    assert victim["val_nll"] == pytest.approx(other["val_nll"], rel=1e-6)  # resumed exactly


def test_optuna_search_with_asha_and_ensemble_members_as_trials(cluster, tmp_path):
    from ray import tune

    from sb3_demer.ensemble import Ensemble
    from sb3_demer.tune import run_sweep

    address, _ = cluster
    data = toy.generate_toy_data(100, seed=0)[0]
    result = run_sweep("SUP", data, toy.toy_transition, 30 * data.n_steps, search="optuna", num_samples=4,
                       scheduler="asha", param_space={"learning_rate": tune.loguniform(1e-4, 1e-2)}, address=address,
                       report_every=5, out_dir=str(tmp_path), run_name="o")
    with pytest.raises(ValueError, match="search='optuna' samples one configuration at a time and takes one seed"):
        run_sweep("SUP", data, toy.toy_transition, 100, search="optuna", seeds=(0, 1))
    rates = [r["settings"]["learning_rate"] for r in result.trials]
    assert len(set(rates)) == 4 and all(1e-4 <= r <= 1e-2 for r in rates)
    assert {r["status"] for r in result.trials} <= {"TERMINATED", "STOPPED"} and result.best is not None
    members = run_sweep("SUP", data, toy.toy_transition, 5 * data.n_steps, ensemble=2, address=address,
                        report_every=5, out_dir=str(tmp_path), run_name="e")
    assert sorted(r["member"] for r in members.trials) == [0, 1]
    written = json.loads((tmp_path / "e" / "ensembles.json").read_text())
    assert written == [{"file": "ensemble_0.zip", "config": "", "seed": 0, "members": 2}]
    ens = Ensemble.load(tmp_path / "e" / "ensemble_0.zip", transition=toy.toy_transition)
    obs, act_a, _ = data.flat()
    a, b = (m.predict_action_b(obs[:50], act_a[:50]) for m in ens.members)
    assert not np.allclose(a, b)  # bootstrap resamples: different members


def test_a_connection_the_caller_made_is_used_and_left_open(cluster, tmp_path):
    import ray

    from sb3_demer.tune import run_sweep

    address, _ = cluster
    data = toy.generate_toy_data(60, seed=0)[0]
    ray.init(address=address, logging_level="ERROR")
    try:
        with pytest.raises(ValueError, match="address: this process is already connected to Ray"):
            run_sweep("SUP", data, toy.toy_transition, 100, address=address)
        result = run_sweep("SUP", data, toy.toy_transition, 2 * data.n_steps, out_dir=str(tmp_path), run_name="c")
        assert result.trials[0]["status"] == "TERMINATED" and ray.is_initialized()
    finally:
        ray.shutdown()


def test_experiments_and_ensembles_run_their_jobs_as_ray_tasks(cluster, tmp_path):
    import train
    from sb3_demer.ensemble import Ensemble

    address, _ = cluster
    data = toy.generate_toy_data(60, seed=0)[0]
    ens = Ensemble("SUP", data, toy.toy_transition, n_members=2).learn(3 * data.n_steps, engine="ray",
                                                                      address=address)
    assert len(ens.members) == 2 and all(m.num_timesteps > 0 for m in ens.members)
    assert train.main(["toy", "--preset", "tiny", "--method", "sup", "mail", "--iterations", "1", "--engine", "ray",
                       "--address", address, "--out", str(tmp_path), "--run-name", "t", "--no-progress"]) == 0
    metrics = json.loads((tmp_path / "t" / "metrics.json").read_text())
    assert set(metrics["runs"]) == {"SUP", "MAIL"} and metrics["config"]["engine"] == "ray"


def test_the_sweep_command_line_runs_a_grid_on_the_cluster(cluster, tmp_path, capsys):
    import train

    address, _ = cluster
    assert train.main(["sweep", "--method", "sup", "--iterations", "2", "--report-every", "1", "--seeds", "0", "1",
                       "--param", "learning_rate=0.001,0.003", "--address", address, "--out", str(tmp_path),
                       "--run-name", "cli"]) == 0
    out = capsys.readouterr().out
    assert "| learning_rate=0.001 | 2 |" in out and "| learning_rate=0.003 | 2 |" in out
    results = json.loads((tmp_path / "cli" / "results.json").read_text())
    assert len(results["trials"]) == 4 and {t["status"] for t in results["trials"]} == {"TERMINATED"}
    with pytest.raises(SystemExit):
        train.main(["sweep", "--param", "learning_rate"])  # not KEY=VALUES: a usage error
