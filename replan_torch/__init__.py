"""replan-torch: learning replanning policies with direct policy search (contextual MORE)."""

from replan_torch.chunk_actor import DMPChunkActor, JointReader, PDController, ReplanningActor
from replan_torch.diagnostics import describe
from replan_torch.dmp import DMP, DMPState, DMPTrajectory
from replan_torch.dual import WhitenedDual
from replan_torch.encoder_fit import RewardWeightedEncoderFit
from replan_torch.encoders import ContextEncoder, LearnedEncoder, RadialBasisEncoder, RandomFourierEncoder
from replan_torch.entropy_control import CASStepSizeControl, EntropyControl, EntropySchedule, EvolutionPath
from replan_torch.more import MORE
from replan_torch.policy import ReplanningGaussian, ReplanningPolicy
from replan_torch.reward_model import QuadraticRewardModel, RewardMatrices
from replan_torch.safe_dmp import SafeDMP, SafeDMPState
from replan_torch.segments import PlanningSegments

__all__ = [
    "CASStepSizeControl",
    "DMP",
    "DMPChunkActor",
    "DMPState",
    "DMPTrajectory",
    "ContextEncoder",
    "EntropyControl",
    "EntropySchedule",
    "EvolutionPath",
    "JointReader",
    "LearnedEncoder",
    "MORE",
    "PDController",
    "PlanningSegments",
    "QuadraticRewardModel",
    "RadialBasisEncoder",
    "RandomFourierEncoder",
    "RewardWeightedEncoderFit",
    "ReplanningGaussian",
    "ReplanningActor",
    "ReplanningPolicy",
    "RewardMatrices",
    "SafeDMP",
    "SafeDMPState",
    "WhitenedDual",
    "describe",
]
__version__ = "0.1.0"
