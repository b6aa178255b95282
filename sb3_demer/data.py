"""Logged interaction data: :class:`TrajectoryDataset` and the statistics a reconstruction keeps.

A logged episode is ``{o_A^0, a_A^0, a_B^0, o_A^1, ..., o_A^{T-1}, a_A^{T-1}, a_B^{T-1}}``: the platform
(policy agent ``A``) observes ``o_A``, acts ``a_A``, and the user/driver (agent ``B``) responds ``a_B``.
Whatever else influenced the response (the hidden confounder) was never logged.

All arrays are stored padded as ``(n_episodes, T, dim)`` float32 with integer ``lengths``; steps at or after
an episode's length are padding and never read.  Every constructor copies its input, so the caller's arrays
and files are never modified.

**Discrete actions.**  ``a_A`` and ``a_B`` may each be continuous or discrete (integer categories, read one-hot by
the networks); see :mod:`sb3_demer.fields` for how a field's space is declared or inferred.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_demer.fields import (
    CategoricalCoding,
    column_values,
    plain,
    resolve_space,
    space_from_json,
    space_to_json,
)
from wrappers.common import category_counts

FIELDS = ("obs", "act_a", "act_b")
ACTION_FIELDS = ("act_a", "act_b")


def _as_float_array(name: str, value: Any) -> tuple[np.ndarray, str]:
    """Copy ``value`` into a float32 array and say what it held (``"float"``, ``"int"`` or ``"bool"``), refusing
    non-numeric input with a message naming ``name``."""
    arr = np.asarray(value)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise TypeError(f"{name}: expected a numeric or boolean array, found dtype {arr.dtype}")
    kind = "bool" if arr.dtype == np.bool_ else "int" if np.issubdtype(arr.dtype, np.integer) else "float"
    return np.array(arr, dtype=np.float32, copy=True), kind


def _check_feature_names(names: Any, dims: dict[str, int]) -> dict[str, tuple[str, ...]] | None:
    """``{field: names}`` validated against the fields' dimensions (``None`` when no field is named)."""
    if names is None:
        return None
    if not isinstance(names, dict) or set(names) - set(dims):
        raise ValueError(f"feature_names: expected a dict with keys among {list(dims)}, found {names!r}")
    out = {}
    for field, cols in names.items():
        if cols is None:
            continue
        cols = tuple(_check_column_list(f"{field}_names", list(cols)))
        if len(cols) != dims[field]:
            raise ValueError(f"{field}_names: expected {dims[field]} names (the {field} dimension), found {len(cols)}")
        out[field] = cols
    return out or None


def check_same_features(expected: DataSpec, data: TrajectoryDataset, what: str = "the saved world") -> None:
    """Refuse ``data`` whose column names differ from those ``expected`` was trained on (where both are known)."""
    known, found = expected.feature_names or {}, data.feature_names or {}
    problems = []
    for field in FIELDS:
        if field in known and field in found and known[field] != found[field]:
            a, b = list(known[field]), list(found[field])
            how = " (the same names in another order)" if sorted(a) == sorted(b) else ""
            problems.append(f"{field}: expected columns {a} as {what}, found {b}{how}")
    if problems:
        raise ValueError("data: " + "; ".join(problems))


def _check_column_list(name: str, columns: Any) -> list[str]:
    if isinstance(columns, str):
        columns = [columns]
    if not isinstance(columns, Sequence) or len(columns) == 0:
        raise ValueError(f"{name}: expected a non-empty list of column names, found {columns!r}")
    return [str(c) for c in columns]


def _column_groups(obs: Any, act_a: Any, act_b: Any, episode: str, step: str) -> dict[str, list[str]]:
    """The three column lists, each column in one of them only and none of them the episode or step column."""
    groups = {"obs": _check_column_list("obs", obs), "act_a": _check_column_list("act_a", act_a),
              "act_b": _check_column_list("act_b", act_b)}
    seen: dict[str, str] = {episode: "episode", step: "step"}
    for field, cols in groups.items():
        for c in cols:
            if c in seen:
                raise ValueError(f"{field}: column {c!r} is already used as {seen[c]}; expected every column in "
                                 f"one role only")
            seen[c] = field
    return groups


@dataclass(frozen=True)
class Normalizer:
    """Affine map ``x -> (x - mean) / std`` per feature, fitted on the valid steps of a dataset.

    :param mean: per-feature mean, shape ``(dim,)``
    :param std: per-feature standard deviation, shape ``(dim,)``; constant features get ``std = 1``
    """

    mean: np.ndarray
    std: np.ndarray
    #: a continuous field has no discrete space
    space = None

    @property
    def width(self) -> int:
        """Number of normalised features (the field's dimension)."""
        return int(self.mean.shape[0])

    @classmethod
    def fit(cls, x: np.ndarray) -> Normalizer:
        """:param x: samples ``(n, dim)``"""
        mean = x.mean(axis=0).astype(np.float32)
        std = x.std(axis=0).astype(np.float32)
        std = np.where(std < 1e-6, 1.0, std).astype(np.float32)
        return cls(mean, std)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.mean) / self.std).astype(np.float32)

    def denormalize(self, x: np.ndarray) -> np.ndarray:
        return (x * self.std + self.mean).astype(np.float32)

    def log_scale(self) -> float:
        """``log |det|`` of the map from raw to normalised units: a raw density is the normalised one minus it."""
        return float(np.log(self.std).sum())


@dataclass(frozen=True)
class DataSpec:
    """What a reconstruction keeps of its training data to simulate and to be saved without the data.

    :param obs_dim: dimension of ``o_A``
    :param act_a_dim: dimension of ``a_A``
    :param act_b_dim: dimension of ``a_B``
    :param horizon: the longest episode length ``T``
    :param init_obs: first observation of every episode ``(n_episodes, obs_dim)``, the start states of
        simulated trajectories (Algorithm 1, line 7)
    :param lengths: episode lengths ``(n_episodes,)``; a simulated trajectory lasts as long as the real
        episode whose first state it starts from
    :param obs_norm: normaliser of ``o_A``
    :param act_a_norm: normaliser of ``a_A`` (:class:`CategoricalCoding` for a discrete ``a_A``)
    :param act_b_norm: normaliser of ``a_B`` (likewise)
    :param act_a_low: smallest logged ``a_A`` per dimension (raw units)
    :param act_a_high: largest logged ``a_A`` per dimension
    :param act_b_low: smallest logged ``a_B`` per dimension
    :param act_b_high: largest logged ``a_B`` per dimension
    :param feature_names: ``{"obs": names, "act_a": ..., "act_b": ...}`` of the training data's columns, where known
        (a field may be missing); saved with the world, checked against new data and used to read DataFrames
    """

    obs_dim: int
    act_a_dim: int
    act_b_dim: int
    horizon: int
    init_obs: np.ndarray
    lengths: np.ndarray
    obs_norm: Normalizer
    act_a_norm: Normalizer | CategoricalCoding
    act_b_norm: Normalizer | CategoricalCoding
    act_a_low: np.ndarray
    act_a_high: np.ndarray
    act_b_low: np.ndarray
    act_b_high: np.ndarray
    feature_names: dict[str, tuple[str, ...]] | None = None

    @property
    def act_a_space(self) -> spaces.Space | None:
        """``a_A``'s discrete space, ``None`` where it is continuous."""
        return self.act_a_norm.space

    @property
    def act_b_space(self) -> spaces.Space | None:
        """``a_B``'s discrete space, ``None`` where it is continuous."""
        return self.act_b_norm.space

    @property
    def act_a_width(self) -> int:
        """Number of normalised ``a_A`` features (``act_a_dim``, or its categories' total where discrete)."""
        return self.act_a_norm.width

    @property
    def act_b_width(self) -> int:
        """Number of normalised ``a_B`` features."""
        return self.act_b_norm.width

    def with_act_b_margin(self, margin: float) -> DataSpec:
        """This spec with ``a_B``'s range widened by ``margin`` times its width on each side (``0``: itself).

        The agents' action boxes are the logged ranges; a response that the logs often show exactly at the edge
        of its range sits where a Gaussian policy's samples are clipped, and a margin moves the clipping away.
        """
        if margin == 0 or self.act_b_space is not None:  # a discrete response has its categories, no edge
            return self
        width = self.act_b_high - self.act_b_low
        return replace(self, act_b_low=(self.act_b_low - margin * width).astype(self.act_b_low.dtype),
                       act_b_high=(self.act_b_high + margin * width).astype(self.act_b_high.dtype))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat dict of arrays, for ``np.savez`` (no pickle)."""
        out = {
            "dims": np.array([self.obs_dim, self.act_a_dim, self.act_b_dim, self.horizon], dtype=np.int64),
            "init_obs": self.init_obs,
            "lengths": self.lengths,
        }
        for name in ("act_a_low", "act_a_high", "act_b_low", "act_b_high"):
            out[name] = getattr(self, name)
        for name in ("obs_norm", "act_a_norm", "act_b_norm"):
            norm = getattr(self, name)
            if isinstance(norm, CategoricalCoding):
                out[f"{name}_space"] = np.array(space_to_json(norm.space))
                continue
            out[f"{name}_mean"] = norm.mean
            out[f"{name}_std"] = norm.std
        for field, names in (self.feature_names or {}).items():
            out[f"{field}_names"] = np.array(names, dtype=str)  # a unicode array: no pickle
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> DataSpec:
        obs_dim, act_a_dim, act_b_dim, horizon = (int(v) for v in arrays["dims"])
        norms = {n: CategoricalCoding(space_from_json(arrays[f"{n}_space"])) if f"{n}_space" in arrays  # type: ignore[arg-type]
                 else Normalizer(arrays[f"{n}_mean"], arrays[f"{n}_std"]) for n in ("obs_norm", "act_a_norm", "act_b_norm")}
        return cls(
            obs_dim=obs_dim,
            act_a_dim=act_a_dim,
            act_b_dim=act_b_dim,
            horizon=horizon,
            init_obs=arrays["init_obs"],
            lengths=arrays["lengths"],
            act_a_low=arrays["act_a_low"],
            act_a_high=arrays["act_a_high"],
            act_b_low=arrays["act_b_low"],
            act_b_high=arrays["act_b_high"],
            feature_names={f: tuple(str(n) for n in arrays[f"{f}_names"]) for f in FIELDS
                           if f"{f}_names" in arrays} or None,
            **norms,
        )


def _coding(space: spaces.Space | None, x: np.ndarray) -> tuple[Any, tuple[np.ndarray, np.ndarray]]:
    """An action field's normaliser and range from its valid steps ``x`` ``(n, dim)``: a continuous field's fitted
    normaliser and logged range, a discrete field's one-hot coding and every category of its space, seen or not."""
    if space is None:
        return Normalizer.fit(x), (x.min(axis=0), x.max(axis=0))
    counts = category_counts(space)
    return CategoricalCoding(space), (np.zeros(counts.size, np.float32), (counts - 1).astype(np.float32))


def _check_lengths(lengths: Any, n_episodes: int, horizon: int) -> np.ndarray:
    """The episodes' lengths as int64 ``(n_episodes,)``, each in ``[1, T]`` (``None``: all ``T``)."""
    if lengths is None:
        return np.full(n_episodes, horizon, dtype=np.int64)
    raw = np.asarray(lengths)
    if raw.shape != (n_episodes,):
        raise ValueError(f"lengths: expected shape ({n_episodes},), found {raw.shape}")
    if not np.issubdtype(raw.dtype, np.number) or raw.dtype == np.bool_:
        raise TypeError(f"lengths: expected integers, found dtype {raw.dtype}")
    if not np.all(np.isfinite(raw)) or np.any(raw != np.round(raw)):
        raise ValueError("lengths: expected whole numbers, found non-integer values")
    out = raw.astype(np.int64)
    bad = np.flatnonzero((out < 1) | (out > horizon))
    if bad.size:
        raise ValueError(f"lengths: expected values in [1, T={horizon}], found {out[bad[0]]} at episode {bad[0]}")
    return out


def _read_long(df: Any, episode: str, step: str, groups: dict[str, list[str]]) -> tuple[Any, ...]:
    """A long table checked and padded: ``(arrays per field, lengths, episode ids, kinds, category counts)``, the
    last two per column of each action field (see :func:`~sb3_demer.fields.column_values`)."""
    import pandas as pd

    if not isinstance(df, pd.DataFrame):
        raise TypeError(f"df: expected a pandas.DataFrame, found {type(df).__name__}")
    for field, col in (("episode", episode), ("step", step)):
        if col not in df.columns:
            raise ValueError(f"{field}: expected column {col!r}, found columns {list(df.columns)}")
    for field, cols in groups.items():
        missing = [c for c in cols if c not in df.columns]
        if missing:
            raise ValueError(f"{field}: expected columns {missing} in the table, found columns {list(df.columns)}")
    values = {c: column_values(field, c, df[c]) for field, cols in groups.items() for c in cols}
    if len(df) == 0:
        raise ValueError("df: expected at least one row, found an empty table")
    if df[episode].isna().any():
        raise ValueError(f"episode: column {episode!r} expected no missing ids, found {int(df[episode].isna().sum())}")
    steps = df[step].to_numpy()
    if not np.issubdtype(steps.dtype, np.number) or not np.all(np.isfinite(steps)) or np.any(steps != np.round(steps)):
        raise TypeError(f"step: column {step!r} expected integer steps, found dtype {df[step].dtype} or non-integers")
    steps = steps.astype(np.int64)

    out, lengths, uniques = _padded_from_long(df, episode, steps, groups, {c: v[0] for c, v in values.items()})
    kinds = {f: [values[c][1] for c in groups[f]] for f in ACTION_FIELDS}
    counts = {f: [values[c][2] for c in groups[f]] for f in ACTION_FIELDS}
    return out, lengths, uniques, kinds, counts


def _padded_from_long(df: Any, episode: str, steps: np.ndarray, groups: dict[str, list[str]],
                      values: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """A validated long table as padded ``(n_episodes, T, dim)`` arrays per field, the lengths and the sorted
    episode ids; refuses duplicate keys and gaps in an episode's steps."""
    import pandas as pd

    codes, uniques = pd.factorize(df[episode], sort=True)
    order = np.lexsort((steps, codes))
    codes_sorted, steps_sorted = codes[order], steps[order]
    same_ep = codes_sorted[1:] == codes_sorted[:-1]
    dup = same_ep & (steps_sorted[1:] == steps_sorted[:-1])
    if dup.any():
        i = int(np.flatnonzero(dup)[0])
        raise ValueError(
            f"step: expected one row per (episode, step), found duplicate key "
            f"({plain(uniques[codes_sorted[i]])!r}, {steps_sorted[i]})"
        )
    gap = same_ep & (steps_sorted[1:] != steps_sorted[:-1] + 1)
    if gap.any():
        i = int(np.flatnonzero(gap)[0])
        raise ValueError(
            f"step: expected consecutive steps within an episode, found {steps_sorted[i]} followed by "
            f"{steps_sorted[i + 1]} in episode {plain(uniques[codes_sorted[i]])!r}"
        )
    n_episodes = len(uniques)
    lengths = np.bincount(codes_sorted, minlength=n_episodes)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    position = np.arange(len(order)) - starts[codes_sorted]
    horizon = int(lengths.max())
    out = {}
    for field, cols in groups.items():
        arr = np.zeros((n_episodes, horizon, len(cols)), dtype=np.float32)
        arr[codes_sorted, position] = np.stack([values[c] for c in cols], axis=1)[order]
        out[field] = arr
    return out, lengths, np.asarray(uniques)


class TrajectoryDataset:
    """Logged episodes of platform observations ``o_A``, platform actions ``a_A`` and responses ``a_B``.

    Build one with :meth:`from_arrays`, :meth:`from_npz`, :meth:`from_dataframe` or :meth:`from_parquet`;
    each validates its input and raises a ``ValueError``/``TypeError`` naming the field, the expected and the
    found value before any training starts.

    .. code-block:: python

        data = TrajectoryDataset.from_arrays(obs=O, act_a=A, act_b=B)       # (n_episodes, T, dim) each
        train, test = data.split(test_fraction=0.2, seed=0)

    :param obs: ``(n_episodes, T, obs_dim)``
    :param act_a: ``(n_episodes, T, act_a_dim)``
    :param act_b: ``(n_episodes, T, act_b_dim)``
    :param lengths: ``(n_episodes,)`` number of valid steps per episode (default: all ``T``)
    :param episode_ids: optional ``(n_episodes,)`` identifiers kept for the user (e.g. driver ids)
    :param feature_names: optional ``{"obs": [...], "act_a": [...], "act_b": [...]}`` column names (any subset of
        the fields); the table loaders set them from their column lists. A world trained on named data keeps them:
        loading it with data whose names differ is refused, and its ``predict_*`` accept DataFrames
    :param act_a_space: ``a_A``'s space where declared: a ``gymnasium.spaces.Box`` (continuous, whatever the dtype)
        or ``Discrete`` / ``MultiDiscrete`` / ``MultiBinary`` (integer categories from 0); ``None``: inferred
        (integer or boolean arrays are discrete, see the module docstring)
    :param act_b_space: likewise for ``a_B``
    """

    def __init__(
        self,
        obs: np.ndarray,
        act_a: np.ndarray,
        act_b: np.ndarray,
        lengths: np.ndarray | None = None,
        episode_ids: np.ndarray | None = None,
        feature_names: dict[str, Sequence[str]] | None = None,
        act_a_space: spaces.Space | None = None,
        act_b_space: spaces.Space | None = None,
        _counts: dict[str, list[int]] | None = None,
        _kinds: dict[str, list[str]] | None = None,
    ) -> None:
        converted = {name: _as_float_array(name, value) for name, value in zip(FIELDS, (obs, act_a, act_b), strict=True)}
        arrays = {name: arr for name, (arr, _) in converted.items()}
        for name, arr in arrays.items():
            if arr.ndim != 3:
                raise ValueError(
                    f"{name}: expected a 3-d array (n_episodes, T, dim), found shape {arr.shape}"
                    + (" (add a trailing axis with x[..., None] for 1-dim features)" if arr.ndim == 2 else "")
                )
        n_episodes, horizon = arrays["obs"].shape[:2]
        for name in ("act_a", "act_b"):
            if arrays[name].shape[:2] != (n_episodes, horizon):
                raise ValueError(
                    f"{name}: expected leading shape (n_episodes, T) = {(n_episodes, horizon)} as in obs, "
                    f"found {arrays[name].shape[:2]}"
                )
        if n_episodes == 0:
            raise ValueError("obs: expected at least one episode, found n_episodes = 0")
        if horizon == 0:
            raise ValueError("obs: expected at least one step per episode, found T = 0")
        for name, arr in arrays.items():
            if arr.shape[2] == 0:
                raise ValueError(f"{name}: expected at least one feature, found dim = 0")

        lengths_arr = _check_lengths(lengths, n_episodes, horizon)
        if episode_ids is not None:
            episode_ids = np.array(episode_ids, copy=True)
            if episode_ids.shape != (n_episodes,):
                raise ValueError(f"episode_ids: expected shape ({n_episodes},), found {episode_ids.shape}")
        mask = np.arange(horizon)[None, :] < lengths_arr[:, None]

        def where(ep: int) -> str:
            return f"episode {plain(episode_ids[ep])!r} (row {ep})" if episode_ids is not None else f"episode {ep}"

        for name, arr in arrays.items():
            finite = np.isfinite(arr).all(axis=2) | ~mask
            if not finite.all():
                ep, t = np.argwhere(~finite)[0]
                raise ValueError(f"{name}: expected finite values, found NaN/inf at {where(ep)}, step {t} of the episode")
        feature_names = _check_feature_names(feature_names, {f: a.shape[2] for f, a in arrays.items()})
        self.spaces = {field: resolve_space(field, arrays[field], converted[field][1],
                                            {"act_a": act_a_space, "act_b": act_b_space}[field], mask, where,
                                            (feature_names or {}).get(field), (_counts or {}).get(field),
                                            (_kinds or {}).get(field)) for field in ACTION_FIELDS}

        self.obs = arrays["obs"]
        self.act_a = arrays["act_a"]
        self.act_b = arrays["act_b"]
        self.lengths = lengths_arr
        self.mask = mask
        self.feature_names = feature_names
        self.episode_ids = episode_ids

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_arrays(
        cls,
        obs: np.ndarray,
        act_a: np.ndarray,
        act_b: np.ndarray,
        lengths: np.ndarray | None = None,
        episode_ids: np.ndarray | None = None,
        obs_names: Sequence[str] | None = None,
        act_a_names: Sequence[str] | None = None,
        act_b_names: Sequence[str] | None = None,
        act_a_space: spaces.Space | None = None,
        act_b_space: spaces.Space | None = None,
    ) -> TrajectoryDataset:
        """From padded arrays ``(n_episodes, T, dim)``; see the class docstring.

        :param obs_names: names of the ``obs`` features (and likewise ``act_a_names``, ``act_b_names``), kept with
            the world (see ``feature_names``)
        :param act_a_space: ``a_A``'s space where declared (``None``: an integer or boolean array is discrete)
        :param act_b_space: likewise for ``a_B``
        """
        names = {f: n for f, n in (("obs", obs_names), ("act_a", act_a_names), ("act_b", act_b_names)) if n is not None}
        return cls(obs, act_a, act_b, lengths=lengths, episode_ids=episode_ids, feature_names=names or None,
                   act_a_space=act_a_space, act_b_space=act_b_space)

    @classmethod
    def from_npz(
        cls,
        path: str | os.PathLike,
        obs: str = "obs",
        act_a: str = "act_a",
        act_b: str = "act_b",
        lengths: str | None = "lengths",
    ) -> TrajectoryDataset:
        """From an ``.npz`` file holding padded arrays (loaded with ``allow_pickle=False``).

        :param path: file written by :meth:`to_npz` or ``np.savez``
        :param obs: key of the observation array, and likewise ``act_a``, ``act_b``
        :param lengths: key of the lengths array; ignored when the file has no such key

        A file written by :meth:`to_npz` keeps the discrete fields' spaces (keys ``act_a_space``, ``act_b_space``);
        otherwise the arrays' dtypes decide (see the class docstring).
        """
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"path: no such file {path!r}")
        try:
            with np.load(path, allow_pickle=False) as f:
                keys = set(f.files)
                for field, key in (("obs", obs), ("act_a", act_a), ("act_b", act_b)):
                    if key not in keys:
                        raise ValueError(f"{field}: expected key {key!r} in {path}, found keys {sorted(keys)}")
                arrays = {k: f[k] for k in (obs, act_a, act_b)}
                lens = f[lengths] if lengths is not None and lengths in keys else None
                declared = {field: space_from_json(f[f"{field}_space"]) if f"{field}_space" in keys else None
                            for field in ACTION_FIELDS}
        except ValueError as err:
            if "allow_pickle" in str(err) or "Object arrays" in str(err):
                raise TypeError(f"{path}: holds object arrays, which are refused (no pickle)") from err
            raise
        except (OSError, EOFError) as err:
            raise ValueError(f"path: {path!r} is not a readable .npz file ({err})") from err
        return cls(arrays[obs], arrays[act_a], arrays[act_b], lengths=lens,
                   act_a_space=declared["act_a"], act_b_space=declared["act_b"])

    @classmethod
    def from_dataframe(
        cls,
        df: Any,
        episode: str,
        step: str,
        obs: Sequence[str],
        act_a: Sequence[str],
        act_b: Sequence[str],
        act_a_space: spaces.Space | None = None,
        act_b_space: spaces.Space | None = None,
    ) -> TrajectoryDataset:
        """From a long-format table: one row per (episode, step), one column per feature.

        Rows are sorted by ``(episode, step)``; within an episode the steps must be consecutive integers
        (a gap would break the transition), and each ``(episode, step)`` key must appear once.  Feature columns may
        be numeric, boolean or pandas categorical (a categorical's codes ``0 .. len(categories) - 1`` are its
        values); an action field of integer, boolean or categorical columns is discrete unless declared otherwise.

        :param df: a ``pandas.DataFrame``
        :param episode: column with the episode id (e.g. ``"driver_id"``)
        :param step: column with the integer time step (e.g. ``"day"``)
        :param obs: columns of ``o_A``, and likewise ``act_a``, ``act_b``
        :param act_a_space: ``a_A``'s space where declared (see the class docstring); likewise ``act_b_space``
        """
        groups = _column_groups(obs, act_a, act_b, episode, step)
        out, lengths, uniques, kinds, counts = _read_long(df, episode, step, groups)
        return cls(out["obs"], out["act_a"], out["act_b"], lengths=lengths, episode_ids=uniques,
                   feature_names=groups, act_a_space=act_a_space, act_b_space=act_b_space, _counts=counts,
                   _kinds=kinds)

    @classmethod
    def from_parquet(
        cls,
        path: str | os.PathLike,
        episode: str,
        step: str,
        obs: Sequence[str],
        act_a: Sequence[str],
        act_b: Sequence[str],
        act_a_space: spaces.Space | None = None,
        act_b_space: spaces.Space | None = None,
    ) -> TrajectoryDataset:
        """From a long-format parquet file; reads only the named columns. See :meth:`from_dataframe`."""
        import pandas as pd

        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"path: no such file {path!r}")
        columns = [episode, step, *(c for cols in _column_groups(obs, act_a, act_b, episode, step).values()
                                    for c in cols)]
        try:
            import pyarrow.parquet as pq

            available = pq.read_schema(path).names
        except Exception as err:  # noqa: BLE001 - any reader failure means the file is not usable parquet
            raise ValueError(f"path: {path!r} is not a readable parquet file ({err})") from err
        missing = [c for c in columns if c not in available]
        if missing:
            raise ValueError(f"columns: expected {missing} in {path}, found columns {available}")
        df = pd.read_parquet(path, columns=list(dict.fromkeys(columns)))
        return cls.from_dataframe(df, episode=episode, step=step, obs=obs, act_a=act_a, act_b=act_b,
                                  act_a_space=act_a_space, act_b_space=act_b_space)

    # ------------------------------------------------------------------ export
    def to_npz(self, path: str | os.PathLike) -> None:
        """Write padded arrays and lengths to ``path`` (readable by :meth:`from_npz`)."""
        spaces_ = {f"{f}_space": np.array(space_to_json(self.spaces[f])) for f in ACTION_FIELDS}
        np.savez(path, obs=self.obs, act_a=self.act_a, act_b=self.act_b, lengths=self.lengths, **spaces_)

    def to_dataframe(
        self,
        episode: str = "episode",
        step: str = "step",
        obs: Sequence[str] | None = None,
        act_a: Sequence[str] | None = None,
        act_b: Sequence[str] | None = None,
    ) -> Any:
        """Long-format ``pandas.DataFrame`` (one row per valid step), the inverse of :meth:`from_dataframe`.

        Columns are named by the arguments, else by the dataset's ``feature_names``, else ``<field>_<i>``.  A discrete
        field's columns are pandas categoricals over all of the space's categories (booleans for ``MultiBinary``)."""
        import pandas as pd

        ep_idx, t_idx = np.nonzero(self.mask)
        ids = self.episode_ids if self.episode_ids is not None else np.arange(self.n_episodes)
        table: dict[str, Any] = {episode: ids[ep_idx], step: t_idx}
        for field, names in (("obs", obs), ("act_a", act_a), ("act_b", act_b)):
            arr = getattr(self, field)
            known = (self.feature_names or {}).get(field)
            names = list(names) if names is not None else list(known) if known else [f"{field}_{i}"
                                                                                     for i in range(arr.shape[2])]
            if len(names) != arr.shape[2]:
                raise ValueError(f"{field}: expected {arr.shape[2]} column names, found {len(names)}")
            space = self.spaces.get(field)
            for i, name in enumerate(names):
                table[name] = arr[ep_idx, t_idx, i]
                if isinstance(space, spaces.MultiBinary):
                    table[name] = table[name].astype(bool)
                elif space is not None:  # every category of the space, so that from_dataframe reads the same space
                    n = int(category_counts(space)[i])
                    table[name] = pd.Categorical(table[name].astype(np.int64), categories=range(n))
        return pd.DataFrame(table)

    # ------------------------------------------------------------------ views
    @property
    def n_episodes(self) -> int:
        return self.obs.shape[0]

    @property
    def horizon(self) -> int:
        return self.obs.shape[1]

    @property
    def n_steps(self) -> int:
        """Number of valid (logged) steps over all episodes."""
        return int(self.lengths.sum())

    @property
    def dims(self) -> tuple[int, int, int]:
        """``(obs_dim, act_a_dim, act_b_dim)``"""
        return self.obs.shape[2], self.act_a.shape[2], self.act_b.shape[2]

    @property
    def act_a_space(self) -> spaces.Space | None:
        """``a_A``'s discrete space (``None``: continuous)."""
        return self.spaces["act_a"]

    @property
    def act_b_space(self) -> spaces.Space | None:
        """``a_B``'s discrete space (``None``: continuous)."""
        return self.spaces["act_b"]

    def flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Valid steps stacked: ``obs (n_steps, obs_dim), act_a (n_steps, act_a_dim), act_b (n_steps, act_b_dim)``."""
        return self.obs[self.mask], self.act_a[self.mask], self.act_b[self.mask]

    def subset(self, index: np.ndarray) -> TrajectoryDataset:
        """Episodes ``index`` as a new dataset."""
        index = np.asarray(index)
        ids = self.episode_ids[index] if self.episode_ids is not None else None
        return TrajectoryDataset(self.obs[index], self.act_a[index], self.act_b[index], self.lengths[index], ids,
                                 self.feature_names, **{f"{f}_space": self.spaces[f] for f in ACTION_FIELDS})

    def split(self, test_fraction: float = 0.2, seed: int | None = 0) -> tuple[TrajectoryDataset, TrajectoryDataset]:
        """Episode-level random split into ``(train, test)``; both keep at least one episode."""
        train, test = self.split_index(test_fraction, seed)
        return self.subset(train), self.subset(test)

    def split_index(self, test_fraction: float = 0.2, seed: int | None = 0) -> tuple[np.ndarray, np.ndarray]:
        """The episodes of :meth:`split`'s ``(train, test)``, each sorted."""
        if not 0.0 < test_fraction < 1.0:
            raise ValueError(f"test_fraction: expected a value in (0, 1), found {test_fraction}")
        if self.n_episodes < 2:
            raise ValueError(f"n_episodes: expected at least 2 episodes to split, found {self.n_episodes}")
        perm = np.random.default_rng(seed).permutation(self.n_episodes)
        n_test = min(max(1, int(round(test_fraction * self.n_episodes))), self.n_episodes - 1)
        return np.sort(perm[n_test:]), np.sort(perm[:n_test])

    def spec(self) -> DataSpec:
        """Normalisers, action ranges, start states and lengths: what a reconstruction keeps of the data."""
        obs, act_a, act_b = self.flat()
        norms, ranges = zip(*(_coding(self.spaces[f], x) for f, x in (("act_a", act_a), ("act_b", act_b))),
                            strict=True)
        return DataSpec(
            obs_dim=obs.shape[1],
            act_a_dim=act_a.shape[1],
            act_b_dim=act_b.shape[1],
            horizon=self.horizon,
            init_obs=self.obs[:, 0].copy(),
            lengths=self.lengths.copy(),
            obs_norm=Normalizer.fit(obs),
            act_a_norm=norms[0],
            act_b_norm=norms[1],
            act_a_low=ranges[0][0],
            act_a_high=ranges[0][1],
            act_b_low=ranges[1][0],
            act_b_high=ranges[1][1],
            feature_names=self.feature_names,
        )

    def __len__(self) -> int:
        return self.n_episodes

    def __repr__(self) -> str:
        d_o, d_a, d_b = self.dims
        kinds = "".join(f", {f}_space={self.spaces[f]}" for f in ACTION_FIELDS if self.spaces[f] is not None)
        return (
            f"TrajectoryDataset(n_episodes={self.n_episodes}, horizon={self.horizon}, n_steps={self.n_steps}, "
            f"obs_dim={d_o}, act_a_dim={d_a}, act_b_dim={d_b}{kinds})"
        )


def concat(*datasets: TrajectoryDataset) -> TrajectoryDataset:
    """The episodes of several datasets with the same fields (two logged periods, the parts of a split) as one,
    in order, padded to the longest; episode ids are kept where every part has them."""
    if not datasets or not all(isinstance(d, TrajectoryDataset) for d in datasets):
        raise TypeError("datasets: expected one or more TrajectoryDatasets")
    first = datasets[0]
    for k, d in enumerate(datasets[1:], 1):
        for what, a, b in (("dims", first.dims, d.dims), ("feature_names", first.feature_names, d.feature_names),
                           *((f"{f}_space", first.spaces[f], d.spaces[f]) for f in ACTION_FIELDS)):
            if a != b:
                raise ValueError(f"{what}: dataset {k} has {b!r}, dataset 0 {a!r}; only datasets with the same "
                                 "fields can be joined")
    horizon = max(d.horizon for d in datasets)

    def padded(x: np.ndarray) -> np.ndarray:
        return np.pad(x, ((0, 0), (0, horizon - x.shape[1]), (0, 0)))

    arrays = [np.concatenate([padded(getattr(d, f)) for d in datasets]) for f in ("obs", "act_a", "act_b")]
    ids = (np.concatenate([d.episode_ids for d in datasets])
           if all(d.episode_ids is not None for d in datasets) else None)
    return TrajectoryDataset(*arrays, np.concatenate([d.lengths for d in datasets]), ids, first.feature_names,
                             **{f"{f}_space": first.spaces[f] for f in ACTION_FIELDS})
