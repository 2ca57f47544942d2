"""Reward modules over imagined states: ensemble disagreement (free play), RND and task rewards.

The tasks' pure reward functions live with their tasks in :mod:`ceeus_torchrl.tasks`.
"""

from __future__ import annotations

from ceeus_torchrl.rewards.disagreement import EnsembleDisagreementReward
from ceeus_torchrl.rewards.rnd import RNDFitResult, RNDReward, RNDTrainer
from ceeus_torchrl.rewards.task import TaskReward

__all__: list[str] = [
    "EnsembleDisagreementReward",
    "RNDFitResult",
    "RNDReward",
    "RNDTrainer",
    "TaskReward",
]
