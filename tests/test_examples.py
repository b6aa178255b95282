"""The examples run end to end (their quick settings) and produce what they promise."""

import importlib.util
import math
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "examples", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_shop_example_loads_its_logs_reconstructs_reports_and_trains_a_policy(tmp_path, capsys):
    shop = _load("shop")
    out = shop.main(["--quick", "--out", str(tmp_path)])
    for f in ("shop_logs.parquet", "shop_demer.zip", "fidelity/fidelity.json", "fidelity/report.md",
              "fidelity/distribution_spend.png"):
        assert os.path.isfile(tmp_path / f), f
    assert set(out["fidelity"]) == {"SUP", "DEMER"}
    assert all(math.isfinite(r["log_likelihood"]["test"]["response"]) for r in out["fidelity"].values())
    assert set(out["returns"]) == {"logged rule", "PPO in DEMER's world"}
    assert all(math.isfinite(v) for r in out["returns"].values() for v in r.values())
    printed = capsys.readouterr().out
    assert "Log-likelihood of real data" in printed and "true shop" in printed
