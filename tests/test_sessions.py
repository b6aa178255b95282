"""The session world (discrete items, clicks and exits, sessions of varying length) and its experiment."""

import json

import numpy as np
import pytest
from gymnasium import spaces

from sb3_demer import TrajectoryDataset
from sb3_demer.worlds import sessions as S


def test_logs_hold_sessions_that_end_when_the_user_leaves():
    world = S.SessionWorld(n_users=400, horizon=12, seed=0)
    df = world.generate_logs("train", seed=0)
    assert df["item"].dtype == np.int64 and df["clicked"].dtype == bool and df["left"].dtype == bool
    lengths = df.groupby("session_id").size()
    assert lengths.min() >= 1 and lengths.max() == 12 and lengths.nunique() > 5
    last = df.sort_values("step").groupby("session_id").tail(1).set_index("session_id")
    assert last.loc[lengths.index[lengths < 12], "left"].all()  # a session shorter than the horizon ended by leaving
    within = df.merge(last[["step"]].rename(columns={"step": "last"}), left_on="session_id", right_index=True)
    assert not within.loc[within["step"] < within["last"], "left"].any()  # nobody leaves and stays
    data = TrajectoryDataset.from_dataframe(df, "session_id", "step", list(S.OBS_NAMES), ["item"], ["clicked", "left"])
    assert data.act_a_space == spaces.Discrete(5) and data.act_b_space == spaces.MultiBinary(2)
    test = world.generate_logs("test", seed=0)
    assert test["budget"].mean() < df.groupby("session_id")["budget"].first().mean()  # the drift


def test_transition_terminal_rule_and_true_response():
    world = S.SessionWorld(n_users=5, horizon=4, seed=0)
    obs = world.initial_obs()
    nxt = S.session_transition(obs, np.array([[2.0]] * 5), np.array([[1.0, 0.0]] * 5))
    assert np.allclose(nxt[:, S.I_LAST_ITEM + 2], 1.0) and np.allclose(nxt[:, S.I_LAST_CLICKED], 1.0)
    assert np.allclose(nxt[:, S.I_PROGRESS], 1 / S.HORIZON_SCALE)
    assert S.session_transition.terminal(obs, np.zeros((2, 1)), np.array([[0, 1], [1, 0]])).tolist() == [True, False]
    assert S.repeated(nxt, np.array([2, 1, 2, 0, 2])).tolist() == [1, 0, 1, 0, 1]
    with pytest.raises(ValueError, match="act_a: expected items 0 .. 4"):
        S.item_of(np.array([[5.0]]))
    # repeating the last item lowers the hidden interest and so the clicks
    big = np.repeat(nxt[:1], 20_000, axis=0)
    rng = np.random.default_rng(0)
    fresh = S.SessionWorld.step(world, big, np.full((20_000, 1), 3.0), rng)[1][:, 0].mean()
    again = S.SessionWorld.step(world, big, np.full((20_000, 1), 2.0), rng)[1][:, 0].mean()
    assert abs(S.fit(big[:1], np.array([3]))[0] - S.fit(big[:1], np.array([2]))[0]) < 0.5
    assert again < fresh - 0.05


def test_tiny_experiment_runs_end_to_end_through_the_cli(tmp_path, capsys):
    import train

    assert train.main(["sessions", "--preset", "tiny", "--out", str(tmp_path), "--run-name", "r", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "Platform policies in the true world" in out
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    ev = metrics["evaluation"]
    assert set(ev["true_returns"]) == {"logged", "SUP", "GAIL", "MAIL", "DEMER", "oracle"}
    for m in ("SUP", "GAIL", "MAIL", "DEMER"):
        assert metrics["fidelity"][m]["log_likelihood"]["test"]["response"] < 0
        assert 0 <= metrics["fidelity"][m]["distribution"]["clicked"]["total_variation"] <= 1
        assert ev["ab_test"]["policies"][m]["revenue"]["ci_low"] <= ev["ab_test"]["policies"][m]["revenue"]["delta_pct"]
        assert 1 <= ev["session_lengths"][m]["mean"] <= metrics["config"]["horizon"]
    assert (tmp_path / "r" / "ab_test.png").exists() and (tmp_path / "r" / "fidelity" / "report.md").exists()
    with pytest.raises(SystemExit):
        train.main(["sessions", "--method", "demer-mem", "--preset", "tiny"])
