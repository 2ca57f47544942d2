"""CONSTRUCTION move_block: the first block to a random target, in the air half of the
time (offline RL, §C.5 task ii; FetchPickAndPlace).

Sparse reward and success ``1[||block_0 - g|| < 0.05]`` (Eq. S9; δ = 0.05 m,
docs/deviations.md D50). The target is Pick & Place's first goal
(:func:`~ceeus_torchrl.tasks.blocks.sample_lift_goal`): near the gripper's
start, on the table or, with probability 0.5, 0.1-0.45 m above it; 100 steps.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import register_task
from ceeus_torchrl.tasks.blocks import sample_lift_goal
from ceeus_torchrl.tasks.construction_reach_ee import CONSTRUCTION_GOAL_THRESHOLD
from ceeus_torchrl.tasks.goals import GoalReachingTask, shared_goal

__all__ = ["ConstructionMoveBlock"]


@register_task
class ConstructionMoveBlock(GoalReachingTask):
    """CONSTRUCTION: the first block to a target that is in the air in half of the episodes.

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.tasks import get_task
        >>> task = get_task("construction", "move_block")
        >>> float(task.success(torch.zeros(10), torch.zeros(2, 12), torch.zeros(2, 3)))
        1.0
    """

    name = "move_block"
    env = "construction"
    num_objects = 1
    episode_steps = 100
    goal_dim = 3
    threshold = CONSTRUCTION_GOAL_THRESHOLD
    goal_marker = "sphere"

    def achieved_goal(self, agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        return objects[..., 0, :3]

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        target = sample_lift_goal(env.initial_gripper_pos, env.height_offset, rng)
        return shared_goal(target, env.num_objects)
