"""Gymnasium/SB3 wrappers that turn each DEMER agent's view of the simulated world into a single-agent env."""

from wrappers.rescale import VecRescaleAction, VecResidualAction
from wrappers.simulated import JointAgentVecEnv, PolicyAgentVecEnv, PolicySampler, SimulatedVecEnv
from wrappers.single import SingleEnvView

__all__ = ["JointAgentVecEnv", "PolicyAgentVecEnv", "PolicySampler", "SimulatedVecEnv", "SingleEnvView",
           "VecRescaleAction", "VecResidualAction"]
