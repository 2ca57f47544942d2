"""CONSTRUCTION Stacking: build one tower at a random base (Eq. S3).

``R = Σ_i (-1 + [d_i < 0.02]) - 0.01·||grip - s_next||``, where ``s_next`` is
the block numbered by the count of blocks solved at the current real state
(goals are numbered from the table up), or the resting position (0, 0, 0)
once all are solved. The original also drops the shaping at predicted states
where more blocks are solved than at the real state (docs/deviations.md D17; on by default).
Success is 1 at a step where every block is within 0.02 m of its goal; an episode
scores 1 when the full tower stood on more than 5 steps (``scoring = "tower"``: in all,
counting steps complete together with the one before, the original's evaluation, or
in a row with ``counting="consecutive"``; docs/deviations.md D15).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import Task, register_task
from ceeus_torchrl.tasks.blocks import TARGET_RANGE, block_distances, check_blocks

__all__ = [
    "STACK_SHAPING",
    "STACK_THRESHOLD",
    "Stack",
    "num_solved_blocks",
    "stack_reward",
    "stack_success",
]

STACK_THRESHOLD = 0.02
"""A block is in place when its distance to the goal is below this (m); δ = δ_eval."""
STACK_SHAPING = 0.01
"""Scale η of the gripper-to-next-block distance."""


def num_solved_blocks(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = STACK_THRESHOLD
) -> torch.Tensor:
    """Number ``[...]`` (int64) of blocks within ``threshold`` of their goal.

    At the current real state this is the reward's "next block to stack".
    """
    return (block_distances(objects, goal) < threshold).sum(-1)


def stack_reward(
    agent: torch.Tensor,
    objects: torch.Tensor,
    goal: torch.Tensor,
    next_block: int | torch.Tensor,
    *,
    threshold: float = STACK_THRESHOLD,
    shaping: float = STACK_SHAPING,
    resting_position: tuple[float, float, float] | torch.Tensor = (0.0, 0.0, 0.0),
    mask_shaping: bool = True,
) -> torch.Tensor:
    """Stacking reward ``[...]``, Eq. S3 (single tower and multi-tower).

    Args:
        agent: ``[..., 10]`` agent states.
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions.
        next_block: blocks solved at the current real state; an int or a
            tensor broadcasting against ``objects.shape[:-2]``.
        threshold: δ (m).
        shaping: η.
        resting_position: the gripper's target once every block is solved.
        mask_shaping: drop the shaping where more than ``next_block`` blocks
            are solved (the original, docs/deviations.md D17).

    Examples:
        >>> stack_reward(torch.zeros(10), torch.zeros(2, 12), torch.zeros(2, 3), 2)
        tensor(0.)
    """
    check_blocks(objects, goal)
    n = objects.shape[-2]
    pos = objects[..., :3]
    solved = (torch.linalg.vector_norm(pos - goal, dim=-1) < threshold).to(pos.dtype)
    sparse = (solved - 1.0).sum(-1)
    k = torch.as_tensor(next_block, device=pos.device)
    if k.dtype.is_floating_point:
        k = k.round().long()
    onehot = (torch.arange(n, device=pos.device) == k.unsqueeze(-1)).to(pos.dtype)
    done = (k >= n).to(pos.dtype).unsqueeze(-1)
    rest = torch.as_tensor(resting_position, dtype=pos.dtype, device=pos.device)
    target = (onehot.unsqueeze(-1) * pos).sum(-2) + done * rest
    dist = torch.linalg.vector_norm(agent[..., :3] - target, dim=-1)
    if mask_shaping:
        dist = dist * (solved.sum(-1) <= k).to(pos.dtype)
    return sparse - shaping * dist


def stack_success(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = STACK_THRESHOLD
) -> torch.Tensor:
    """1.0 where every block is within ``threshold`` of its goal at this step, else 0.0."""
    return (block_distances(objects, goal) < threshold).all(-1).to(objects.dtype)


@register_task
class Stack(Task):
    """CONSTRUCTION Stacking, one tower (Table S4: execute the best sequence, cost ``best``).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> get_task("construction", "stack").planner_config().cost_along_trajectory
        'best'
    """

    name = "stack"
    env = "construction"
    num_objects = 2
    episode_steps = 600
    goal_dim = 3
    reward_forms = ("paper", "original")
    scoring = "tower"
    eval_seed = 0  # the original leaves it unset
    goal_marker = "sphere"
    planner = {"use_mean_actions": False, "cost_along_trajectory": "best"}

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        n, h = env.num_objects, env.height_offset
        base = env.initial_gripper_pos + rng.uniform(-TARGET_RANGE, TARGET_RANGE, 3)
        goals = np.zeros((n, 3))
        goals[:, :2] = base[:2] + np.array([-0.05, 0.0])
        goals[:, 2] = h + 0.05 * np.arange(n)
        return goals

    def state_context(self, agent, objects, goal) -> dict[str, torch.Tensor]:
        return {"next_block": num_solved_blocks(objects, goal)}

    def reward(self, agent, objects, goal, *, form: str = "paper", **context: Any) -> torch.Tensor:
        return stack_reward(agent, objects, goal, context["next_block"])

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return stack_success(objects, goal)
