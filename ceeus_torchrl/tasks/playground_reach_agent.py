"""PLAYGROUND reach_agent: move the agent to a random target (offline RL, §C.5 task i).

Sparse reward and success ``1[||agent_xy - g|| < 0.2]`` (Eq. S9; δ = 0.2,
the agent's diameter: the paper leaves δ unstated, docs/deviations.md D50).
The target ``g ~ U(-1.7, 1.7)^2`` is Push's target range; 100 steps.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import register_task
from ceeus_torchrl.tasks.goals import GoalReachingTask, shared_goal
from ceeus_torchrl.tasks.push import PUSH_GOAL_RANGE

__all__ = ["PLAYGROUND_GOAL_THRESHOLD", "ReachAgent"]

PLAYGROUND_GOAL_THRESHOLD = 0.2
"""δ of the PLAYGROUND goal tasks: the agent's diameter, about an object's size."""


@register_task
class ReachAgent(GoalReachingTask):
    """PLAYGROUND: the agent to a target drawn uniformly over the arena.

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.tasks import get_task
        >>> task = get_task("playground", "reach_agent")
        >>> agent = torch.tensor([0.1, 0.0, 0.0, 0.0])
        >>> float(task.success(agent, torch.zeros(4, 6), torch.zeros(4, 2)))
        1.0
    """

    name = "reach_agent"
    env = "playground"
    num_objects = 4
    episode_steps = 100
    goal_dim = 2
    threshold = PLAYGROUND_GOAL_THRESHOLD

    def achieved_goal(self, agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        return agent[..., :2]

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        return shared_goal(rng.uniform(-PUSH_GOAL_RANGE, PUSH_GOAL_RANGE, size=2), env.num_objects)
