"""ceeus_torchrl.rewards."""

from __future__ import annotations

from ceeus_torchrl.rewards.construction import (
    flip_reward,
    flip_solved,
    flip_success,
    num_solved_blocks,
    pick_and_place_reward,
    pick_and_place_success,
    stack_reward,
    stack_success,
    throw_reward,
    throw_solved,
    throw_success,
)
from ceeus_torchrl.rewards.disagreement import EnsembleDisagreementReward
from ceeus_torchrl.rewards.playground import (
    push_reward,
    push_solved,
    push_success,
)
from ceeus_torchrl.rewards.task import (
    FlipReward,
    PickAndPlaceReward,
    PushReward,
    StackReward,
    TaskReward,
    ThrowReward,
    task_reward,
)

__all__: list[str] = [
    "EnsembleDisagreementReward",
    "FlipReward",
    "PickAndPlaceReward",
    "PushReward",
    "StackReward",
    "TaskReward",
    "ThrowReward",
    "task_reward",
    "flip_reward",
    "flip_solved",
    "flip_success",
    "num_solved_blocks",
    "pick_and_place_reward",
    "pick_and_place_success",
    "stack_reward",
    "stack_success",
    "throw_reward",
    "throw_solved",
    "throw_success",
    "push_reward", "push_solved", "push_success"]
