"""One TensorBoard run shared by several SB3 agents: each agent writes under its own key prefix."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from stable_baselines3.common.logger import Logger


class PrefixedLogger(Logger):
    """A ``Logger`` that writes to another logger's outputs with every key prefixed.

    Both agents keep SB3's key groups (``train/``, ``rollout/``, ``time/``) under their own prefix, e.g.
    ``pi_a/train/value_loss`` and ``pi_hb/train/value_loss``, in one TensorBoard run.

    With ``step``, every dump is written at ``step()`` instead of the agent's own step count, so that the agents'
    curves share one x-axis with the trainer's own groups (``disc/``, ``eval/``): the steps of all agents together.

    :param parent: logger whose output formats (stdout, TensorBoard, csv, ...) are shared
    :param prefix: prepended to every key, e.g. ``"pi_a/"``
    :param step: the x-axis value of a dump (``None``: the step SB3 passes, the agent's own ``num_timesteps``)
    """

    def __init__(self, parent: Logger, prefix: str, step: Callable[[], int] | None = None) -> None:
        super().__init__(folder=parent.get_dir(), output_formats=parent.output_formats)
        self.level = parent.level
        self.prefix = prefix
        self.step = step

    def dump(self, step: int = 0) -> None:
        super().dump(self.step() if self.step is not None else step)

    def record(self, key: str, value: Any, exclude: str | tuple[str, ...] | None = None) -> None:
        super().record(self.prefix + key, value, exclude)

    def record_mean(self, key: str, value: Any, exclude: str | tuple[str, ...] | None = None) -> None:
        super().record_mean(self.prefix + key, value, exclude)

    def close(self) -> None:
        # The parent owns the output files.
        pass
