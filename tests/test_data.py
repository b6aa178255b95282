import numpy as np
import pandas as pd
import pytest

from sb3_demer import DataSpec, TrajectoryDataset
from sb3_demer.data import concat
from tests.conftest import ragged_arrays


def test_from_arrays_copies_and_masks():
    obs, act_a, act_b, lengths = ragged_arrays()
    before = [x.copy() for x in (obs, act_a, act_b, lengths)]
    data = TrajectoryDataset.from_arrays(obs, act_a, act_b, lengths=lengths)
    data.obs[:] = 0.0  # the dataset owns its copy
    for x, y in zip((obs, act_a, act_b, lengths), before, strict=True):
        np.testing.assert_array_equal(x, y)
    assert data.n_steps == lengths.sum()
    assert data.mask.sum() == lengths.sum()
    o, a, b = data.flat()
    assert o.shape == (lengths.sum(), 2) and a.shape == (lengths.sum(), 1) and b.shape == (lengths.sum(), 3)


def test_padding_may_hold_nan():
    obs, act_a, act_b, _ = ragged_arrays()
    lengths = np.full(len(obs), 3)
    obs[:, 3:] = np.nan
    data = TrajectoryDataset.from_arrays(obs, act_a, act_b, lengths=lengths)
    assert np.isfinite(data.flat()[0]).all()


def test_npz_round_trip(tmp_path):
    obs, act_a, act_b, lengths = ragged_arrays()
    data = TrajectoryDataset.from_arrays(obs, act_a, act_b, lengths=lengths)
    path = tmp_path / "d.npz"
    data.to_npz(path)
    back = TrajectoryDataset.from_npz(path)
    for name in ("obs", "act_a", "act_b", "lengths"):
        np.testing.assert_array_equal(getattr(back, name)[back.mask] if name != "lengths" else back.lengths,
                                      getattr(data, name)[data.mask] if name != "lengths" else data.lengths)


def test_dataframe_and_parquet_round_trip(tmp_path):
    obs, act_a, act_b, lengths = ragged_arrays()
    data = TrajectoryDataset.from_arrays(obs, act_a, act_b, lengths=lengths, episode_ids=np.arange(10, 16))
    df = data.to_dataframe(episode="driver_id", step="day", obs=["x0", "x1"], act_a=["p"], act_b=["b0", "b1", "b2"])
    df = df.sample(frac=1.0, random_state=0)  # row order must not matter
    path = tmp_path / "logs.parquet"
    df.to_parquet(path)
    back = TrajectoryDataset.from_parquet(path, episode="driver_id", step="day", obs=["x0", "x1"], act_a=["p"],
                                          act_b=["b0", "b1", "b2"])
    np.testing.assert_array_equal(back.lengths, data.lengths)
    np.testing.assert_array_equal(back.episode_ids, np.arange(10, 16))
    for name in ("obs", "act_a", "act_b"):
        np.testing.assert_allclose(getattr(back, name)[back.mask], getattr(data, name)[data.mask])


def test_split_is_episode_level_and_seeded():
    obs, act_a, act_b, lengths = ragged_arrays(n=20)
    data = TrajectoryDataset.from_arrays(obs, act_a, act_b, lengths=lengths, episode_ids=np.arange(20))
    train, test = data.split(0.25, seed=3)
    assert len(train) + len(test) == 20 and len(test) == 5
    assert not set(train.episode_ids) & set(test.episode_ids)
    train2, _ = data.split(0.25, seed=3)
    np.testing.assert_array_equal(train.episode_ids, train2.episode_ids)


def test_concat_joins_episodes_of_the_same_fields_and_refuses_others():
    obs, act_a, act_b, lengths = ragged_arrays(n=20)
    data = TrajectoryDataset.from_arrays(obs, act_a, act_b, lengths=lengths, episode_ids=np.arange(20))
    train, test = data.split(0.25, seed=3)
    short = test.subset(np.argsort(test.lengths)[:2])  # a part whose longest episode is shorter: padded
    joined = concat(train, short)
    assert joined.n_episodes == train.n_episodes + 2 and joined.horizon == max(train.horizon, short.horizon)
    np.testing.assert_array_equal(joined.episode_ids, np.concatenate([train.episode_ids, short.episode_ids]))
    for a, b in zip(joined.flat(), (np.concatenate(x) for x in zip(train.flat(), short.flat(), strict=True)),
                    strict=True):
        np.testing.assert_array_equal(a, b)  # every valid step, in order
    other = TrajectoryDataset.from_arrays(obs[..., :1], act_a, act_b, lengths=lengths)
    with pytest.raises(ValueError, match="dims: dataset 1 has"):
        concat(train, other)
    with pytest.raises(TypeError, match="datasets: expected one or more"):
        concat()


def _arrays():
    obs, act_a, act_b, _ = ragged_arrays()
    return {"obs": obs, "act_a": act_a, "act_b": act_b}


def _with(**changes):
    a = _arrays()
    a.update(changes)
    return a


def _nan_obs():
    a = _arrays()
    a["obs"][2, 1, 0] = np.nan
    return a


def _inf_act():
    a = _arrays()
    a["act_b"][0, 0, 1] = np.inf
    return a


BAD_ARRAYS = [
    ("2-d obs", _with(obs=np.zeros((6, 5))), ValueError, "obs: expected a 3-d array"),
    ("act_a episodes disagree", _with(act_a=np.zeros((5, 5, 1))), ValueError, "act_a: expected leading shape"),
    ("act_b horizon disagrees", _with(act_b=np.zeros((6, 4, 3))), ValueError, "act_b: expected leading shape"),
    ("string obs", _with(obs=np.full((6, 5, 2), "a")), TypeError, "obs: expected a numeric or boolean array"),
    ("object act_a", _with(act_a=np.empty((6, 5, 1), dtype=object)), TypeError, "act_a: expected a numeric"),
    ("nan obs", _nan_obs(), ValueError, "obs: expected finite values, found NaN/inf at episode 2, step 1 of the episode"),
    ("inf act_b", _inf_act(), ValueError, "act_b: expected finite values"),
    ("no episodes", {"obs": np.zeros((0, 5, 2)), "act_a": np.zeros((0, 5, 1)), "act_b": np.zeros((0, 5, 1))},
     ValueError, "at least one episode"),
    ("no steps", {"obs": np.zeros((2, 0, 2)), "act_a": np.zeros((2, 0, 1)), "act_b": np.zeros((2, 0, 1))},
     ValueError, "at least one step"),
    ("zero-dim feature", _with(act_a=np.zeros((6, 5, 0))), ValueError, "act_a: expected at least one feature"),
]


@pytest.mark.parametrize("case,arrays,error,message", BAD_ARRAYS, ids=[c[0] for c in BAD_ARRAYS])
def test_bad_arrays(case, arrays, error, message):
    with pytest.raises(error, match=message.replace("(", r"\(").replace(")", r"\)")):
        TrajectoryDataset.from_arrays(**arrays)


@pytest.mark.parametrize("lengths,message", [
    (np.array([5, 5, 5, 5, 5, 0]), r"lengths: expected values in \[1, T=5\], found 0"),
    (np.array([5, 5, -1, 5, 5, 5]), r"found -1 at episode 2"),
    (np.array([6, 5, 5, 5, 5, 5]), r"found 6 at episode 0"),
    (np.array([5, 5, 5]), r"lengths: expected shape \(6,\)"),
    (np.array([1.5, 5, 5, 5, 5, 5]), r"lengths: expected whole numbers"),
])
def test_bad_lengths(lengths, message):
    with pytest.raises(ValueError, match=message):
        TrajectoryDataset.from_arrays(**_arrays(), lengths=lengths)


def _long_df():
    return pd.DataFrame({"ep": [0, 0, 0, 1, 1], "t": [0, 1, 2, 0, 1], "x": [1.0, 2, 3, 4, 5],
                         "p": [0.1, 0.2, 0.3, 0.4, 0.5], "b": [1.0, 1, 1, 1, 1]})


def _df_with(**changes):
    df = _long_df()
    for k, v in changes.items():
        df[k] = v
    return df


BAD_FRAMES = [
    ("missing obs column", _long_df().drop(columns="x"), ValueError, r"obs: expected columns \['x'\]"),
    ("missing step column", _long_df().drop(columns="t"), ValueError, "step: expected column 't'"),
    ("duplicate key", _df_with(t=[0, 1, 1, 0, 1]), ValueError, r"duplicate key \(0, 1\)"),
    ("gap in steps", _df_with(t=[0, 1, 3, 0, 1]), ValueError, "consecutive steps.*1 followed by 3"),
    ("string feature", _df_with(x=["a", "b", "c", "d", "e"]), TypeError, "obs: column 'x' expected numeric"),
    ("nan feature", _df_with(p=[0.1, np.nan, 0.3, 0.4, 0.5]), ValueError, "act_a: expected finite values"),
    ("nan names the user's episode id", _df_with(ep=["c7", "c7", "c7", "a1", "a1"], p=[0.1, 0.2, 0.3, 0.4, np.nan]),
     ValueError, r"act_a: expected finite values, found NaN/inf at episode 'a1' \(row 0\), step 1 of the episode"),
    ("non-integer step", _df_with(t=[0, 0.5, 1, 0, 1]), TypeError, "step: column 't' expected integer steps"),
    ("empty table", _long_df().iloc[:0], ValueError, "empty table"),
    ("missing episode id", _df_with(ep=[0, 0, None, 1, 1]), ValueError, "episode: column 'ep' expected no missing"),
]


@pytest.mark.parametrize("case,df,error,message", BAD_FRAMES, ids=[c[0] for c in BAD_FRAMES])
def test_bad_dataframes(case, df, error, message):
    before = df.copy()
    with pytest.raises(error, match=message):
        TrajectoryDataset.from_dataframe(df, episode="ep", step="t", obs=["x"], act_a=["p"], act_b=["b"])
    pd.testing.assert_frame_equal(df, before)


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="path: no such file"):
        TrajectoryDataset.from_npz(tmp_path / "missing.npz")
    empty = tmp_path / "empty.parquet"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="not a readable parquet file"):
        TrajectoryDataset.from_parquet(empty, episode="ep", step="t", obs=["x"], act_a=["p"], act_b=["b"])
    path = tmp_path / "logs.parquet"
    _long_df().to_parquet(path)
    raw = path.read_bytes()
    with pytest.raises(ValueError, match=r"columns: expected \['y'\]"):
        TrajectoryDataset.from_parquet(path, episode="ep", step="t", obs=["y"], act_a=["p"], act_b=["b"])
    assert path.read_bytes() == raw
    pickled = tmp_path / "obj.npz"
    np.savez(pickled, obs=np.array([{"a": 1}], dtype=object), act_a=np.zeros(1), act_b=np.zeros(1))
    with pytest.raises(TypeError, match="object arrays"):
        TrajectoryDataset.from_npz(pickled)
    keyless = tmp_path / "keys.npz"
    np.savez(keyless, o=np.zeros((1, 1, 1)))
    with pytest.raises(ValueError, match="obs: expected key 'obs'"):
        TrajectoryDataset.from_npz(keyless)


def test_single_step_episodes_are_valid():
    data = TrajectoryDataset.from_arrays(np.zeros((3, 1, 2)), np.zeros((3, 1, 1)), np.zeros((3, 1, 1)))
    assert data.horizon == 1 and data.n_steps == 3


def test_spec_normalizers():
    obs, act_a, act_b, lengths = ragged_arrays(n=50)
    data = TrajectoryDataset.from_arrays(obs, act_a, act_b, lengths=lengths)
    spec = data.spec()
    o = spec.obs_norm.normalize(data.flat()[0])
    np.testing.assert_allclose(o.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(o.std(0), 1, atol=1e-4)
    np.testing.assert_allclose(spec.obs_norm.denormalize(o), data.flat()[0], atol=1e-5)
    assert spec.init_obs.shape == (50, 2)


def test_feature_names_come_from_the_loaders_and_travel_with_subsets_and_specs():
    df = _long_df()
    data = TrajectoryDataset.from_dataframe(df, episode="ep", step="t", obs=["x"], act_a=["p"], act_b=["b"])
    assert data.feature_names == {"obs": ("x",), "act_a": ("p",), "act_b": ("b",)}
    train, test = data.split(0.5, seed=0)
    assert train.feature_names == test.feature_names == data.feature_names
    spec = DataSpec.from_arrays(data.spec().to_arrays())
    assert spec.feature_names == data.feature_names
    assert list(data.to_dataframe(episode="ep", step="t").columns) == ["ep", "t", "x", "p", "b"]
    arrays = TrajectoryDataset.from_arrays(**_arrays(), obs_names=["u", "v"])
    assert arrays.feature_names == {"obs": ("u", "v")}
    assert DataSpec.from_arrays(arrays.spec().to_arrays()).feature_names == {"obs": ("u", "v")}
    assert TrajectoryDataset.from_arrays(**_arrays()).spec().feature_names is None
    with pytest.raises(ValueError, match="act_b_names: expected 3 names \\(the act_b dimension\\), found 1"):
        TrajectoryDataset.from_arrays(**_arrays(), act_b_names=["only"])
