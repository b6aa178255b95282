"""Gymnasium/SB3 wrappers that turn each DEMER agent's view of the simulated world into a single-agent env.

This package depends only on gymnasium, Stable-Baselines3, numpy and torch; ``sb3_demer`` builds on it.
"""

from wrappers.common import PlatformReward, PolicySampler, SimReward, Transition, WorldSpec
from wrappers.rescale import VecRescaleAction, VecResidualAction
from wrappers.simulated import JointAgentVecEnv, PolicyAgentVecEnv, SimulatedVecEnv
from wrappers.single import SingleEnvView

__all__ = ["JointAgentVecEnv", "PlatformReward", "PolicyAgentVecEnv", "PolicySampler", "SimReward",
           "SimulatedVecEnv", "SingleEnvView", "Transition", "VecRescaleAction", "VecResidualAction", "WorldSpec"]
