"""The experiment runner's worker processes stop with it (SIGTERM), and a normal run leaks nothing."""

import os
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _children(pid):
    """PIDs whose parent is ``pid`` (from /proc)."""
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(name))
    return out


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_sigterm_stops_every_worker(tmp_path):
    cmd = [sys.executable, "train.py", "toy", "--preset", "tiny", "--method", "demer", "mail", "--workers", "2",
           "--iterations", "400", "--out", str(tmp_path), "--run-name", "r", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": ROOT})
    deadline = time.time() + 120
    workers = []
    while time.time() < deadline and len(workers) < 2:
        time.sleep(0.5)
        workers = [c for c in _children(proc.pid) if "spawn_main" in open(f"/proc/{c}/cmdline").read()]
        assert proc.poll() is None, proc.communicate()[1][-2000:]
    assert len(workers) >= 2, "the pool's workers did not start"
    time.sleep(3.0)  # the jobs are training
    children = _children(proc.pid)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "stopped (Terminated) with 0 of 2 jobs finished" in err
    assert "leaked semaphore" not in err  # the workers exit through the interpreter's shutdown
    time.sleep(2.0)
    assert not [c for c in children if _alive(c)], "a child outlived the runner"


def test_a_finished_run_leaks_no_semaphores(tmp_path):
    cmd = [sys.executable, "train.py", "toy", "--preset", "tiny", "--method", "demer", "sup", "--workers", "2",
           "--out", str(tmp_path), "--run-name", "r", "--no-progress"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": ROOT})
    assert done.returncode == 0, done.stderr[-2000:]
    assert "leaked semaphore" not in done.stderr  # the pool is closed and joined, not terminated
