"""CONSTRUCTION Flipping: roll every block by +90° about x (Eq. S8).

``R = Σ_i (-1 + [|α_x,i - g_x,i| < 5°]) - 0.001·||grip - s_init||``, where
``s_init`` is the gripper position after reset (a constant of the env, since
CONSTRUCTION resets the robot deterministically). Success: the fraction of
blocks whose first Euler angle is within 0.087 rad of the goal's at the last
step; -90° does not count.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import Task, register_task
from ceeus_torchrl.tasks.blocks import check_blocks

__all__ = [
    "FLIP_EVAL_THRESHOLD",
    "FLIP_SHAPING",
    "FLIP_THRESHOLD",
    "Flip",
    "flip_reward",
    "flip_solved",
    "flip_success",
]

FLIP_THRESHOLD = math.radians(5.0)
"""Reward threshold on the first Euler angle (rad)."""
FLIP_EVAL_THRESHOLD = 0.087
"""Success threshold on the first Euler angle (rad, the original's 0.087)."""
FLIP_SHAPING = 1e-3
"""Scale η of the gripper-to-initial-position distance (docs/deviations.md D24)."""


def flip_solved(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = FLIP_EVAL_THRESHOLD
) -> torch.Tensor:
    """Whether each block's first Euler angle is within ``threshold`` of the goal's (``[..., N]``)."""
    check_blocks(objects, goal)
    return (objects[..., 3] - goal[..., 0]).abs() <= threshold


def flip_success(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = FLIP_EVAL_THRESHOLD
) -> torch.Tensor:
    """Fraction ``[...]`` of blocks flipped."""
    return flip_solved(objects, goal, threshold).to(objects.dtype).mean(-1)


def flip_reward(
    agent: torch.Tensor,
    objects: torch.Tensor,
    goal: torch.Tensor,
    initial_gripper_pos: torch.Tensor | tuple[float, float, float],
    *,
    threshold: float = FLIP_THRESHOLD,
    shaping: float = FLIP_SHAPING,
) -> torch.Tensor:
    """Flipping reward ``[...]``, Eq. S8.

    Examples:
        >>> objects = torch.zeros(2, 12); objects[:, 3] = math.pi / 2
        >>> goal = torch.zeros(2, 3); goal[:, 0] = math.pi / 2
        >>> flip_reward(torch.zeros(10), objects, goal, torch.zeros(3))
        tensor(0.)
    """
    check_blocks(objects, goal)
    solved = ((objects[..., 3] - goal[..., 0]).abs() < threshold).to(objects.dtype)
    init = torch.as_tensor(initial_gripper_pos, dtype=agent.dtype, device=agent.device)
    dist = torch.linalg.vector_norm(agent[..., :3] - init, dim=-1)
    return (solved - 1.0).sum(-1) - shaping * dist


@register_task
class Flip(Task):
    """CONSTRUCTION Flipping (Table S4: execute the best sequence; four blocks, 500 steps).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> get_task("construction", "flip").planner_config().use_mean_actions
        False
    """

    name = "flip"
    env = "construction"
    num_objects = 4
    episode_steps = 500
    goal_dim = 3
    reward_forms = ("paper", "original")
    scoring = "final"
    eval_seed = 61743
    planner = {"use_mean_actions": False}

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        goals = np.zeros((env.num_objects, 3))
        goals[:, 0] = math.pi / 2
        return goals

    def constants(self, env: Any) -> dict[str, Any]:
        """The gripper position after reset."""
        return {
            "initial_gripper_pos": torch.as_tensor(env.initial_gripper_pos, dtype=torch.float32)
        }

    def reward(
        self, agent, objects, goal, *, form: str = "paper", initial_gripper_pos=None,
        **context: Any,
    ) -> torch.Tensor:
        if initial_gripper_pos is None:
            raise ValueError(
                "flip reward: initial_gripper_pos is missing; build the reward with "
                "TaskReward.from_env(env) or pass constants={'initial_gripper_pos': ...}"
            )
        return flip_reward(agent, objects, goal, initial_gripper_pos)

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return flip_success(objects, goal)
