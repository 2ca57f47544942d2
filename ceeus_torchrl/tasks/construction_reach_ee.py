"""CONSTRUCTION reach_ee: move the end effector to a random target (offline RL, §C.5 task i).

Sparse reward and success ``1[||grip - g|| < 0.05]`` (Eq. S9; δ = 0.05 m,
a block's size, docs/deviations.md D50). The target is drawn as FetchReach
draws it, ``g0 + U(-0.15, 0.15)^3`` around the gripper's start ``g0``, with
its height kept at least a block centre above the table (docs/deviations.md D50);
50 steps, as FetchReach.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import register_task
from ceeus_torchrl.tasks.blocks import TARGET_RANGE
from ceeus_torchrl.tasks.goals import GoalReachingTask, shared_goal

__all__ = ["CONSTRUCTION_GOAL_THRESHOLD", "ReachEndEffector"]

CONSTRUCTION_GOAL_THRESHOLD = 0.05
"""δ of the CONSTRUCTION goal tasks (m): a block's size, FetchReach's threshold."""


@register_task
class ReachEndEffector(GoalReachingTask):
    """CONSTRUCTION: the gripper to a target in the box around its start.

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.tasks import get_task
        >>> task = get_task("construction", "reach_ee")
        >>> float(task.reward(torch.zeros(10), torch.zeros(1, 12), torch.full((1, 3), 0.04)))
        0.0
    """

    name = "reach_ee"
    env = "construction"
    num_objects = 1
    episode_steps = 50
    goal_dim = 3
    threshold = CONSTRUCTION_GOAL_THRESHOLD

    def achieved_goal(self, agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        return agent[..., :3]

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        target = env.initial_gripper_pos + rng.uniform(-TARGET_RANGE, TARGET_RANGE, 3)
        target[2] = max(target[2], env.height_offset)
        return shared_goal(target, env.num_objects)
