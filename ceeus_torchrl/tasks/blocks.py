"""Geometry shared by the CONSTRUCTION tasks: block layout, distances and goal ranges.

Block states are ``[..., N, 12]``: position 0:3, XYZ Euler angles 3:6, linear
6:9 and angular 9:12 velocity (times dt); the agent is ``[..., 10]`` with the
grip position at 0:3; goals are ``[..., N, 3]`` (Flip: goal Euler angles).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["TARGET_RANGE", "block_distances", "check_blocks", "sample_lift_goal"]

TARGET_RANGE = 0.15
"""Half-width of the box around the gripper's start in which goals are drawn (m)."""


def check_blocks(objects: torch.Tensor, goal: torch.Tensor | None = None) -> None:
    """Raise a clear ``ValueError`` unless ``objects`` / ``goal`` have the block layout."""
    if objects.dim() < 2 or objects.shape[-1] < 6:
        raise ValueError(
            f"objects must have shape [..., N, 12] (position, Euler, velocities), "
            f"got {tuple(objects.shape)}"
        )
    if goal is not None and (
        goal.dim() < 2 or goal.shape[-1] != 3 or goal.shape[-2] != objects.shape[-2]
    ):
        raise ValueError(
            f"goal must have shape [..., N, 3] with N = {objects.shape[-2]} as in objects, "
            f"got {tuple(goal.shape)}"
        )


def block_distances(objects: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Euclidean distance ``[..., N]`` of each block position to its goal.

    Examples:
        >>> block_distances(torch.zeros(2, 12), torch.ones(2, 3)).shape
        torch.Size([2])
    """
    check_blocks(objects, goal)
    return torch.linalg.vector_norm(objects[..., :3] - goal, dim=-1)


def sample_lift_goal(initial_gripper_pos: np.ndarray, height_offset: float,
                     rng: np.random.Generator) -> np.ndarray:
    """A block goal ``[3]`` near the gripper's start, in the air with probability 0.5.

    ``g0 + U(-0.15, 0.15)^3 + (-0.05, 0, 0)`` with ``z`` on the table
    (``height_offset``), raised by ``U(0.1, 0.45)`` in half of the draws (the
    first goal of Pick & Place, and the goal of the offline ``move_block``).
    """
    goal = initial_gripper_pos + rng.uniform(-TARGET_RANGE, TARGET_RANGE, 3) + np.array([-0.05, 0.0, 0.0])
    goal[2] = height_offset
    if rng.uniform() < 0.5:
        goal[2] += rng.uniform(0.1, 0.45)
    return goal
