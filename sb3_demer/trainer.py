"""The adversarial trainer behind DEMER and MAIL: two SB3 agents and one discriminator, trained in turn.

Algorithm 1 of the paper, with SB3 parts:

.. code-block:: text

    for each iteration:
        for k in 1..K:                       # generator steps
            pi_hb: collect N simulated trajectories in JointAgentVecEnv  -> TRPO/PPO update
            pi_a : collect N simulated trajectories in PolicyAgentVecEnv -> TRPO/PPO update
        D: n_updates gradient steps per task (DiscriminatorCallback, after the K-th rollout of each agent)

Each agent is a plain SB3 ``OnPolicyAlgorithm``.  ``learn()`` is called **once** per training: it runs SB3's
own ``_setup_learn`` for both agents and then drives their ``collect_rollouts`` / ``train`` alternately.  So
each agent keeps one continuous ``num_timesteps``, learning-rate/clip schedule and TensorBoard curve instead
of restarting them at every alternation (the trap of calling ``learn()`` in a loop, see imitation #262).
"""

from __future__ import annotations

import copy
import io
import json
import os
import pickle
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import HParam, Logger, configure
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.utils import configure_logger, get_device
from stable_baselines3.common.vec_env import VecMonitor
from torch import nn

from sb3_demer import checkpoint
from sb3_demer.bootstrap import BatchedTimeoutBootstrap
from sb3_demer.data import DataSpec, TrajectoryDataset
from sb3_demer.discriminator import CompatibleDiscriminator, DiscriminatorCallback
from sb3_demer.policies import ConfounderPolicy
from sb3_demer.progress import progress_bar as progress_bar_for
from sb3_demer.run_logger import PrefixedLogger
from wrappers import JointAgentVecEnv, PolicyAgentVecEnv
from wrappers.simulated import PolicySampler, Transition, check_transition_output

FORMAT_VERSION = 1

#: Algorithm defaults on top of SB3's, per algorithm name; ``agent_kwargs`` overrides them.
ALGO_DEFAULTS: dict[str, dict[str, Any]] = {
    "TRPO": {"gamma": 0.99, "gae_lambda": 0.95, "target_kl": 0.01, "n_critic_updates": 10},
    "PPO": {"gamma": 0.99, "gae_lambda": 0.95, "n_epochs": 10, "learning_rate": 3e-4},
}


def resolve_algo(algo: str | type[OnPolicyAlgorithm]) -> tuple[str, type[OnPolicyAlgorithm]]:
    """``"TRPO"``, ``"PPO"``, ``"A2C"`` or any ``OnPolicyAlgorithm`` subclass -> ``(name, class)``."""
    if isinstance(algo, type):
        if not issubclass(algo, OnPolicyAlgorithm):
            raise TypeError(f"algo: expected an SB3 OnPolicyAlgorithm subclass, found {algo.__name__}")
        return algo.__name__, algo
    name = str(algo).upper()
    if name == "TRPO":
        from sb3_contrib import TRPO

        return name, TRPO
    if name in ("PPO", "A2C"):
        import stable_baselines3

        return name, getattr(stable_baselines3, name)
    raise ValueError(f"algo: expected 'TRPO', 'PPO', 'A2C' or an OnPolicyAlgorithm class, found {algo!r}")


@dataclass
class AgentSlot:
    """One learning agent: its name (TensorBoard prefix), discriminator task, env and SB3 algorithm."""

    name: str
    role: str
    env: VecMonitor
    model: OnPolicyAlgorithm
    callback: BaseCallback | None = None
    iteration: int = 0


class _ForwardCallback(BaseCallback):
    """Hands each agent's callback events to a user callback that was initialised once with the trainer.

    SB3 re-initialises a callback with whichever algorithm ``_setup_learn`` belongs to; a user callback given to
    :meth:`AdversarialReconstruction.learn` should instead see the whole reconstruction as ``self.model``.
    """

    def __init__(self, target: BaseCallback) -> None:
        super().__init__()
        self.target = target

    def _init_callback(self) -> None:
        pass

    def _on_rollout_start(self) -> None:
        self.target.on_rollout_start()

    def _on_step(self) -> bool:
        self.target.update_locals(self.locals)
        return self.target.on_step()

    def _on_rollout_end(self) -> None:
        self.target.update_locals(self.locals)
        self.target.on_rollout_end()


class AdversarialReconstruction:
    """Base of :class:`~sb3_demer.DEMER` and :class:`~sb3_demer.MAIL` (and of GAIL: ``learn_platform=False``).

    :param data: logged episodes (``o_A``, ``a_A``, ``a_B``)
    :param transition: the predefined transition ``transition(obs, act_a, act_b) -> next_obs``, batched numpy
        arrays in raw units (``(n, obs_dim)``, ``(n, act_a_dim)``, ``(n, act_b_dim)`` -> ``(n, obs_dim)``)
    :param algo: ``"TRPO"`` (paper), ``"PPO"``, ``"A2C"`` or any SB3 ``OnPolicyAlgorithm`` class; trains both agents
    :param hidden_dim: dimension of the hidden action ``a_H`` (``None``: the dimension of ``a_A``, paper §3;
        ``0``: no confounder)
    :param n_envs: ``N``, trajectories simulated per generator step and agent
    :param n_generator_steps: ``K``, generator steps per discriminator step
    :param net_arch: hidden layers of ``pi_a``, ``pi_h``, ``pi_b`` and of the critics (paper: ``[64, 64]``)
    :param joint_net_arch: hidden layers of ``pi_b``; ``None`` uses ``net_arch`` (MAIL doubles it)
    :param disc_net_arch: hidden layers of the discriminator (paper: as the policies)
    :param activation_fn: activation of all networks (paper: tanh)
    :param disc_kwargs: passed to :class:`~sb3_demer.discriminator.DiscriminatorCallback`
        (``n_updates``, ``batch_size``, ``learning_rate``, ``max_logit``, ``reward_form``)
    :param agent_kwargs: passed to the SB3 algorithm of both agents (over :data:`ALGO_DEFAULTS`)
    :param policy_kwargs: extra ``policy_kwargs`` of both agents' policies (e.g. ``log_std_init``)
    :param bc_warmstart_epochs: epochs of behaviour cloning of both agents before adversarial training (0: off)
    :param learn_platform: learn ``pi_a`` (``False``: replay the logged ``a_A``, as GAIL does)
    :param act_b_margin: widen ``a_B``'s action box beyond the logged range by this fraction of the range on each
        side (``0``: the logged range).  A response often logged exactly at the edge of its range (a saturated
        rule) otherwise sits where the joint policy's samples are clipped; on the toy world ``0.1`` cut DEMER's
        response error (README).  Keep ``0`` where the range is physical (counts, hours)
    :param tensorboard_log: folder of TensorBoard runs (``None``: no TensorBoard)
    :param seed: seed of everything (agents, envs, discriminator)
    :param device: torch device (``"auto"``: cuda if available)
    :param verbose: 0 silent, 1 SB3's stdout tables
    """

    #: TensorBoard run name prefix and file ``kind`` tag
    method_name: ClassVar[str] = "Reconstruction"

    def __init__(
        self,
        data: TrajectoryDataset,
        transition: Transition,
        algo: str | type[OnPolicyAlgorithm] = "TRPO",
        hidden_dim: int | None = None,
        n_envs: int = 200,
        n_generator_steps: int = 3,
        net_arch: list[int] | None = None,
        joint_net_arch: list[int] | None = None,
        disc_net_arch: list[int] | None = None,
        activation_fn: str = "tanh",
        disc_kwargs: dict[str, Any] | None = None,
        agent_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        bc_warmstart_epochs: int = 0,
        learn_platform: bool = True,
        act_b_margin: float = 0.0,
        tensorboard_log: str | None = None,
        seed: int | None = None,
        device: str = "auto",
        verbose: int = 0,
    ) -> None:
        if not isinstance(data, TrajectoryDataset):
            raise TypeError(f"data: expected a TrajectoryDataset, found {type(data).__name__}")
        if not callable(transition):
            raise TypeError(f"transition: expected a callable (obs, act_a, act_b) -> next_obs, found {transition!r}")
        spec = data.spec()
        if hidden_dim is None:
            hidden_dim = spec.act_a_dim
        self.config = {
            "algo": resolve_algo(algo)[0] if not isinstance(algo, type) else algo.__name__,
            "hidden_dim": int(hidden_dim),
            "n_envs": int(n_envs),
            "n_generator_steps": int(n_generator_steps),
            "net_arch": list(net_arch) if net_arch is not None else [64, 64],
            "joint_net_arch": list(joint_net_arch) if joint_net_arch is not None else None,
            "disc_net_arch": list(disc_net_arch) if disc_net_arch is not None else None,
            "activation_fn": activation_fn,
            "disc_kwargs": dict(disc_kwargs or {}),
            "agent_kwargs": dict(agent_kwargs or {}),
            "policy_kwargs": dict(policy_kwargs or {}),
            "bc_warmstart_epochs": int(bc_warmstart_epochs),
            "learn_platform": bool(learn_platform),
            "act_b_margin": float(act_b_margin),
            "seed": seed,
        }
        self._validate_config()
        spec = spec.with_act_b_margin(self.config["act_b_margin"])
        self._check_transition(data, transition)
        self.data = data
        self._build(spec, transition, algo, tensorboard_log, device, verbose)

    # ------------------------------------------------------------------ construction
    def _validate_config(self) -> None:
        c = self.config
        for name in ("n_envs", "n_generator_steps"):
            if c[name] < 1:
                raise ValueError(f"{name}: expected an integer >= 1, found {c[name]}")
        if c["hidden_dim"] < 0:
            raise ValueError(f"hidden_dim: expected an integer >= 0, found {c['hidden_dim']}")
        if not (np.isfinite(c["act_b_margin"]) and c["act_b_margin"] >= 0):
            raise ValueError(f"act_b_margin: expected a finite value >= 0, found {c['act_b_margin']}")
        if c["bc_warmstart_epochs"] < 0:
            raise ValueError(f"bc_warmstart_epochs: expected >= 0, found {c['bc_warmstart_epochs']}")
        if c["activation_fn"] not in ACTIVATIONS:
            raise ValueError(f"activation_fn: expected one of {sorted(ACTIVATIONS)}, found {c['activation_fn']!r}")
        for name in ("net_arch", "joint_net_arch", "disc_net_arch"):
            arch = c[name]
            if arch is not None and (not arch or any(int(h) < 1 for h in arch)):
                raise ValueError(f"{name}: expected a non-empty list of positive layer sizes, found {arch}")

    @staticmethod
    def _check_transition(data: TrajectoryDataset, transition: Transition) -> None:
        """Call the transition once on logged steps, so a wrong output shape fails before training."""
        obs, act_a, act_b = (x[: min(8, len(x))] for x in data.flat())
        inputs = (obs.copy(), act_a.copy(), act_b.copy())
        try:
            out = transition(*inputs)
        except Exception as err:
            raise ValueError(f"transition: calling it on {obs.shape[0]} logged steps raised {err!r}") from err
        check_transition_output(out, obs.shape[0], obs.shape[1])

    def _build(self, spec: DataSpec, transition: Transition | None, algo: str | type[OnPolicyAlgorithm],
               tensorboard_log: str | None, device: str, verbose: int) -> None:
        c = self.config
        self.spec = spec
        self.transition = transition
        self.tensorboard_log = tensorboard_log
        self.verbose = verbose
        self.device = get_device(device)
        self.algo_name, algo_class = resolve_algo(algo)
        seed = c["seed"]
        act = ACTIVATIONS[c["activation_fn"]]
        horizon = int(spec.lengths.max())
        kwargs = {**ALGO_DEFAULTS.get(self.algo_name, {}), **c["agent_kwargs"]}
        if "batch_size" in _init_args(algo_class):
            kwargs.setdefault("batch_size", max(2, c["n_envs"] * horizon // 4))
        sub_seed = lambda k: None if seed is None else seed + k  # noqa: E731

        # The joint agent pi_hb (observes <o_A, a_A, eps>, acts a_B).
        joint_env = JointAgentVecEnv(spec, transition, c["n_envs"], c["hidden_dim"], seed=sub_seed(100))
        joint_arch = c["joint_net_arch"] or c["net_arch"]
        joint_policy_kwargs = {
            "obs_act_dim": spec.obs_dim + spec.act_a_dim,
            "hidden_dim": c["hidden_dim"],
            "hidden_net_arch": c["net_arch"],
            "net_arch": {"pi": joint_arch, "vf": c["net_arch"]},
            "activation_fn": act,
            **c["policy_kwargs"],
        }
        joint = algo_class(ConfounderPolicy, VecMonitor(joint_env), n_steps=horizon, policy_kwargs=joint_policy_kwargs,
                           seed=sub_seed(0), device=self.device, verbose=verbose, **kwargs)
        self.slots = [AgentSlot("pi_hb", "hb", joint.env, joint)]  # type: ignore[arg-type]

        self.joint_model = joint
        self.policy_a_model: OnPolicyAlgorithm | None = None
        envs = [joint_env]
        if c["learn_platform"]:
            # The policy agent pi_a (observes o_A, acts a_A).
            policy_env = PolicyAgentVecEnv(spec, transition, c["n_envs"], c["hidden_dim"], seed=sub_seed(200))
            policy_a = algo_class("MlpPolicy", VecMonitor(policy_env), n_steps=horizon,
                                  policy_kwargs={"net_arch": {"pi": c["net_arch"], "vf": c["net_arch"]},
                                                 "activation_fn": act, **c["policy_kwargs"]},
                                  seed=sub_seed(1), device=self.device, verbose=verbose, **kwargs)
            self.policy_a_model = policy_a
            self.slots.append(AgentSlot("pi_a", "a", policy_a.env, policy_a))  # type: ignore[arg-type]
            joint_env.set_policy_a(policy_a.policy, policy_a.action_space)
            policy_env.set_joint_policy(joint.policy, joint.action_space)
            envs.append(policy_env)
        elif self.data is not None:
            # No platform agent (GAIL): the logged platform actions are replayed as a static environment.
            joint_env.set_replay(spec.act_a_norm.normalize(self.data.act_a))

        disc = CompatibleDiscriminator(spec.obs_dim, spec.act_a_dim, spec.act_b_dim,
                                       net_arch=c["disc_net_arch"] or c["net_arch"], activation_fn=act)
        real = self._real_samples()
        self.disc_callback = DiscriminatorCallback(
            disc, real, tasks=tuple(s.role for s in self.slots), n_generator_steps=c["n_generator_steps"],
            seed=sub_seed(300), device=self.device, **c["disc_kwargs"],
        )
        self.disc_callback.step_fn = lambda: self.num_timesteps
        for env in envs:
            env.reward_fn = self.disc_callback.reward
        self._logger: Logger | None = None
        self._custom_logger = False
        #: bootstrap truncated trajectories with one batched value call (see :mod:`sb3_demer.bootstrap`)
        self.batched_bootstrap = True
        self.num_timesteps_by_agent = {s.name: 0 for s in self.slots}

    def _real_samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The training data's valid steps, normalised (empty when loaded without data)."""
        if self.data is None:
            return (np.zeros((0, self.spec.obs_dim), np.float32), np.zeros((0, self.spec.act_a_dim), np.float32),
                    np.zeros((0, self.spec.act_b_dim), np.float32))
        return self._normalise(self.data)

    def _normalise(self, data: TrajectoryDataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Valid steps of ``data`` in the agents' normalised units."""
        obs, act_a, act_b = data.flat()
        s = self.spec
        return s.obs_norm.normalize(obs), s.act_a_norm.normalize(act_a), s.act_b_norm.normalize(act_b)

    # ------------------------------------------------------------------ SB3-like API
    @property
    def num_timesteps(self) -> int:
        """Simulated steps collected so far by all learning agents together."""
        return int(sum(s.model.num_timesteps for s in self.slots))

    @property
    def logger(self) -> Logger:
        if self._logger is None:
            self._logger = configure_logger(self.verbose, None, "", True)
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        """Use ``logger`` (from ``stable_baselines3.common.logger.configure``) for all agents and ``D``."""
        self._logger = logger
        self._custom_logger = True

    def get_env(self) -> VecMonitor:
        """The first learning agent's training env (what ``BaseCallback.training_env`` points to)."""
        return self.slots[0].env

    @property
    def steps_per_iteration(self) -> int:
        """Simulated steps of one iteration: ``K`` generator steps x agents x ``N`` x horizon."""
        return self.config["n_generator_steps"] * len(self.slots) * self.config["n_envs"] * int(self.spec.lengths.max())

    def learn(
        self,
        total_timesteps: int,
        callback: BaseCallback | Callable | list | None = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        checkpoint_dir: str | None = None,
        checkpoint_every: int = 10,
        resume_from: str | None = None,
    ) -> AdversarialReconstruction:
        """Train all agents and the discriminator.

        :param total_timesteps: simulated environment steps, summed over the learning agents (DEMER/MAIL: both
            ``pi_hb`` and ``pi_a``).  One iteration (``K`` generator steps and one discriminator step) costs
            :attr:`steps_per_iteration` ``= K * 2 * N * T`` steps, e.g. 9,600 with the paper's
            ``K=3, N=200, T=8``; training stops after the first iteration that reaches the total.
        :param callback: SB3 callback(s), called at every step of every agent, with this reconstruction as
            ``self.model``
        :param log_interval: dump each agent's SB3 logs every ``log_interval`` of its updates
        :param tb_log_name: TensorBoard run name (default: the method name)
        :param reset_num_timesteps: start the step counters (and a new TensorBoard run) from zero
        :param progress_bar: show a tqdm progress bar over ``total_timesteps``
        :param checkpoint_dir: write a resumable checkpoint ``<checkpoint_dir>/latest.zip`` (atomically) every
            ``checkpoint_every`` iterations and at the end; ``None``: no checkpoints
        :param checkpoint_every: iterations between checkpoints
        :param resume_from: a checkpoint written by an earlier, interrupted ``learn``: its weights, optimisers,
            counters, simulator and RNG states are restored and training continues to that call's target (its
            ``total_timesteps``) in the same TensorBoard run; this call's ``total_timesteps`` is then ignored
        """
        if self.data is None:
            raise ValueError("data: this world was loaded without its training data; pass data= to load() to train")
        if int(total_timesteps) < 1:
            raise ValueError(f"total_timesteps: expected >= 1, found {total_timesteps}")
        if checkpoint_every < 1:
            raise ValueError(f"checkpoint_every: expected >= 1, found {checkpoint_every}")
        tb_log_name = tb_log_name or self.method_name
        resumed = self._read(resume_from) if resume_from is not None else None
        if resumed is not None:
            if resumed["train_state"] is None:
                raise ValueError(f"resume_from: {resume_from} is a saved world, not a checkpoint written by learn()")
            differ = sorted(k for k in set(self.config) | set(resumed["meta"]["config"])
                            if json.dumps(self.config.get(k), default=repr)
                            != json.dumps(resumed["meta"]["config"].get(k), default=repr))
            if differ:
                raise ValueError(f"resume_from: the checkpoint was trained with other settings {differ}")
            self._apply_states(resumed["states"], resumed["meta"])
            extra = resumed["train_state"][0]["extra"]
            reset_num_timesteps = False
        if not self._custom_logger:
            if resumed is not None and extra.get("log_dir"):
                self._logger = configure(extra["log_dir"], ["tensorboard"] + (["stdout"] if self.verbose else []))
            else:
                self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        self.disc_callback.disc_logger = self.logger
        user_cb = self._init_user_callback(callback)
        per_agent = -(-int(total_timesteps) // len(self.slots))
        for slot in self.slots:
            slot.model.set_logger(PrefixedLogger(self.logger, f"{slot.name}/"))
            callbacks: list[BaseCallback] = [self.disc_callback]
            if self.batched_bootstrap:
                callbacks.append(BatchedTimeoutBootstrap())
            if user_cb is not None:
                callbacks.append(_ForwardCallback(user_cb))
            _, slot.callback = slot.model._setup_learn(per_agent, CallbackList(callbacks), reset_num_timesteps,
                                                       tb_log_name, progress_bar=False)
            slot.callback.on_training_start(locals(), globals())
            if reset_num_timesteps:
                slot.iteration = 0
        if resumed is not None:
            checkpoint.restore(self, *resumed["train_state"])
            target = int(extra["target"])
        else:
            target = self.num_timesteps + int(total_timesteps)
        if reset_num_timesteps:
            self._log_hparams()
            if self.config["bc_warmstart_epochs"] > 0:
                self.pretrain_bc(self.config["bc_warmstart_epochs"])
        if user_cb is not None:
            user_cb.on_training_start(locals(), globals())

        def save_checkpoint() -> None:
            if checkpoint_dir is not None:
                os.makedirs(checkpoint_dir, exist_ok=True)
                state = checkpoint.capture(self, {"target": target, "log_dir": self.logger.get_dir()})
                self.save(os.path.join(checkpoint_dir, "latest.zip"), training_state=state)

        start = self.num_timesteps
        bar = progress_bar_for(target - start, progress_bar, "step", self.method_name)
        stop, iteration = False, 0
        try:
            while not stop and self.num_timesteps < target:
                for _ in range(self.config["n_generator_steps"]):
                    for slot in self.slots:  # pi_hb first, then pi_a (paper §3.1)
                        before = self.num_timesteps
                        stop = not self._generator_step(slot, log_interval, checkpoint_dir)
                        bar.update(self.num_timesteps - before)
                        if stop:
                            break
                    if stop:
                        break
                iteration += 1
                if not stop and (iteration % checkpoint_every == 0 or self.num_timesteps >= target):
                    save_checkpoint()
        finally:
            bar.close()
        for slot in self.slots:
            assert slot.callback is not None
            slot.callback.on_training_end()
        if user_cb is not None:
            user_cb.on_training_end()
        self.logger.dump(self.num_timesteps)
        return self

    def _generator_step(self, slot: AgentSlot, log_interval: int, checkpoint_dir: str | None = None) -> bool:
        """One rollout and one update of one agent, exactly as one iteration of SB3's ``learn`` loop.

        The update is guarded: if it leaves a non-finite parameter, the pre-update weights are put back, saved as
        ``last_good.zip`` (in ``checkpoint_dir``, else the log folder or the working directory) and training stops
        with a ``FloatingPointError`` naming the agent and the step.
        """
        model = slot.model
        assert slot.callback is not None
        if not model.collect_rollouts(slot.env, slot.callback, model.rollout_buffer, n_rollout_steps=model.n_steps):
            return False
        slot.iteration += 1
        model._update_current_progress_remaining(model.num_timesteps, model._total_timesteps)
        if log_interval and slot.iteration % log_interval == 0:
            model.dump_logs(slot.iteration)
        good = (copy.deepcopy(model.policy.state_dict()), copy.deepcopy(model.policy.optimizer.state_dict()))
        model.train()
        if not all(th.isfinite(p).all() for p in model.policy.parameters()):
            model.policy.load_state_dict(good[0])
            model.policy.optimizer.load_state_dict(good[1])
            folder = checkpoint_dir or self.logger.get_dir() or os.getcwd()
            os.makedirs(folder, exist_ok=True)
            path = os.path.join(folder, "last_good.zip")
            self.save(path)
            raise FloatingPointError(
                f"{slot.name}: non-finite parameters after its update {slot.iteration} at num_timesteps "
                f"{self.num_timesteps}; the weights before that update were saved to {path}"
            )
        return True

    def _init_user_callback(self, callback: Any) -> BaseCallback | None:
        if callback is None:
            return None
        if isinstance(callback, list):
            callback = CallbackList(callback)
        elif not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        callback.init_callback(self)  # type: ignore[arg-type]
        return callback

    def _log_hparams(self) -> None:
        flat = {k: (v if isinstance(v, int | float | str | bool) else json.dumps(v, default=repr))
                for k, v in self.config.items()}
        flat["method"] = self.method_name
        flat["algo_name"] = self.algo_name
        self.logger.record("hparams", HParam(flat, {"disc/loss_hb": 0.0}), exclude=("stdout", "log", "json", "csv"))
        self.logger.dump(0)

    # ------------------------------------------------------------------ behaviour-cloning warm start
    def pretrain_bc(self, n_epochs: int, batch_size: int = 256, learning_rate: float = 1e-3) -> dict[str, float]:
        """Maximum-likelihood warm start of the learning agents' actors on the logged data.

        ``pi_a`` maximises ``log pi_a(a_A | o_A)``; ``pi_hb`` maximises ``log pi_hb(a_B | o_A, a_A, eps)`` with fresh
        ``eps ~ N(0, I)`` per sample.  Critics are left alone.  Returns the final negative log-likelihoods.
        """
        if self.data is None:
            raise ValueError("data: this world was loaded without its training data; pass data= to load()")
        samples = tuple(th.as_tensor(x, device=self.device) for x in self._real_samples())
        gen = th.Generator().manual_seed(0 if self.config["seed"] is None else self.config["seed"])
        out = {}
        for slot in self.slots:
            opt = th.optim.Adam(actor_parameters(slot.model.policy), lr=learning_rate)
            n = samples[0].shape[0]
            last = float("nan")
            for _ in range(n_epochs):
                perm = th.randperm(n, generator=gen).to(self.device)
                for i in range(0, n, batch_size):
                    loss = self._nll(slot, *(x[perm[i : i + batch_size]] for x in samples), generator=gen)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    last = loss.item()
            out[slot.name] = last
            self.logger.record(f"bc/{slot.name}_nll", last)
        self.logger.dump(self.num_timesteps)
        return out

    def _nll(self, slot: AgentSlot, obs: th.Tensor, act_a: th.Tensor, act_b: th.Tensor,
             generator: th.Generator | None = None) -> th.Tensor:
        """Mean negative log-likelihood of logged (normalised) actions under ``slot``'s policy.

        For the joint policy each sample gets fresh exogenous noise ``eps``, so this is the likelihood given one
        draw of the hidden action (a stochastic estimate whose gradient is unbiased for that objective).
        """
        if slot.role == "a":
            x, y = obs, act_a
        else:
            eps = th.randn(obs.shape[0], self.config["hidden_dim"], generator=generator).to(self.device)
            x, y = th.cat([obs, act_a, eps], dim=1), act_b
        _, log_prob, _ = slot.model.policy.evaluate_actions(x, y)
        return -log_prob.mean()

    # ------------------------------------------------------------------ predictions (raw units in and out)
    def _obs_batch(self, name: str, x: Any, dim: int) -> np.ndarray:
        arr = np.asarray(x, dtype=np.float32)
        if arr.ndim == 1:
            arr = arr[None]
        if arr.ndim != 2 or arr.shape[1] != dim:
            raise ValueError(f"{name}: expected shape (n, {dim}), found {np.shape(x)}")
        if not np.isfinite(arr).all():
            raise ValueError(f"{name}: expected finite values, found NaN/inf")
        return arr

    def _sample(self, model: BaseAlgorithm, obs_n: np.ndarray, deterministic: bool,
                generator: th.Generator | None) -> np.ndarray:
        """Normalised actions of an agent for normalised observations, clipped to its action space."""
        return PolicySampler(model.policy, model.action_space)(obs_n, generator, deterministic)

    def predict_action_a(self, obs: np.ndarray, deterministic: bool = True,
                         generator: th.Generator | None = None) -> np.ndarray:
        """Platform actions of the learned ``pi_a``: ``obs`` ``(n, obs_dim)`` -> ``a_A`` ``(n, act_a_dim)``."""
        if self.policy_a_model is None:
            raise NotImplementedError(f"{self.method_name} learns no platform policy: its platform acts from the data")
        obs = self._obs_batch("obs", obs, self.spec.obs_dim)
        act = self._sample(self.policy_a_model, self.spec.obs_norm.normalize(obs), deterministic, generator)
        return self.spec.act_a_norm.denormalize(act)

    def _joint_input(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        obs = self._obs_batch("obs", obs, self.spec.obs_dim)
        act_a = self._obs_batch("act_a", act_a, self.spec.act_a_dim)
        if act_a.shape[0] != obs.shape[0]:
            raise ValueError(f"act_a: expected {obs.shape[0]} rows as obs, found {act_a.shape[0]}")
        return np.concatenate([self.spec.obs_norm.normalize(obs), self.spec.act_a_norm.normalize(act_a)], axis=1)

    def predict_action_b(self, obs: np.ndarray, act_a: np.ndarray, deterministic: bool = True,
                         generator: th.Generator | None = None) -> np.ndarray:
        """Responses of the learned joint policy ``pi_hb``: ``(n, obs_dim), (n, act_a_dim)`` -> ``(n, act_b_dim)``.

        :param deterministic: the hidden action at its mean (``eps = 0``) and ``a_B`` at its mean; otherwise
            both are sampled
        """
        x = self._joint_input(obs, act_a)
        eps = np.zeros((x.shape[0], self.config["hidden_dim"]), np.float32)
        if not deterministic:
            eps = th.randn(eps.shape, generator=generator).numpy()
        act = self._sample(self.joint_model, np.concatenate([x, eps], axis=1), deterministic, generator)
        return self.spec.act_b_norm.denormalize(act)

    @th.no_grad()
    def log_prob_b(self, obs: np.ndarray, act_a: np.ndarray, act_b: np.ndarray, n_samples: int = 64,
                   seed: int = 0, chunk: int = 8192) -> np.ndarray:
        """``log p(a_B | o_A, a_A)`` per row ``(n,)``, in raw units (densities of the unclipped Gaussians).

        With a hidden confounder the hidden action is marginalised by Monte Carlo:
        ``log (1/S) sum_s p(a_B | o_A, a_A, eps_s)`` with ``S = n_samples`` draws of ``eps`` (log-mean-exp); without
        one (MAIL, GAIL, SUP) the Gaussian is exact and ``n_samples`` is ignored.
        """
        x = self._joint_input(obs, act_a)
        y = self.spec.act_b_norm.normalize(self._obs_batch("act_b", act_b, self.spec.act_b_dim))
        if y.shape[0] != x.shape[0]:
            raise ValueError(f"act_b: expected {x.shape[0]} rows as obs, found {y.shape[0]}")
        hid = self.config["hidden_dim"]
        s = n_samples if hid > 0 else 1
        gen = th.Generator().manual_seed(seed)
        policy = self.joint_model.policy
        out = []
        for i in range(0, x.shape[0], chunk):
            xb, yb = th.as_tensor(x[i : i + chunk]), th.as_tensor(y[i : i + chunk])
            m = xb.shape[0]
            eps = th.randn(s, m, hid, generator=gen)
            inp = th.cat([xb.expand(s, m, -1), eps], dim=2).reshape(s * m, -1).to(self.device)
            lp = policy.get_distribution(inp).log_prob(yb.repeat(s, 1).to(self.device)).reshape(s, m)
            out.append((th.logsumexp(lp, dim=0) - np.log(s)).cpu().numpy())
        # normalised -> raw units: p_raw(y) = p_norm((y - mean) / std) / prod(std)
        return np.concatenate(out) - float(np.log(self.spec.act_b_norm.std).sum())

    @th.no_grad()
    def log_prob_a(self, obs: np.ndarray, act_a: np.ndarray) -> np.ndarray:
        """``log pi_a(a_A | o_A)`` per row ``(n,)`` in raw units (learned platform policy only)."""
        if self.policy_a_model is None:
            raise NotImplementedError(f"{self.method_name} learns no platform policy: its platform acts from the data")
        x = th.as_tensor(self.spec.obs_norm.normalize(self._obs_batch("obs", obs, self.spec.obs_dim)))
        y = th.as_tensor(self.spec.act_a_norm.normalize(self._obs_batch("act_a", act_a, self.spec.act_a_dim)))
        lp = self.policy_a_model.policy.get_distribution(x.to(self.device)).log_prob(y.to(self.device))
        return lp.cpu().numpy() - float(np.log(self.spec.act_a_norm.std).sum())

    # ------------------------------------------------------------------ the rebuilt world
    def make_env(self, reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                 transition: Transition | None = None, deterministic_response: bool = False) -> Any:
        """The reconstructed world as a ``gymnasium.Env`` for training a new platform policy.

        The platform acts ``a_A`` (raw units, within the logged range), the learned ``pi_hb`` responds, the
        transition moves the state, ``reward_fn(obs, act_a, act_b) -> (n,)`` scores the step.

        :param reward_fn: the platform's batched reward
        :param transition: overrides the transition given at construction/load
        :param deterministic_response: respond with the mean response instead of sampling
        """
        from sb3_demer.reconstructed_env import ReconstructedEnv

        return ReconstructedEnv(self, self._require_transition(transition), reward_fn,
                                deterministic_response=deterministic_response)

    def make_vec_env(self, n_envs: int, reward_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                     transition: Transition | None = None, deterministic_response: bool = False,
                     seed: int | None = None) -> Any:
        """The reconstructed world for ``n_envs`` trajectories at once, as a batched SB3 ``VecEnv``.

        Same semantics as :meth:`make_env`, one call of the response model per step for all trajectories.
        """
        from sb3_demer.reconstructed_env import ReconstructedVecEnv

        return ReconstructedVecEnv(self, self._require_transition(transition), reward_fn, n_envs,
                                   deterministic_response, seed)

    def _require_transition(self, transition: Transition | None) -> Transition:
        transition = transition or self.transition
        if transition is None:
            raise ValueError("transition: this world was loaded without a transition; pass transition=")
        return transition

    # ------------------------------------------------------------------ save / load
    def save(self, path: str | os.PathLike, training_state: tuple[dict, dict, dict] | None = None) -> None:
        """Write both agents (``pi_h`` included), their optimisers, ``D``, normalisers, spaces and config to one zip.

        Tensors are stored as state dicts (``torch.load(weights_only=True)``), everything else as JSON or ``.npz``;
        nothing in the file is executable.  The file is written to ``<path>.tmp`` and renamed, so an interrupted
        write never leaves a corrupt file at ``path``.

        :param training_state: what :func:`sb3_demer.checkpoint.capture` returns, for a resumable checkpoint
        """
        path = os.fspath(path)
        meta = {
            "format_version": FORMAT_VERSION,
            "method": self.method_name,
            "algo": self.algo_name,
            "config": self.config,
            "num_timesteps": {s.name: int(s.model.num_timesteps) for s in self.slots},
            "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        tensors = {
            "joint": self.joint_model.policy.state_dict(),
            "joint_optimizer": self.joint_model.policy.optimizer.state_dict(),
            **{f"disc_{k}": v for k, v in self.disc_callback.state().items()},
        }
        if self.policy_a_model is not None:
            tensors["policy_a"] = self.policy_a_model.policy.state_dict()
            tensors["policy_a_optimizer"] = self.policy_a_model.policy.optimizer.state_dict()
        arrays = {"spec": self.spec.to_arrays()}
        if training_state is not None:
            json_state, arrays["train_state"], tensors["train_state"] = training_state
        tmp = f"{path}.tmp"
        os.makedirs(os.path.dirname(os.fspath(path)) or ".", exist_ok=True)  # as SB3's save does
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            # Values JSON cannot hold (a schedule function, say) are kept as their repr, for information only.
            zf.writestr("meta.json", json.dumps(meta, indent=2, default=repr))
            if training_state is not None:
                zf.writestr("train_state.json", json.dumps(json_state))
            for name, group in arrays.items():
                buf = io.BytesIO()
                np.savez(buf, **group)
                zf.writestr(f"{name}.npz", buf.getvalue())
            for name, state in tensors.items():
                buf = io.BytesIO()
                th.save(state, buf)
                zf.writestr(f"{name}.pt", buf.getvalue())
        os.replace(tmp, path)

    @classmethod
    def _read(cls, path: str | os.PathLike) -> dict[str, Any]:
        """Parse a saved file without building anything: ``meta``, ``spec``, ``states`` and ``train_state``."""
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"path: no such file {path!r}")
        try:
            with zipfile.ZipFile(path) as zf:
                meta = json.loads(zf.read("meta.json"))
                if meta.get("format_version") != FORMAT_VERSION:
                    raise ValueError(f"{path}: expected format_version {FORMAT_VERSION}, found "
                                     f"{meta.get('format_version')!r}; re-save it with the matching sb3_demer")
                if meta.get("method") != cls.method_name:
                    raise ValueError(f"{path}: holds a {meta.get('method')} model, not {cls.method_name}; "
                                     f"use {meta.get('method')}.load")
                npz = {}
                for name in ("spec", "train_state"):
                    if f"{name}.npz" in zf.namelist():
                        with np.load(io.BytesIO(zf.read(f"{name}.npz")), allow_pickle=False) as f:
                            npz[name] = {k: f[k] for k in f.files}
                # weights_only: tensors and plain containers only, no code objects (see SB3's own loading)
                states = {n[:-3]: th.load(io.BytesIO(zf.read(n)), map_location="cpu", weights_only=True)
                          for n in zf.namelist() if n.endswith(".pt")}
                train_json = json.loads(zf.read("train_state.json")) if "train_state.json" in zf.namelist() else None
        except (zipfile.BadZipFile, KeyError, EOFError, json.JSONDecodeError, RuntimeError, OSError,
                pickle.UnpicklingError) as err:
            raise ValueError(f"{path}: not a complete, safe sb3_demer file ({type(err).__name__}: {err})") from err
        train_state = None
        if train_json is not None:
            train_state = (train_json, npz.get("train_state", {}), states.pop("train_state"))
        return {"meta": meta, "spec": DataSpec.from_arrays(npz["spec"]), "states": states, "train_state": train_state}

    def _apply_states(self, states: dict[str, Any], meta: dict[str, Any]) -> None:
        if self.policy_a_model is not None:
            self.policy_a_model.policy.load_state_dict(states["policy_a"])
            self.policy_a_model.policy.optimizer.load_state_dict(states["policy_a_optimizer"])
        self.joint_model.policy.load_state_dict(states["joint"])
        self.joint_model.policy.optimizer.load_state_dict(states["joint_optimizer"])
        self.disc_callback.discriminator.load_state_dict(states["disc_discriminator"])
        self.disc_callback.optimizer.load_state_dict(states["disc_optimizer"])
        for slot in self.slots:
            slot.model.num_timesteps = int(meta["num_timesteps"].get(slot.name, 0))

    @classmethod
    def load(cls, path: str | os.PathLike, data: TrajectoryDataset | None = None,
             transition: Transition | None = None, device: str = "auto",
             tensorboard_log: str | None = None, verbose: int = 0) -> AdversarialReconstruction:
        """Rebuild a saved reconstruction; never executes code from the file.

        :param path: file written by :meth:`save` (or a checkpoint)
        :param data: the training data, needed only to continue training
        :param transition: the transition, needed to simulate (``make_env``, further training)
        """
        content = cls._read(path)
        spec, meta = content["spec"], content["meta"]
        obj = cls.__new__(cls)
        obj.config = meta["config"]
        obj.data = data
        if data is not None and data.dims != (spec.obs_dim, spec.act_a_dim, spec.act_b_dim):
            raise ValueError(f"data: expected dims {(spec.obs_dim, spec.act_a_dim, spec.act_b_dim)} as the saved "
                             f"world, found {data.dims}")
        obj._build(spec, transition, meta["algo"], tensorboard_log, device, verbose)
        obj._apply_states(content["states"], meta)
        return obj


ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


def actor_parameters(policy: nn.Module) -> list[nn.Parameter]:
    """The actor's parameters, by the rule sb3-contrib's TRPO uses: names without "value"."""
    return [p for n, p in policy.named_parameters() if "value" not in n]


def _init_args(cls: type) -> set[str]:
    import inspect

    return set(inspect.signature(cls.__init__).parameters)
