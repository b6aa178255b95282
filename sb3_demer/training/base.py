"""What both trainers share: the TensorBoard logger, user callbacks, the hyper-parameter table, torch threads."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import Any

import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import HParam, Logger, configure
from stable_baselines3.common.utils import configure_logger, get_device

from sb3_demer.data import TrajectoryDataset
from sb3_demer.serialization import SavedFile, read_file
from wrappers.common import Transition, check_transition_output


def check_transition(data: TrajectoryDataset, transition: Transition) -> None:
    """Call the transition once on logged steps, so a wrong output fails before any training."""
    if not callable(transition):
        raise TypeError(f"transition: expected a callable (obs, act_a, act_b) -> next_obs, found {transition!r}")
    obs, act_a, act_b = (x[: min(8, len(x))] for x in data.flat())
    try:
        out = transition(obs.copy(), act_a.copy(), act_b.copy())
    except Exception as err:
        raise ValueError(f"transition: calling it on {obs.shape[0]} logged steps raised {err!r}; it must be batched: "
                         f"(n, {obs.shape[1]}), (n, {act_a.shape[1]}), (n, {act_b.shape[1]}) arrays -> "
                         f"(n, {obs.shape[1]})") from err
    check_transition_output(out, obs.shape[0], obs.shape[1])


@contextlib.contextmanager
def torch_threads(n_threads: int | None) -> Iterator[None]:
    """Run the block with ``n_threads`` torch threads (``None``: torch's own setting), then put the setting back.

    Why a default of one thread: these networks are small, and a training that shares the cores with another one
    (a second run, an evaluation) runs up to 14x slower with torch's default of one thread per core, from
    oversubscription (``python -m benchmarks.run``, "threads under load").
    """
    if n_threads is None:
        yield
        return
    before = th.get_num_threads()
    th.set_num_threads(int(n_threads))
    try:
        yield
    finally:
        th.set_num_threads(before)


def init_user_callback(callback: BaseCallback | Callable | list | None, model: Any) -> BaseCallback | None:
    """SB3's callback conventions (a callback, a list of them or a function), initialised once with ``model``."""
    if callback is None:
        return None
    if isinstance(callback, list):
        callback = CallbackList(callback)
    elif not isinstance(callback, BaseCallback):
        callback = ConvertCallback(callback)
    callback.init_callback(model)
    return callback


class TrainerBase:
    """Logger, threads and runtime options of a trainer (not saved: they do not change what is learned).

    :param tensorboard_log: folder of TensorBoard runs (``None``: no TensorBoard)
    :param device: torch device (``"auto"``: cuda if available)
    :param verbose: 0 silent, 1 SB3's stdout tables
    :param n_threads: torch threads while ``learn`` runs (``None``: leave torch's setting)
    """

    def __init__(self, tensorboard_log: str | None = None, device: str | th.device = "auto", verbose: int = 0,
                 n_threads: int | None = 1) -> None:
        if n_threads is not None and int(n_threads) < 1:
            raise ValueError(f"n_threads: expected an integer >= 1 or None, found {n_threads}")
        self.tensorboard_log, self.verbose, self.n_threads = tensorboard_log, verbose, n_threads
        self.device = get_device(device)
        self._logger: Logger | None = None
        self._custom_logger = False

    @property
    def logger(self) -> Logger:
        if self._logger is None:
            self._logger = configure_logger(self.verbose, None, "", True)
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        """Use ``logger`` (from ``stable_baselines3.common.logger.configure``) instead of a TensorBoard run."""
        self._logger = logger
        self._custom_logger = True

    def _open_run(self, tb_log_name: str, reset_num_timesteps: bool, log_dir: str | None = None) -> None:
        """A new TensorBoard run ``<tensorboard_log>/<tb_log_name>_<k>``, or ``log_dir`` continued (a resume)."""
        if self._custom_logger:
            return
        if log_dir:
            self._logger = configure(log_dir, ["tensorboard"] + (["stdout"] if self.verbose else []))
        else:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)

    def settings(self) -> dict[str, Any]:
        """Every setting that shapes what is learned, flat (the hyper-parameter table; the resume check)."""
        raise NotImplementedError

    def _saved_settings(self, saved: SavedFile) -> dict[str, Any]:
        """:meth:`settings` as a saved file recorded them, through the configurations (settings added since
        compare at their defaults)."""
        raise NotImplementedError

    def _read_checkpoint(self, path: str | os.PathLike, method: str) -> SavedFile:
        """A checkpoint written by ``learn`` of this version with this trainer's settings, or a clear refusal."""
        saved = read_file(path, method=method)
        if not saved.is_checkpoint:
            raise ValueError(f"resume_from: {os.fspath(path)} is a saved world, not a checkpoint written by learn()")
        if saved.meta["format_version"] != 2:
            raise ValueError(f"resume_from: {os.fspath(path)} is a format-{saved.meta['format_version']} checkpoint; "
                             f"resume it with the sb3_demer version that wrote it (its weights load as a world)")
        ours, theirs = self.settings(), self._saved_settings(saved)
        differ = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
        if differ:
            raise ValueError(f"resume_from: the checkpoint was trained with other settings {differ}")
        return saved

    def _log_hparams(self, settings: dict[str, Any], metric: str) -> None:
        """The settings as TensorBoard's hyper-parameter table (non-scalar values as JSON text)."""
        import json

        flat = {k: (v if isinstance(v, int | float | str | bool) else json.dumps(v, default=repr))
                for k, v in settings.items()}
        # recorded now, written with the first dump (a dump of it alone leaves stdout an empty table to warn about)
        self.logger.record("hparams", HParam(flat, {metric: 0.0}), exclude=("stdout", "log", "json", "csv"))
