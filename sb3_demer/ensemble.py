"""An ensemble of reconstructions: several rebuilt worlds of one method, their mean and their disagreement.

Members differ by seed and, with ``bootstrap=True``, by the logged episodes they see (a resample with replacement
of the episodes, one per member).  Where the logs are dense the members agree; where a platform policy goes where
the logs are thin, they disagree, and :class:`~sb3_demer.uncertainty.EnsembleDisagreement` measures it.  The
ensemble has the interface of one world (``predict_action_b``, ``log_prob_b``, ``predict``, ``make_env``,
``make_vec_env``), so anything that takes a world takes it.

.. code-block:: python

    ens = Ensemble("DEMER", data, my_transition, n_members=5, seed=0)
    ens.learn(2_000_000, workers=2, progress_bar=True)     # members in parallel worker processes
    ens.save("world_ensemble.zip")
    venv = ens.make_vec_env(256, my_platform_reward, penalty="ensemble", penalty_coef=1.0)
    policy = train_platform_policy(venv, total_timesteps=200_000)
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import tempfile
import warnings
import zipfile
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch as th

from sb3_demer.data import DataSpec, TrajectoryDataset
from sb3_demer.world import ExtrapolationWarning, RangeMonitor, columns_of, require_transition
from wrappers.common import PlatformReward, Transition

ENSEMBLE_FORMAT = 1


#: why members with a hidden memory are refused
MEMORY_REFUSED = ("hidden_memory: an ensemble scores its members' disagreement row by row, which a world with a "
                  "hidden memory (a state per trajectory) cannot answer; ensembles of such worlds are not supported")


def _method_name(method: str | type) -> str:
    from sb3_demer.methods import METHODS

    name = method if isinstance(method, str) else getattr(method, "method_name", repr(method))
    if name not in METHODS:
        raise ValueError(f"method: expected one of {list(METHODS)}, found {method!r}")
    return name


def bootstrap_episodes(data: TrajectoryDataset, seed: int) -> TrajectoryDataset:
    """A resample of ``data``'s episodes with replacement (as many as it has), in a fixed order for ``seed``."""
    idx = np.sort(np.random.default_rng(seed).integers(0, data.n_episodes, size=data.n_episodes))
    return data.subset(idx)


def _train_member(method: str, data: TrajectoryDataset, transition: Transition, kwargs: dict[str, Any], seed: int,
                  total_timesteps: int, path: str, tensorboard_log: str | None, tb_log_name: str, progress_bar: bool,
                  queue: Any = None, job: int = 0) -> str:
    """One member, trained and saved to ``path`` (in a worker process when the ensemble trains in parallel)."""
    from sb3_demer.methods import METHODS
    from sb3_demer.jobs import ProgressReporter

    model = METHODS[method](data, transition, seed=seed, tensorboard_log=tensorboard_log, **kwargs)
    callback = ProgressReporter(queue, job) if queue is not None else None
    model.learn(total_timesteps, callback=callback, tb_log_name=tb_log_name, progress_bar=progress_bar)
    model.save(path)
    return path


def _consensus(answers: np.ndarray, coding: Any) -> np.ndarray:
    """The members' answers ``(E, ..., dim)`` combined: their mean for a continuous field, the most frequent category
    per column for a discrete one (ties to the lowest; the one-hot rows summed over members)."""
    if coding.space is None:
        return answers.mean(axis=0)
    return coding.denormalize(coding.normalize(answers).sum(axis=0))


class Ensemble:
    """``E`` reconstructions of one method, trained on bootstrap resamples of the episodes with different seeds.

    :param method: ``"DEMER"``, ``"MAIL"``, ``"GAIL"``, ``"SUP"`` (or the class)
    :param data: the logged episodes
    :param transition: the predefined transition (a module-level function to train in worker processes)
    :param n_members: ``E`` (at least 2)
    :param bootstrap: each member sees a resample with replacement of the episodes (``False``: all of them; the
        members then differ by seed only)
    :param seed: member ``i`` is seeded ``seed + i`` and resamples with ``seed + 1000 + i``
    :param tensorboard_log: TensorBoard folder; member ``i`` logs the run ``<method>_member<i>``
    :param method_kwargs: the method's constructor arguments, the same for every member
    """

    def __init__(self, method: str | type, data: TrajectoryDataset, transition: Transition, n_members: int = 5,
                 bootstrap: bool = True, seed: int = 0, tensorboard_log: str | None = None,
                 **method_kwargs: Any) -> None:
        if not isinstance(data, TrajectoryDataset):
            raise TypeError(f"data: expected a TrajectoryDataset, found {type(data).__name__}")
        if not isinstance(n_members, int) or isinstance(n_members, bool) or n_members < 2:
            raise ValueError(f"n_members: expected an integer >= 2, found {n_members!r}")
        if not callable(transition):
            raise TypeError(f"transition: expected a callable (obs, act_a, act_b) -> next_obs, found {transition!r}")
        if method_kwargs.get("hidden_memory"):
            raise ValueError(MEMORY_REFUSED)
        self.method = _method_name(method)
        self.data, self.transition = data, transition
        self.n_members, self.bootstrap, self.seed = n_members, bool(bootstrap), int(seed)
        self.tensorboard_log, self.method_kwargs = tensorboard_log, dict(method_kwargs)
        self.members: list[Any] = []
        self._spec = data.spec()
        self.act_a_range = RangeMonitor(self._spec.act_a_low, self._spec.act_a_high)

    @classmethod
    def from_members(cls, members: Sequence[Any], spec: DataSpec | None = None,
                     transition: Transition | None = None) -> Ensemble:
        """An ensemble of reconstructions trained elsewhere (all of one method).

        :param spec: the statistics of the full logs (start states, action box); default: the first member's
        """
        if len(members) < 2:
            raise ValueError(f"members: expected at least 2 reconstructions, found {len(members)}")
        if any(getattr(m, "hidden_memory", False) for m in members):
            raise ValueError(MEMORY_REFUSED)
        methods = {m.world.method for m in members}
        if len(methods) != 1:
            raise ValueError(f"members: expected reconstructions of one method, found {sorted(methods)}")
        dims = {(m.spec.obs_dim, m.spec.act_a_dim, m.spec.act_b_dim) for m in members}
        if len(dims) != 1:
            raise ValueError(f"members: expected the same (obs, act_a, act_b) dims, found {sorted(dims)}")
        obj = cls.__new__(cls)
        obj.method, obj.data = methods.pop(), None
        obj.transition = transition or getattr(members[0], "transition", None)
        obj.n_members, obj.bootstrap, obj.seed = len(members), None, None
        obj.tensorboard_log, obj.method_kwargs = None, {}
        obj.members = list(members)
        obj._spec = spec or members[0].spec
        obj.act_a_range = RangeMonitor(obj._spec.act_a_low, obj._spec.act_a_high)
        return obj

    # ------------------------------------------------------------------ training
    def member_data(self, i: int) -> TrajectoryDataset:
        """The episodes member ``i`` trains on."""
        if self.data is None:
            raise ValueError("data: this ensemble was assembled or loaded without its training data")
        return bootstrap_episodes(self.data, self.seed + 1000 + i) if self.bootstrap else self.data

    def learn(self, total_timesteps: int, workers: int = 1, progress_bar: bool = False,
              tb_log_name: str | None = None, save_dir: str | None = None, engine: str = "process",
              address: str | None = None) -> Ensemble:
        """Train every member with the budget ``total_timesteps`` (as the method's ``learn``).

        :param workers: worker processes training members at once (one torch thread each); 1: one after another
            in this process
        :param save_dir: where the members' files are written (default: a temporary folder, removed afterwards)
        :param engine: ``"ray"``: the members are Ray tasks (on a cluster with ``address``), the ``[ray]`` extra;
            :func:`sb3_demer.tune.run_sweep` with ``ensemble=`` trains them as Tune trials with retries
        """
        from sb3_demer.jobs import run_jobs

        if not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: expected an integer >= 1, found {workers!r}")
        if workers > 1 or engine != "process":
            try:
                pickle.dumps(self.transition)
            except Exception as err:
                raise TypeError(f"transition: training in worker processes needs a picklable transition (a "
                                f"module-level function), found {self.transition!r}; or use workers=1") from err
        name = tb_log_name or self.method
        with tempfile.TemporaryDirectory() as tmp:
            folder = save_dir or tmp
            os.makedirs(folder, exist_ok=True)
            jobs = [(self.method, self.member_data(i), self.transition, self.method_kwargs, self.seed + i,
                     total_timesteps, os.path.join(folder, f"member{i}.zip"), self.tensorboard_log,
                     f"{name}_member{i}", progress_bar and workers <= 1) for i in range(self.n_members)]
            paths = run_jobs(_train_member, jobs, [total_timesteps] * self.n_members, workers, progress_bar,
                             f"{self.method} ensemble", engine, address)
            self.members = [self._load_member(p, self.transition) for p in paths]
        return self

    @staticmethod
    def _load_member(path: str, transition: Transition | None, device: str = "auto") -> Any:
        from sb3_demer.methods import load_any

        return load_any(path, transition=transition, device=device)

    def _require_members(self) -> list[Any]:
        if not self.members:
            raise RuntimeError("members: the ensemble is not trained yet; call learn() first")
        return self.members

    # ------------------------------------------------------------------ one world's interface
    @property
    def spec(self) -> DataSpec:
        """The statistics of the full logs: start states, lengths and the action box of the ensemble's envs."""
        return self._spec

    @property
    def learns_platform(self) -> bool:
        return all(m.learns_platform for m in self._require_members())

    @contextlib.contextmanager
    def _quiet_members(self, act_a: Any) -> Iterator[None]:
        """Check ``act_a`` against the full logs' range (this ensemble's :attr:`act_a_range`); inside, the members,
        whose bootstrap ranges are narrower, do not warn on their own."""
        self.act_a_range.check(np.asarray(columns_of("act_a", act_a, self.spec.feature_names), np.float32))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ExtrapolationWarning)
            yield

    def member_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                        generator: th.Generator | None = None) -> np.ndarray:
        """Every member's response, stacked: ``(E, n, act_b_dim)`` (``(E, act_b_dim)`` for one observation)."""
        members = self._require_members()
        with self._quiet_members(act_a):
            return np.stack([m.predict_action_b(obs, act_a, deterministic, generator) for m in members])

    def predict_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                         generator: th.Generator | None = None) -> np.ndarray:
        """The ensemble's response: the members' mean (``deterministic``; a discrete ``a_B``: the category most
        members answer, per column), or each row's response sampled from a member drawn at random for that row
        (MOPO's model rollouts)."""
        out = self.member_action_b(obs, act_a, deterministic, generator)
        if deterministic:
            return _consensus(out, self.spec.act_b_norm)
        if out.ndim == 2:  # one observation
            return out[int(th.randint(len(out), (1,), generator=generator))]
        pick = th.randint(out.shape[0], (out.shape[1],), generator=generator).numpy()
        return out[pick, np.arange(out.shape[1])]

    def log_prob_b(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray, n_samples: int = 64,
                   seed: int = 0, chunk: int = 8192) -> np.ndarray:
        """``log p(a_B | o_A, a_A)`` of the equal-weight mixture of the members, per row (raw units)."""
        members = self._require_members()
        with self._quiet_members(act_a):
            lps = np.stack([m.log_prob_b(obs, act_a, act_b, n_samples, seed, chunk) for m in members])
        return np.logaddexp.reduce(lps, axis=0) - np.log(len(lps))

    def predict_action_a(self, obs: np.ndarray, deterministic: bool = True,
                         generator: th.Generator | None = None) -> np.ndarray:
        """The members' learned platform policies: their mean action (``deterministic``; a discrete ``a_A``: the
        category most members choose), else one member's sample."""
        acts = np.stack([m.predict_action_a(obs, deterministic, generator) for m in self._require_members()])
        if deterministic:
            return _consensus(acts, self.spec.act_a_norm)
        return acts[int(th.randint(len(acts), (1,), generator=generator))]

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """SB3's ``predict`` for the members' platform policies (see :meth:`predict_action_a`)."""
        return self.predict_action_a(observation, deterministic=deterministic), state

    def discriminator_score(self) -> Any:
        """The members' discriminator scores averaged (DEMER, MAIL; see :meth:`Reconstruction.discriminator_score`)."""
        from sb3_demer.uncertainty import mean_score

        return mean_score([m.discriminator_score() for m in self._require_members()])

    def _require_transition(self, transition: Transition | None) -> Transition:
        return require_transition(transition, self.transition, "ensemble")

    def make_env(self, reward_fn: PlatformReward, transition: Transition | None = None,
                 deterministic_response: bool = False) -> Any:
        """The ensemble as a ``gymnasium.Env`` (each step's response from a random member)."""
        from sb3_demer.reconstructed_env import ReconstructedEnv

        return ReconstructedEnv(self, self._require_transition(transition), reward_fn, deterministic_response)

    def make_vec_env(self, n_envs: int, reward_fn: PlatformReward, transition: Transition | None = None,
                     deterministic_response: bool = False, seed: int | None = None, penalty: Any = "ensemble",
                     penalty_coef: float = 1.0, halt_threshold: float | None = None,
                     halt_penalty: float = 0.0) -> Any:
        """The ensemble as a batched SB3 ``VecEnv``: each step's response from a member drawn per trajectory, the
        reward penalised by ``penalty_coef`` x the members' disagreement (``penalty="ensemble"``, the default),
        their discriminator score (``"discriminator"``), their platform support (``"support"``), a callable or
        nothing (``None``); see
        :class:`~sb3_demer.reconstructed_env.ReconstructedVecEnv`."""
        from sb3_demer.reconstructed_env import penalised_vec_env

        return penalised_vec_env(self, self._require_transition(transition), reward_fn, n_envs, deterministic_response,
                                 seed, penalty, penalty_coef, halt_threshold, halt_penalty)

    # ------------------------------------------------------------------ save / load
    def save(self, path: str | os.PathLike) -> None:
        """One zip: ``ensemble.json``, the full logs' statistics (``spec.npz``) and every member's own file."""
        import io

        members = self._require_members()
        path = os.fspath(path)
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        meta = {"format": ENSEMBLE_FORMAT, "kind": "ensemble", "method": self.method, "n_members": len(members),
                "bootstrap": self.bootstrap, "seed": self.seed}
        with tempfile.TemporaryDirectory() as tmp:
            files = []
            for i, m in enumerate(members):
                files.append(os.path.join(tmp, f"member{i}.zip"))
                m.save(files[-1])
            buf = io.BytesIO()
            np.savez(buf, **self.spec.to_arrays())
            with zipfile.ZipFile(path + ".tmp", "w") as zf:
                zf.writestr("ensemble.json", json.dumps(meta))
                zf.writestr("spec.npz", buf.getvalue())
                for i, f in enumerate(files):
                    zf.write(f, f"members/member{i}.zip")
        os.replace(path + ".tmp", path)

    @classmethod
    def load(cls, path: str | os.PathLike, transition: Transition | None = None, device: str = "auto") -> Ensemble:
        """Read an ensemble written by :meth:`save` (never runs code from it)."""
        import io

        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"path: no such file {path!r}")
        try:
            with zipfile.ZipFile(path) as zf, tempfile.TemporaryDirectory() as tmp:
                names = zf.namelist()
                if "ensemble.json" not in names:
                    raise ValueError(f"path: {path!r} is not an ensemble (no ensemble.json); load a single "
                                     "reconstruction with sb3_demer.load_any")
                meta = json.loads(zf.read("ensemble.json"))
                if meta.get("format") != ENSEMBLE_FORMAT:
                    raise ValueError(f"{path}: ensemble format {meta.get('format')} is not supported (expected "
                                     f"{ENSEMBLE_FORMAT})")
                with np.load(io.BytesIO(zf.read("spec.npz")), allow_pickle=False) as f:
                    spec = DataSpec.from_arrays({k: f[k] for k in f.files})
                members = []
                for i in range(int(meta["n_members"])):
                    member = os.path.join(tmp, f"member{i}.zip")
                    with open(member, "wb") as out:
                        out.write(zf.read(f"members/member{i}.zip"))
                    members.append(cls._load_member(member, transition, device))
        except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as err:
            raise ValueError(f"{path}: not a complete ensemble file ({type(err).__name__}: {err})") from err
        obj = cls.from_members(members, spec, transition)
        obj.bootstrap, obj.seed = meta.get("bootstrap"), meta.get("seed")
        return obj

    def __len__(self) -> int:
        return len(self.members)

    def __repr__(self) -> str:
        return f"Ensemble(method={self.method}, n_members={len(self.members)}, bootstrap={self.bootstrap})"


__all__ = ["Ensemble", "bootstrap_episodes"]
