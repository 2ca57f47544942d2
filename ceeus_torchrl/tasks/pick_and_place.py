"""CONSTRUCTION Pick & Place: every block to its own goal, one of them possibly in the air (Eq. S4).

``R = -Σ_i max(d_i, 0.025)``; success is the fraction of blocks within 0.05 m
(δ_eval), and an episode scores the largest fraction that occurs on more than five
steps in all (``scoring = "sustained"``, the original's evaluation; in a row with
``counting="consecutive"``; docs/deviations.md D14). Goals: the first is near the gripper's start, in
the air (0.1-0.45 m up) with probability 0.5; the others on the table, more
than 0.071 m apart; then the first and last are swapped. The original turns
shifted elites off here (docs/deviations.md D5).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import Task, register_task
from ceeus_torchrl.tasks.blocks import TARGET_RANGE, block_distances, sample_lift_goal

__all__ = [
    "PICK_AND_PLACE_EVAL_THRESHOLD",
    "PICK_AND_PLACE_THRESHOLD",
    "PickAndPlace",
    "pick_and_place_reward",
    "pick_and_place_success",
]

PICK_AND_PLACE_THRESHOLD = 0.025
"""Distance buffer δ of the reward (m)."""
PICK_AND_PLACE_EVAL_THRESHOLD = 0.05
"""Success threshold δ_eval (m)."""


def pick_and_place_reward(
    objects: torch.Tensor, goal: torch.Tensor, *, threshold: float = PICK_AND_PLACE_THRESHOLD
) -> torch.Tensor:
    """Pick & Place reward ``[...]``: ``-Σ_i max(d_i, threshold)``.

    Examples:
        >>> round(float(pick_and_place_reward(torch.zeros(4, 12), torch.zeros(4, 3))), 4)
        -0.1
    """
    return -block_distances(objects, goal).clamp_min(threshold).sum(-1)


def pick_and_place_success(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = PICK_AND_PLACE_EVAL_THRESHOLD
) -> torch.Tensor:
    """Fraction ``[...]`` of blocks within ``threshold`` of their goal."""
    return (block_distances(objects, goal) < threshold).to(objects.dtype).mean(-1)


@register_task
class PickAndPlace(Task):
    """CONSTRUCTION Pick & Place (Table S4: cost ``best``; five blocks, 400 steps).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> get_task("construction", "pick_and_place").planner_config("original").shift_elites
        False
    """

    name = "pick_and_place"
    env = "construction"
    num_objects = 5
    episode_steps = 400
    goal_dim = 3
    reward_forms = ("paper", "original")
    scoring = "sustained"
    eval_seed = 61743
    goal_marker = "sphere"
    planner = {"cost_along_trajectory": "best"}
    planner_original = {"shift_elites": False}

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        n, g0, h = env.num_objects, env.initial_gripper_pos, env.height_offset
        goals = np.zeros((n, 3))
        goals[0] = sample_lift_goal(g0, h, rng)
        for i in range(1, n):
            xy = g0[:2] + rng.uniform(-TARGET_RANGE, TARGET_RANGE, 2)
            while not all(np.linalg.norm(xy - goals[j, :2]) > 0.071 for j in range(i)):
                xy = g0[:2] + rng.uniform(-TARGET_RANGE, TARGET_RANGE, 2)
            goals[i] = (xy[0], xy[1], h)
        goals[[0, -1]] = goals[[-1, 0]]
        return goals

    def reward(self, agent, objects, goal, *, form: str = "paper", **context: Any) -> torch.Tensor:
        return pick_and_place_reward(objects, goal)

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return pick_and_place_success(objects, goal)
