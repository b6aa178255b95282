"""How an action field's values are coded: continuous, or discrete categories read one-hot.

``a_A`` and ``a_B`` may each be continuous (a ``Box``) or discrete: one integer category ``0 .. n - 1`` per column,
the field's space ``Discrete(n)`` (one column), ``MultiDiscrete(nvec)`` or ``MultiBinary(d)``.  A field is
discrete when declared so (``act_a_space=``, ``act_b_space=``) or, undeclared, when its array or every one of its
table columns holds integers, booleans or pandas categories (the categories seen: ``max + 1`` per integer column, 2
per boolean, the categorical's own list); a float column makes it continuous, and a field mixing the two is refused
(SB3 has no mixed action distribution).  A discrete field's normalised units are one-hot (:class:`CategoricalCoding`),
what the other agent, the discriminator and the hidden confounder read; its own agent acts in the space itself.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from wrappers.common import DISCRETE_SPACES, category_counts, to_actions, to_features


def plain(value: Any) -> Any:
    """A numpy scalar as the Python value it holds (for readable messages)."""
    return value.item() if isinstance(value, np.generic) else value


def space_to_json(space: spaces.Space | None) -> str:
    """A field's space as JSON (``"null"`` for a continuous field), to save it without pickle."""
    if space is None:
        return "null"
    if isinstance(space, spaces.Discrete):
        return json.dumps({"type": "Discrete", "n": int(space.n)})
    if isinstance(space, spaces.MultiDiscrete):
        return json.dumps({"type": "MultiDiscrete", "nvec": np.asarray(space.nvec).reshape(-1).tolist()})
    return json.dumps({"type": "MultiBinary", "n": int(np.prod(space.shape))})


def space_from_json(text: str) -> spaces.Space | None:
    d = json.loads(str(text))
    if d is None:
        return None
    if d["type"] == "Discrete":
        return spaces.Discrete(int(d["n"]))
    if d["type"] == "MultiDiscrete":
        return spaces.MultiDiscrete(np.asarray(d["nvec"], np.int64))
    return spaces.MultiBinary(int(d["n"]))


def check_declared_space(field: str, space: Any, dim: int | None = None) -> spaces.Space | None:
    """A user's ``act_a_space`` / ``act_b_space``: a ``Box`` (continuous: ``None``) or a discrete space whose
    columns match ``dim`` (where known), categories from 0."""
    if space is None or isinstance(space, spaces.Box):
        if space is not None and dim is not None and space.shape != (dim,):
            raise ValueError(f"{field}_space: expected a Box of shape ({dim},) (the {field} columns), found {space}")
        return None
    if not isinstance(space, DISCRETE_SPACES):
        raise TypeError(f"{field}_space: expected a gymnasium Box, Discrete, MultiDiscrete or MultiBinary, found "
                        f"{space!r}")
    if isinstance(space, spaces.Discrete) and int(space.start) != 0:
        raise ValueError(f"{field}_space: expected categories starting at 0, found {space} (start={space.start}); "
                         f"shift the codes to 0 .. n - 1")
    if isinstance(space, (spaces.MultiDiscrete, spaces.MultiBinary)) and len(space.shape) != 1:
        raise ValueError(f"{field}_space: expected a 1-d {type(space).__name__}, found shape {space.shape}")
    counts = category_counts(space)
    if (counts < 2).any():
        raise ValueError(f"{field}_space: expected at least 2 categories per column, found {counts.tolist()}")
    if dim is not None and counts.size != dim:
        raise ValueError(f"{field}_space: {space} has {counts.size} column(s), found {dim} {field} column(s)")
    return space


def infer_space(field: str, kinds: Sequence[str], counts: Sequence[int], columns: Sequence[str]) -> spaces.Space | None:
    """A field's space from its columns' kinds (``"float"``, ``"int"``, ``"bool"``, ``"category"``) and category
    counts: ``None`` (continuous) when every column is a float, a discrete space when none is; refused when mixed."""
    cont = [c for c, k in zip(columns, kinds, strict=True) if k == "float"]
    if len(cont) == len(kinds):
        return None
    if cont:
        disc = [c for c, k in zip(columns, kinds, strict=True) if k != "float"]
        raise ValueError(f"{field}: columns {disc} are discrete (integer, boolean or categorical) and {cont} "
                         f"continuous; a field is either all continuous or all discrete (SB3 has no mixed action "
                         f"distribution): declare {field}_space=gymnasium.spaces.Box(...) to treat them all as "
                         f"continuous, or cast the discrete ones to float")
    counts = [max(2, int(c)) for c in counts]
    if all(k == "bool" for k in kinds):
        return spaces.MultiBinary(len(kinds))
    if len(kinds) == 1:
        return spaces.Discrete(counts[0])
    return spaces.MultiDiscrete(np.asarray(counts, np.int64))


def check_categories(field: str, arr: np.ndarray, space: spaces.Space, mask: np.ndarray, where: Any,
                     columns: Sequence[str] | None = None) -> None:
    """Refuse a discrete field's values that are not its categories: a non-integer (a float in a column declared
    discrete), a negative value (a negative count) or one past the last category, naming the column and the step.

    :param arr: ``(n_episodes, T, dim)``; :param mask: valid steps ``(n_episodes, T)``
    :param where: ``where(episode_row) -> str``, the user's name for an episode
    """
    counts = category_counts(space)
    names = list(columns) if columns is not None else [f"column {i}" for i in range(counts.size)]
    for what, bad in (("a non-integer value", arr != np.round(arr)), ("a negative category (count)", arr < 0),
                      ("a category out of range", arr >= counts)):
        bad = bad & mask[..., None]
        if bad.any():
            ep, t, j = np.argwhere(bad)[0]
            col = repr(names[j]) if columns is not None else names[j]
            raise ValueError(f"{field}: {col} takes the categories 0 .. {counts[j] - 1} ({space}), found {what}, "
                             f"{plain(arr[ep, t, j])}, at {where(ep)}, step {t}")


@dataclass(frozen=True)
class CategoricalCoding:
    """A discrete field's normalised units: each column's category ``0 .. n - 1`` one-hot.

    ``normalize`` maps raw codes ``(..., dim)`` to one-hot rows ``(..., width)``, ``width`` the categories' total;
    ``denormalize`` maps one-hot (or any score) rows back to the codes (the largest score per column).

    :param space: the field's ``Discrete``, ``MultiDiscrete`` or ``MultiBinary`` space
    """

    space: spaces.Space

    @property
    def width(self) -> int:
        return int(category_counts(self.space).sum())

    @property
    def dim(self) -> int:
        return int(category_counts(self.space).size)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        lead = x.shape[:-1]
        return to_features(self.space, x.reshape(-1, self.dim)).reshape(*lead, self.width)

    def denormalize(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        lead = x.shape[:-1]
        codes = np.asarray(to_actions(self.space, x.reshape(-1, self.width)))
        return codes.reshape(*lead, self.dim).astype(np.float32)

    def log_scale(self) -> float:
        """Probabilities of categories need no change of units: 0."""
        return 0.0


def resolve_space(field: str, arr: np.ndarray, dtype_kind: str, declared: Any, mask: np.ndarray,
                  where: Callable[[int], str], columns: Sequence[str] | None = None,
                  counts: Sequence[int] | None = None, kinds: Sequence[str] | None = None) -> spaces.Space | None:
    """An action field's space (``None``: continuous), declared or inferred, its values checked against it.

    :param arr: the field's values ``(n_episodes, T, dim)`` (float32); :param dtype_kind: what the user's array held
        (``"float"``, ``"int"``, ``"bool"``); :param declared: the user's ``<field>_space`` (``None``: infer)
    :param counts: the table loaders' categories per column; :param kinds: their kinds per column
    """
    space = check_declared_space(field, declared, arr.shape[2])
    if space is None and declared is None:  # undeclared: the array's (or the columns') kinds decide
        kinds = list(kinds or [dtype_kind] * arr.shape[2])
        valid = arr[mask]
        if any(k != "float" for k in kinds) and (valid < 0).any():
            j = int(np.flatnonzero((valid < 0).any(axis=0))[0])
            ep, t = np.argwhere((arr[..., j] < 0) & mask)[0]
            col = repr(columns[j]) if columns else f"column {j}"
            raise ValueError(f"{field}: {col} holds integer categories (counts), which start at 0; found the negative "
                             f"value {plain(arr[ep, t, j])} at {where(ep)}, step {t} (declare "
                             f"{field}_space=gymnasium.spaces.Box(...) if it is a continuous quantity)")
        seen = list(counts or [int(valid[:, j].max()) + 1 if valid.size else 2 for j in range(arr.shape[2])])
        space = infer_space(field, kinds, seen, list(columns) if columns else [f"column {j}"
                                                                               for j in range(arr.shape[2])])
    if space is not None:
        check_categories(field, arr, space, mask, where, columns)
    return space


def column_values(field: str, name: str, col: Any) -> tuple[np.ndarray, str, int]:
    """A table column's values as float64, its kind (``"float"``, ``"int"``, ``"bool"``, ``"category"``) and its
    number of categories (``max + 1`` for integers, 2 for booleans, the categorical's own; 0 for floats)."""
    import pandas as pd

    api = pd.api.types
    if isinstance(col.dtype, pd.CategoricalDtype):
        codes = col.cat.codes.to_numpy()
        if (codes < 0).any():
            raise ValueError(f"{field}: categorical column {name!r} expected no missing values, found "
                             f"{int((codes < 0).sum())}")
        return codes.astype(np.float64), "category", len(col.cat.categories)
    if col.dtype == object:
        types = sorted({type(v).__name__ for v in col.dropna()})
        what = f"mixed types {types}" if len(types) > 1 else f"values of type {types[0] if types else 'None'}"
        raise TypeError(f"{field}: column {name!r} expected numeric, boolean or categorical values, found {what} "
                        f"(dtype object); convert it, e.g. df[{name!r}].astype('category') for labels")
    if not (api.is_numeric_dtype(col) or api.is_bool_dtype(col)):
        raise TypeError(f"{field}: column {name!r} expected numeric, boolean or categorical, found dtype {col.dtype}")
    kind = "bool" if api.is_bool_dtype(col) else "int" if api.is_integer_dtype(col) else "float"
    values = col.to_numpy(dtype=np.float64, na_value=np.nan)  # a missing value is refused as non-finite, by step
    finite = values[np.isfinite(values)]
    count = 2 if kind == "bool" else int(finite.max()) + 1 if kind == "int" and finite.size else 0
    return values, kind, count
