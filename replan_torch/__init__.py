"""replan-torch: learning replanning policies with direct policy search (contextual MORE).

What a robot runs needs torch only and is imported at once: the DMPs, the saved policy
(:mod:`replan_torch.saved_policy`), :class:`ReplanningController` and, for the ball tasks,
:class:`BallTracker`. The learning side
(the policies as TensorDict modules, MORE, the encoders), which needs tensordict and
TorchRL, is imported the first time one of its names is used.
"""

import importlib

from replan_torch.ball_tracker import BallTracker
from replan_torch.controller import ReplanningController
from replan_torch.dmp import DMP, DMPState, DMPTrajectory
from replan_torch.reward_model import QuadraticRewardModel, RewardMatrices
from replan_torch.safe_dmp import SafeDMP, SafeDMPState
from replan_torch.saved_policy import SavedPolicy, SavedPolicyError, load_policy, save_policy

_LAZY = {
    "WhitenedDual": "replan_torch.dual",
    "RewardWeightedEncoderFit": "replan_torch.encoder_fit",
    "ContextEncoder": "replan_torch.encoders",
    "LearnedEncoder": "replan_torch.encoders",
    "RadialBasisEncoder": "replan_torch.encoders",
    "RandomFourierEncoder": "replan_torch.encoders",
    "MORE": "replan_torch.more",
    "ReplanningGaussian": "replan_torch.policy",
    "ReplanningPolicy": "replan_torch.policy",
    "EntropyControl": "replan_torch.entropy_control",
    "EntropySchedule": "replan_torch.entropy_control",
    "EvolutionPath": "replan_torch.entropy_control",
    "CASStepSizeControl": "replan_torch.entropy_control",
    "describe": "replan_torch.diagnostics",
    "DMPChunkActor": "replan_torch.chunk_actor",
    "JointReader": "replan_torch.chunk_actor",
    "PDController": "replan_torch.chunk_actor",
    "ReplanningActor": "replan_torch.chunk_actor",
    "PlanningSegments": "replan_torch.segments",
}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'replan_torch' has no attribute {name!r}")


__all__ = [
    "BallTracker",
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
    "ReplanningController",
    "RewardWeightedEncoderFit",
    "ReplanningGaussian",
    "ReplanningActor",
    "ReplanningPolicy",
    "RewardMatrices",
    "SafeDMP",
    "SafeDMPState",
    "SavedPolicy",
    "SavedPolicyError",
    "WhitenedDual",
    "describe",
    "load_policy",
    "save_policy",
]
__version__ = "0.1.0"
