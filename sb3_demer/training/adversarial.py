"""The adversarial trainer behind DEMER, MAIL and GAIL: Algorithm 1 of the paper with SB3 agents.

.. code-block:: text

    for each iteration:
        for k in 1..K:                          # generator steps
            pi_hb: N simulated trajectories in JointAgentVecEnv  -> TRPO/PPO update
            pi_a : N simulated trajectories in PolicyAgentVecEnv -> TRPO/PPO update
        D: n_updates gradient steps per task on the samples the simulators recorded in their K-th rollout

Composition, not inheritance: the trainer takes the logs, the transition and one configuration per component,
and builds a :class:`~sb3_demer.world.ReconstructedWorld` (the networks it trains and hands out), the shared
:class:`~sb3_demer.discriminator.DiscriminatorCallback` (every simulator's reward), the simulators with their
collaborators, and one :class:`~sb3_demer.training.agents.Agent` per learning agent.  GAIL is the same trainer with
one agent and the logged platform actions replayed.
"""

from __future__ import annotations

import inspect
import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_demer.bootstrap import BatchedTimeoutBootstrap
from sb3_demer.config import (
    ALGO_DEFAULTS,
    AdversarialConfig,
    DiscriminatorConfig,
    WorldConfig,
    iteration_steps,
    resolve_algo,
)
from sb3_demer.data import TrajectoryDataset
from sb3_demer.discriminator import CompatibleDiscriminator, DiscriminatorCallback
from sb3_demer.exogenous import read_exogenous
from sb3_demer.progress import progress_bar as progress_bar_for
from sb3_demer.run_logger import PrefixedLogger
from sb3_demer.serialization import SavedFile
from sb3_demer.training import checkpoint
from sb3_demer.training.agents import Agent, ForwardCallback
from sb3_demer.training.base import TrainerBase, check_transition, torch_threads
from sb3_demer.training.likelihood import (
    LikelihoodTerm,
    fit_actors,
    normalised_episodes,
    normalised_steps,
    validation_nll,
)
from sb3_demer.world import ReconstructedWorld
from wrappers.common import PolicySampler, Transition, check_terminal_output, terminal_of, with_absorbing_rows
from wrappers.simulated import JointAgentVecEnv, PolicyAgentVecEnv, platform_action_space, response_action_space

#: saved names of the training state beyond the world's weights
_OPTIMIZERS = {"pi_hb": "joint_optimizer", "pi_a": "policy_a_optimizer"}


def build_simulators(world: ReconstructedWorld, data: TrajectoryDataset, transition: Transition,
                     config: AdversarialConfig, reward: Any, sub_seed: Any,
                     absorbing: tuple[Callable[[str], float], float] | None = None
                     ) -> tuple[JointAgentVecEnv, PolicyAgentVecEnv | None]:
    """The agents' simulators: ``pi_hb``'s (platform actions from ``pi_a``, replayed in part or, for GAIL, all from
    the logs) and ``pi_a``'s (``None`` without a learned platform), each with the discriminator's ``reward``.

    :param sub_seed: ``k -> seed + k`` (or ``None``); the simulators take ``k = 100`` and ``200``
    :param absorbing: ``(task -> reward of one absorbing step, gamma)`` for absorbing states (``None``: none)
    """
    spec, n, hid, margin = world.spec, config.n_envs, world.hidden_dim, world.config.act_a_margin
    if spec.act_a_space is not None and config.platform_min_std > 0:
        raise ValueError(f"platform_min_std: a discrete a_A ({spec.act_a_space}) has a categorical pi_a with no "
                         f"standard deviation to floor, found {config.platform_min_std} (use 0)")
    options = {"terminal_at_end": config.terminal_at_end, "start_obs": data.obs if config.random_starts else None}
    if world.config.hidden_memory:  # the simulators carry pi_h's last hidden action per trajectory
        options.update(memory_dim=world.config.memory_dim, next_memory=world.joint_policy.next_memory)
    logged_act_a = spec.act_a_norm.normalize(data.act_a)
    task = lambda t: {} if absorbing is None else {"absorbing": (lambda: absorbing[0](t), absorbing[1])}  # noqa: E731
    if world.platform_policy is None:  # GAIL: the logged platform actions are replayed as a static environment
        return JointAgentVecEnv(spec, transition, n, reward, hid, seed=sub_seed(100), replay_act_a=logged_act_a,
                                **options, **task("hb")), None
    replay = config.replay_fraction > 0  # part of the trajectories replay the logged programs
    joint_env = JointAgentVecEnv(spec, transition, n, reward, hid, seed=sub_seed(100),
                                 platform=PolicySampler(world.platform_policy, platform_action_space(spec, margin)),
                                 replay_act_a=logged_act_a if replay else None,
                                 replay_fraction=config.replay_fraction if replay else None, **options, **task("hb"))
    respond = PolicySampler(world.joint_policy, response_action_space(spec))
    policy_env = PolicyAgentVecEnv(spec, transition, n, respond, reward, hid, seed=sub_seed(200), act_a_margin=margin,
                                   **options, **task("a"))
    return joint_env, policy_env


def terminal_padding(data: TrajectoryDataset, transition: Transition, horizon: int) -> int:
    """The absorbing steps of ``data`` padded to ``horizon``: ``horizon - length`` for every episode whose last step
    ends it by the transition's terminal rule (an episode cut by the log's end is not padded)."""
    terminal = terminal_of(transition)
    if terminal is None:
        raise ValueError("absorbing: absorbing states pad the episodes a terminal rule ends; this transition has none "
                         "(give it a terminal(obs, act_a, act_b) method)")
    rows, last = np.arange(data.n_episodes), data.lengths - 1
    ended = check_terminal_output(terminal(data.obs[rows, last].copy(), data.act_a[rows, last].copy(),
                                           data.act_b[rows, last].copy()), data.n_episodes)
    return int(((horizon - data.lengths) * ended).sum())


class AdversarialTrainer(TrainerBase):
    """Trains a world's ``pi_hb`` (and ``pi_a``) against one compatible discriminator.

    :param data: logged episodes (``o_A``, ``a_A``, ``a_B``)
    :param transition: the predefined transition ``transition(obs, act_a, act_b) -> next_obs`` (batched, raw units)
    :param world_config: the networks
    :param config: algorithm, ``N``, ``K``, seed
    :param disc_config: the discriminator
    :param algo: the algorithm class when it is not one of the names :func:`~sb3_demer.config.resolve_algo` knows
    :param init: a saved file to continue from (its weights, optimisers, discriminator and step counters)
    :param kwargs: ``tensorboard_log``, ``device``, ``verbose``, ``n_threads`` (see :class:`TrainerBase`)
    """

    def __init__(self, data: TrajectoryDataset, transition: Transition, world_config: WorldConfig,
                 config: AdversarialConfig, disc_config: DiscriminatorConfig, algo: Any = None,
                 init: SavedFile | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        check_transition(data, transition)
        self.data, self.transition = data, transition
        self.world_config, self.config, self.disc_config = world_config, config, disc_config
        self.algo_name, algo_class = resolve_algo(algo if algo is not None else config.algo)
        spec = data.spec().with_act_b_margin(world_config.act_b_margin)
        horizon = int(spec.lengths.max())
        algo_kwargs = {**ALGO_DEFAULTS.get(self.algo_name, {}), **config.agent_kwargs}
        params = inspect.signature(algo_class.__init__).parameters
        if "batch_size" in params:
            algo_kwargs.setdefault("batch_size", max(2, config.n_envs * horizon // 4))
        seed = config.seed
        sub_seed = lambda k: None if seed is None else seed + k  # noqa: E731

        # The networks, seeded as SB3 seeds its algorithms' policies (pi_hb: seed, pi_a: seed + 1), then D.
        lr = algo_kwargs.get("learning_rate", params["learning_rate"].default)
        self.world = ReconstructedWorld.build(spec, world_config, transition, lr, seed, self.device)
        read_exogenous(self.world, data)
        disc = CompatibleDiscriminator.build(spec, world_config, disc_config)
        rng_after_networks = th.get_rng_state()
        tasks = ("hb", "a") if world_config.learn_platform else ("hb",)
        # Held-out episodes for model selection; the discriminator and the likelihood term see the others only.
        fit, val = data.split(config.val_fraction, seed=seed) if config.val_fraction > 0 else (data, None)
        fit_steps = normalised_steps(spec, fit)
        real = with_absorbing_rows(fit_steps, terminal_padding(fit, transition, horizon)) if disc.absorbing else fit_steps
        self.discriminator = DiscriminatorCallback(disc, real, tasks, disc_config, seed=sub_seed(300), device=self.device)

        # The simulators, each with the other agent's sampler and the discriminator's reward, and the agents.
        gamma = float(algo_kwargs.get("gamma", params["gamma"].default))  # the value of the absorbing steps
        joint_env, policy_env = build_simulators(self.world, data, transition, config, self.discriminator.reward,
                                                 sub_seed, (self.discriminator.absorbing_reward, gamma) if disc.absorbing else None)
        build = lambda name, env, policy, k: Agent.build(name, env, policy, algo_class, algo_kwargs,  # noqa: E731
                                                         sub_seed(k), self.device, self.verbose)
        self.agents = [build("pi_hb", joint_env, self.world.joint_policy, 0)]
        if policy_env is not None:
            self.agents.append(build("pi_a", policy_env, self.world.platform_policy, 1))
        # SB3's constructors re-seed torch's global generator; put it back where building the networks left it, so
        # that a run's random stream does not depend on how many agents were constructed after them.
        th.set_rng_state(rng_after_networks)
        #: bootstrap truncated trajectories with one batched value call (see :mod:`sb3_demer.bootstrap`)
        self.batched_bootstrap = True
        self._fit_steps = fit_steps
        # with a hidden memory pi_hb's likelihood is that of whole episodes (a particle filter)
        memory = world_config.hidden_memory
        self._fit_episodes = normalised_episodes(spec, fit, self.device) if memory else None
        self.likelihood = None if config.likelihood_lr == 0 else LikelihoodTerm(
            {a.name: (a.role, a.algo.policy) for a in self.agents}, fit_steps, world_config.hidden_dim, config.likelihood_lr,
            config.likelihood_steps, config.likelihood_batch_size, config.likelihood_samples, sub_seed(400),
            self.device, episodes=self._fit_episodes)
        self._val: Any = None
        if val is not None:
            self._val = (normalised_episodes(spec, val, self.device) if memory else
                         tuple(th.as_tensor(x, device=self.device) for x in normalised_steps(spec, val)))
        #: the generated samples of every rollout since the last discriminator step, per task (``all_rollouts``)
        self._generated: dict[str, list[tuple[np.ndarray, ...]]] = {a.role: [] for a in self.agents}
        self.iteration = 0  # discriminator steps so far
        self.best_val_nll, self._best_state = float("inf"), None
        if init is not None:
            self._load_training_state(init)

    # ------------------------------------------------------------------ counters
    @property
    def num_timesteps(self) -> int:
        """Simulated steps collected so far by all learning agents together."""
        return int(sum(a.algo.num_timesteps for a in self.agents))

    @property
    def steps_per_iteration(self) -> int:
        """Simulated steps of one iteration (:func:`~sb3_demer.config.iteration_steps`)."""
        c = self.config
        return iteration_steps(len(self.agents), c.n_generator_steps, c.n_envs, int(self.world.spec.lengths.max()))

    def settings(self) -> dict[str, Any]:
        """Every setting that shapes what is learned, flat (the hyper-parameter table; the resume check)."""
        return {**self.world_config.to_dict(), **self.config.to_dict(), "algo": self.algo_name,
                **{f"disc_{k}": v for k, v in self.disc_config.to_dict().items()}}

    # ------------------------------------------------------------------ Algorithm 1
    def learn(self, total_timesteps: int, callback: BaseCallback | None = None, log_interval: int = 1,
              tb_log_name: str = "DEMER", reset_num_timesteps: bool = True, progress_bar: bool = False,
              checkpoint_dir: str | None = None, checkpoint_every: int = 10,
              resume_from: str | os.PathLike | None = None) -> None:
        """Train until ``total_timesteps`` more simulated steps (or a resumed run's target); see the facade's docs.

        :param callback: an SB3 callback already initialised with the object it should see as ``self.model``
        """
        if int(total_timesteps) < 1:
            raise ValueError(f"total_timesteps: expected >= 1, found {total_timesteps}")
        if checkpoint_every < 1:
            raise ValueError(f"checkpoint_every: expected >= 1, found {checkpoint_every}")
        resumed = self._read_checkpoint(resume_from, self.world.method) if resume_from is not None else None
        with torch_threads(self.n_threads):
            target = self._setup_learn(int(total_timesteps), callback, tb_log_name, reset_num_timesteps, resumed)
            # training runs whole iterations until the target is reached: the bar counts the steps that will run
            remaining = max(0, target - self.num_timesteps)
            planned = -(-remaining // self.steps_per_iteration) * self.steps_per_iteration
            bar = progress_bar_for(planned, progress_bar, "step", self.world.method)
            stop = False
            try:
                while not stop and self.num_timesteps < target:
                    for _ in range(self.config.n_generator_steps):
                        for agent in self.agents:  # pi_hb first, then pi_a (paper §3.1)
                            before = self.num_timesteps
                            stop = not self._generator_step(agent, log_interval, checkpoint_dir)
                            bar.update(self.num_timesteps - before)
                            if stop:
                                break
                        if stop:
                            break
                    if stop:
                        break
                    self._discriminator_step()
                    self.iteration += 1
                    if self._val is not None and self.iteration % self.config.select_every == 0:
                        self._select()
                    if checkpoint_dir is not None and (self.iteration % checkpoint_every == 0
                                                       or self.num_timesteps >= target):
                        os.makedirs(checkpoint_dir, exist_ok=True)
                        self.save(os.path.join(checkpoint_dir, "latest.zip"), resumable={"target": target})
            finally:
                bar.close()
            if self._best_state is not None:  # keep the best iterate on the held-out episodes, as SUP does
                self.world.load_state_dicts(self._best_state)
                self.logger.record("likelihood/best_val_nll", self.best_val_nll)
            for agent in self.agents:
                assert agent.callback is not None
                agent.callback.on_training_end()
            if callback is not None:
                callback.on_training_end()
            if self.logger.name_to_value:  # what callbacks recorded at the end (an empty dump warns on stdout)
                self.logger.dump(self.num_timesteps)

    def _generator_step(self, agent: Agent, log_interval: int, checkpoint_dir: str | None) -> bool:
        """One rollout and one update of one agent (then the likelihood term, if on); ``False`` if a callback
        stopped the rollout.

        If the update leaves a non-finite parameter, the weights before it are put back and saved as
        ``last_good.zip`` (in ``checkpoint_dir``, else the log folder or the working directory) and training stops
        with a ``FloatingPointError`` naming the agent and the step.
        """
        if not self._rollout(agent):
            return False
        if self.config.adversarial_updates and not agent.update(log_interval):
            folder = checkpoint_dir or self.logger.get_dir() or os.getcwd()
            path = os.path.join(folder, "last_good.zip")
            self.save(path)
            raise FloatingPointError(f"{agent.name}: non-finite parameters after its update {agent.iteration} at "
                                     f"num_timesteps {self.num_timesteps}; the weights before that update were "
                                     f"saved to {path}")
        if self.likelihood is not None:
            nll_value = self.likelihood.step(agent.name)
            if not np.isfinite(nll_value):
                raise FloatingPointError(f"{agent.name}: non-finite negative log-likelihood {nll_value} in the "
                                         f"likelihood term at num_timesteps {self.num_timesteps}")
        self._floor_platform_std()
        return True

    def _rollout(self, agent: Agent) -> bool:
        """One rollout of ``agent``; its generated samples are kept for the discriminator (``all_rollouts``)."""
        if not agent.rollout():
            return False
        if self.disc_config.all_rollouts:
            self._generated[agent.role].append(agent.env.generated_samples())
        return True

    def _floor_platform_std(self) -> None:
        """Put ``pi_a``'s standard deviation back up to ``platform_min_std`` where it fell below (normalised units)."""
        floor = self.config.platform_min_std
        if floor > 0 and self.world.platform_policy is not None:
            log_std = self.world.platform_policy.log_std
            with th.no_grad():
                log_std.clamp_(min=math.log(floor))
            self.logger.record("pi_a/std_floored", float((log_std <= math.log(floor) + 1e-6).float().mean()))

    def _select(self) -> None:
        """Model selection: ``pi_hb``'s marginal likelihood on the held-out episodes; remember the best iterate."""
        assert self._val is not None
        c = self.config
        val = validation_nll(self.world.joint_policy, self._val, self.world.hidden_dim, c.likelihood_samples,
                             seed=0 if c.seed is None else c.seed)
        self.logger.record("likelihood/val_nll", val)
        if val < self.best_val_nll:
            self.best_val_nll = val
            self._best_state = {k: {n: t.detach().clone() for n, t in sd.items()}
                                for k, sd in self.world.state_dicts().items()}
        self.logger.dump(self.num_timesteps)

    def _discriminator_step(self) -> None:
        """Algorithm 1, line 18: ``D`` on the generated samples of every agent's last (``K``-th) rollout (or, with
        ``all_rollouts``, of every rollout since the last discriminator step)."""
        if self.disc_config.all_rollouts:
            samples = {role: tuple(np.concatenate(part) for part in zip(*parts, strict=True))
                       for role, parts in self._generated.items()}
            self._generated = {role: [] for role in self._generated}
        else:
            samples = {a.role: a.env.generated_samples() for a in self.agents}
        stats = self.discriminator.train(samples)
        for k, v in stats.items():
            self.logger.record(f"disc/{k}", v)
        if self.likelihood is not None:
            for name, value in self.likelihood.last.items():
                self.logger.record(f"likelihood/{name}_nll", value)
        self.logger.record("disc/n_updates", self.discriminator.n_disc_updates)
        self.logger.dump(self.num_timesteps)

    def _setup_learn(self, total: int, callback: BaseCallback | None, tb_log_name: str, reset: bool,
                     resumed: SavedFile | None) -> int:
        """Logger, SB3's ``_setup_learn`` for every agent, a resumed state; returns the target step count."""
        state = None
        if resumed is not None:
            self._load_training_state(resumed)
            state = checkpoint.join(resumed.train_json, resumed.arrays.get("train_state", {}),  # type: ignore[arg-type]
                                    resumed.tensors.get("train_state", {}))
            reset = False
        self._open_run(tb_log_name, reset, state["log_dir"] if state else None)
        per_agent = -(-total // len(self.agents))
        for agent in self.agents:
            # one x-axis for every group: the steps of all agents together (what total_timesteps counts)
            agent.algo.set_logger(PrefixedLogger(self.logger, f"{agent.name}/", step=lambda: self.num_timesteps))
            callbacks: list[BaseCallback] = [BatchedTimeoutBootstrap()] if self.batched_bootstrap else []
            if callback is not None:
                callbacks.append(ForwardCallback(callback))
            agent.setup_learn(per_agent, callbacks, reset, tb_log_name)
        if state is not None:
            self._set_state(state)
            target = int(state["target"])
        else:
            target = self.num_timesteps + total
        if reset:
            self._log_hparams({**self.settings(), "method": self.world.method}, "disc/loss_hb")
        if callback is not None:
            callback.on_training_start(locals(), globals())
        if reset and self.config.bc_warmstart_epochs > 0:
            self.pretrain_bc(self.config.bc_warmstart_epochs)
            self._warm_up_critics_and_discriminator()
        return target

    # ------------------------------------------------------------------ behaviour-cloning warm start
    def pretrain_bc(self, n_epochs: int, batch_size: int = 256, learning_rate: float = 1e-3) -> dict[str, float]:
        """Maximum-likelihood warm start of the agents' actors on the logged training episodes.

        ``pi_a`` maximises ``log pi_a(a_A | o_A)``; ``pi_hb`` the marginal ``log pi_hb(a_B | o_A, a_A)``, the hidden
        action integrated out with ``likelihood_samples`` draws (:func:`~sb3_demer.training.likelihood.marginal_nll`).
        With a hidden memory ``pi_hb`` maximises the episodes' likelihood (a particle filter with
        ``likelihood_samples`` particles, :func:`~sb3_demer.training.likelihood.sequence_nll`).
        Returns the final negative log-likelihoods per agent.
        """
        seed = 0 if self.config.seed is None else self.config.seed
        roles = {a.name: (a.role, a.algo.policy) for a in self.agents}
        out = fit_actors(roles, self._fit_steps, self.world.hidden_dim, n_epochs, batch_size, learning_rate,
                         th.Generator().manual_seed(seed), self.device, self.config.likelihood_samples,
                         episodes=self._fit_episodes)
        for name, nll in out.items():
            self.logger.record(f"bc/{name}_nll", nll)
        self._floor_platform_std()
        self.logger.dump(self.num_timesteps)
        return out

    def _warm_up_critics_and_discriminator(self, n_epochs: int = 10) -> None:
        """After the actors' warm start, so that the first generator updates do not undo it: one rollout per agent
        trains ``D``; a second, rewarded by that ``D``, fits each critic to its returns (no actor update).  The
        rollouts are simulated steps and count towards ``total_timesteps``."""
        if not all(self._rollout(agent) for agent in self.agents):
            return
        self._discriminator_step()
        for agent in self.agents:
            if not agent.rollout():
                return
            algo = agent.algo
            values = [p for n, p in algo.policy.named_parameters() if "value" in n]
            for _ in range(n_epochs):
                for batch in algo.rollout_buffer.get(getattr(algo, "batch_size", None)):
                    loss = th.nn.functional.mse_loss(algo.policy.predict_values(batch.observations).flatten(),
                                                     batch.returns)
                    algo.policy.optimizer.zero_grad()
                    loss.backward()
                    th.nn.utils.clip_grad_norm_(values, 0.5)
                    algo.policy.optimizer.step()
            self.logger.record(f"bc/{agent.name}_critic_loss", loss.item())
        self.logger.dump(self.num_timesteps)

    # ------------------------------------------------------------------ saved and checkpoint state
    def save(self, path: str | os.PathLike, resumable: dict[str, Any] | None = None) -> None:
        """The world plus what further training needs; with ``resumable`` (the run's ``target``) a checkpoint."""
        training = {"kind": "adversarial", "algo": self.algo_name, "config": self.config.to_dict(),
                    "disc": self.disc_config.to_dict(), "num_timesteps": {a.name: a.algo.num_timesteps
                                                                          for a in self.agents}}
        tensors = {_OPTIMIZERS[a.name]: a.algo.policy.optimizer.state_dict() for a in self.agents}
        tensors.update({f"disc_{k}": v for k, v in self.discriminator.state_dicts().items()})
        if self.likelihood is not None:
            tensors.update({f"likelihood_optimizer_{k}": v for k, v in self.likelihood.state_dicts().items()})
        arrays, train_json = {}, None
        if resumable is not None:
            train_json, arrays["train_state"], tensors["train_state"] = self._get_state(resumable)
        self.world.num_timesteps = self.num_timesteps
        self.world.save(path, training, tensors, arrays, train_json)

    def _get_state(self, extra: dict[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, Any]]:
        state = {**extra, "log_dir": self.logger.get_dir(), "agents": {a.name: a.get_state() for a in self.agents},
                 "disc": self.discriminator.get_state(), "rng": checkpoint.global_rng_state(),
                 "iteration": self.iteration, "best_val_nll": self.best_val_nll, "best_state": self._best_state,
                 "likelihood": None if self.likelihood is None else self.likelihood.get_state()}
        return checkpoint.split(state)

    def _set_state(self, state: dict[str, Any]) -> None:
        for agent in self.agents:
            agent.set_state(state["agents"][agent.name])
        self.discriminator.set_state(state["disc"])
        checkpoint.set_global_rng_state(state["rng"])
        self.iteration, self.best_val_nll = int(state["iteration"]), float(state["best_val_nll"])
        self._best_state = state["best_state"]
        if self.likelihood is not None:
            self.likelihood.set_state(state["likelihood"])

    def _saved_settings(self, saved: SavedFile) -> dict[str, Any]:
        training = saved.meta["training"]
        return {**WorldConfig.from_dict(saved.meta["world"]).to_dict(),
                **AdversarialConfig.from_dict(training["config"]).to_dict(), "algo": training["algo"],
                **{f"disc_{k}": v for k, v in DiscriminatorConfig.from_dict(training["disc"]).to_dict().items()}}

    def _load_training_state(self, saved: SavedFile) -> None:
        """Weights, optimisers, discriminator and step counters from a saved file (a checkpoint or a world)."""
        self.world.load_state_dicts(saved.tensors)
        counts = saved.meta["training"].get("num_timesteps", {})
        for agent in self.agents:
            agent.algo.policy.optimizer.load_state_dict(saved.tensors[_OPTIMIZERS[agent.name]])
            agent.algo.num_timesteps = int(counts.get(agent.name, 0))
        self.discriminator.load_state_dicts({"discriminator": saved.tensors["disc_discriminator"],
                                             "optimizer": saved.tensors["disc_optimizer"]})
        if self.likelihood is not None and all(f"likelihood_optimizer_{a.name}" in saved.tensors for a in self.agents):
            self.likelihood.load_state_dicts({a.name: saved.tensors[f"likelihood_optimizer_{a.name}"]
                                              for a in self.agents})
