"""PLAYGROUND move_object: move the first object to a random target (offline RL, §C.5 task ii).

Sparse reward and success ``1[||object_0_xy - g|| < 0.2]`` (Eq. S9; δ = 0.2,
about an object's size, docs/deviations.md D50). The first object is the first of
the canonical order (the cube in the free-play set); the target
``g ~ U(-1.7, 1.7)^2``; 200 steps (a free-play episode).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import register_task
from ceeus_torchrl.tasks.goals import GoalReachingTask, shared_goal
from ceeus_torchrl.tasks.playground_reach_agent import PLAYGROUND_GOAL_THRESHOLD
from ceeus_torchrl.tasks.push import PUSH_GOAL_RANGE

__all__ = ["PlaygroundMoveObject"]


@register_task
class PlaygroundMoveObject(GoalReachingTask):
    """PLAYGROUND: the first object to a target drawn uniformly over the arena.

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.tasks import get_task
        >>> task = get_task("playground", "move_object")
        >>> objects = torch.zeros(4, 6); objects[0, 0] = 0.5
        >>> float(task.reward(torch.zeros(4), objects, torch.zeros(4, 2)))
        0.0
    """

    name = "move_object"
    env = "playground"
    num_objects = 4
    episode_steps = 200
    goal_dim = 2
    threshold = PLAYGROUND_GOAL_THRESHOLD

    def achieved_goal(self, agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        return objects[..., 0, :2]

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        return shared_goal(rng.uniform(-PUSH_GOAL_RANGE, PUSH_GOAL_RANGE, size=2), env.num_objects)
