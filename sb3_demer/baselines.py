"""The paper's simpler reconstructions (§5.2): SUP (behaviour cloning) and GAIL (single-agent adversarial).

Both learn only the response policy ``pi_b(a_B | o_A, a_A)`` -- no platform agent, no hidden confounder -- and
share DEMER's data handling, policies, envs, save/load, ``predict_action_b`` and ``make_env``.  When they are
evaluated open-loop the platform acts from the data; ``make_env()`` hosts any new platform policy.
"""

from __future__ import annotations

import copy
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_demer.data import TrajectoryDataset
from sb3_demer.progress import progress_bar as progress_bar_for
from sb3_demer.trainer import AdversarialReconstruction, actor_parameters
from wrappers.simulated import Transition


def _response_only(kwargs: dict[str, Any], method: str) -> dict[str, Any]:
    if kwargs.pop("hidden_dim", 0):
        raise ValueError(f"hidden_dim: {method} has no hidden confounder; use DEMER for hidden_dim > 0")
    if kwargs.pop("learn_platform", False) is not False:
        raise ValueError(f"learn_platform: {method} learns no platform policy")
    net_arch = kwargs.get("net_arch") or [64, 64]
    kwargs.setdefault("joint_net_arch", list(net_arch) * 2)  # as deep as DEMER's pi_b o pi_h, like MAIL
    return kwargs


class GAIL(AdversarialReconstruction):
    """GAIL (Ho & Ermon, NeurIPS 2016) of the response policy, with the logged platform actions replayed.

    Each simulated trajectory starts from a logged episode's first observation and replays that episode's
    logged ``a_A``; the response agent ``pi_b`` acts, the transition moves the state, and the discriminator's
    ``hb`` task rewards it.  This is the same trainer as DEMER with one agent.

    Parameters: see :class:`~sb3_demer.trainer.AdversarialReconstruction`.
    """

    method_name = "GAIL"

    def __init__(self, data: TrajectoryDataset, transition: Transition, **kwargs: Any) -> None:
        super().__init__(data, transition, hidden_dim=0, learn_platform=False, **_response_only(kwargs, "GAIL"))


class SUP(AdversarialReconstruction):
    """Supervised learning of the response (behaviour cloning): maximum likelihood of ``a_B`` given ``(o_A, a_A)``.

    The Gaussian response policy is the one MAIL's joint agent uses.  Training holds out ``val_fraction`` of the
    training episodes and keeps the parameters with the best held-out log-likelihood, stopping after
    ``patience`` epochs without improvement.

    :param data: logged episodes
    :param transition: the predefined transition (used when the model is simulated)
    :param val_fraction: share of training episodes held out for early stopping
    :param patience: epochs without held-out improvement before stopping
    :param batch_size: minibatch size
    :param learning_rate: Adam learning rate
    :param kwargs: see :class:`~sb3_demer.trainer.AdversarialReconstruction` (networks, seed, tensorboard_log, ...)
    """

    method_name = "SUP"

    def __init__(self, data: TrajectoryDataset, transition: Transition, val_fraction: float = 0.1,
                 patience: int = 10, batch_size: int = 256, learning_rate: float = 1e-3, **kwargs: Any) -> None:
        super().__init__(data, transition, hidden_dim=0, learn_platform=False, **_response_only(kwargs, "SUP"))
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction: expected a value in (0, 1), found {val_fraction}")
        for name, value in (("patience", patience), ("batch_size", batch_size)):
            if value < 1:
                raise ValueError(f"{name}: expected >= 1, found {value}")
        self.config["sup"] = {"val_fraction": val_fraction, "patience": patience, "batch_size": batch_size,
                              "learning_rate": learning_rate}

    def learn(self, total_timesteps: int, callback: BaseCallback | None = None, log_interval: int = 1,
              tb_log_name: str | None = None, reset_num_timesteps: bool = True,
              progress_bar: bool = False) -> SUP:
        """Fit by maximum likelihood.

        :param total_timesteps: logged samples to process (epochs x training samples), at most; early stopping
            may end sooner
        :param callback: SB3 callback; ``on_step`` is called once per epoch (return ``False`` to stop)
        :param log_interval: log every ``log_interval`` epochs
        :param tb_log_name: TensorBoard run name (default ``"SUP"``)
        :param reset_num_timesteps: start the counter (and a new TensorBoard run) from zero
        :param progress_bar: show a progress bar over ``total_timesteps``
        """
        from stable_baselines3.common.utils import configure_logger

        if self.data is None:
            raise ValueError("data: this world was loaded without its training data; pass data= to load() to train")
        if int(total_timesteps) < 1:
            raise ValueError(f"total_timesteps: expected >= 1, found {total_timesteps}")
        cfg = self.config["sup"]
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name or self.method_name,
                                            reset_num_timesteps)
        slot = self.slots[0]
        model = slot.model
        if reset_num_timesteps:
            model.num_timesteps = 0
            self._log_hparams()
        seed = self.config["seed"]
        fit, val = self.data.split(cfg["val_fraction"], seed=seed)
        norm = lambda d: tuple(th.as_tensor(x, device=self.device) for x in self._normalise(d))  # noqa: E731
        fit_t, val_t = norm(fit), norm(val)
        gen = th.Generator().manual_seed(0 if seed is None else seed)
        val_gen_seed = 0 if seed is None else seed + 1
        opt = th.optim.Adam(actor_parameters(model.policy), lr=cfg["learning_rate"])
        user_cb = self._init_user_callback(callback)
        if user_cb is not None:
            user_cb.on_training_start(locals(), globals())

        n = fit_t[0].shape[0]
        best_val, best_state, stale, epoch = float("inf"), copy.deepcopy(model.policy.state_dict()), 0, 0
        processed = 0
        t0 = time.perf_counter()
        bar = progress_bar_for(int(total_timesteps), progress_bar, "sample", self.method_name)
        try:
            while processed < int(total_timesteps) and stale < cfg["patience"]:
                perm = th.randperm(n, generator=gen).to(self.device)
                losses = []
                for i in range(0, n, cfg["batch_size"]):
                    idx = perm[i : i + cfg["batch_size"]]
                    loss = self._nll(slot, *(x[idx] for x in fit_t), generator=gen)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    losses.append(loss.item())
                    processed += idx.shape[0]
                    bar.update(idx.shape[0])
                epoch += 1
                model.num_timesteps += n
                with th.no_grad():
                    val_nll = self._nll(slot, *val_t, generator=th.Generator().manual_seed(val_gen_seed)).item()
                if not np.isfinite(val_nll):
                    raise FloatingPointError(f"SUP: non-finite held-out NLL at epoch {epoch}")
                if val_nll < best_val - 1e-6:
                    best_val, best_state, stale = val_nll, copy.deepcopy(model.policy.state_dict()), 0
                else:
                    stale += 1
                if log_interval and epoch % log_interval == 0:
                    self.logger.record("sup/train_nll", float(np.mean(losses)))
                    self.logger.record("sup/val_nll", val_nll)
                    self.logger.record("sup/epoch", epoch)
                    self.logger.record("time/seconds", time.perf_counter() - t0)
                    self.logger.dump(model.num_timesteps)
                if user_cb is not None:
                    user_cb.update_locals(locals())
                    if not user_cb.on_step():
                        break
        finally:
            bar.close()
        model.policy.load_state_dict(best_state)
        self.best_val_nll = best_val
        self.n_epochs_trained = epoch
        if user_cb is not None:
            user_cb.on_training_end()
        self.logger.dump(model.num_timesteps)
        return self
