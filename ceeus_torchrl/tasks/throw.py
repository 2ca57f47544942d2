"""CONSTRUCTION Throwing: land every block in a goal site beyond the arm's reach (Eqs. S5-S7).

Goal sites are 0.2 × 0.2 pads at angles spread over 50°-130° around the
robot base, 0.16-0.20 m beyond the manipulability radius 0.8531 m. Reward
(``form="paper"``), on x-y only:
``R = Σ_i (-1 + Π_d [|Δ_d| < 0.1]) + 0.001·Σ_d (-1 + exp(-0.5 |Δ_d|))``.
``form="original"`` (docs/deviations.md D16): a block is unsolved when ``|Δx|`` or ``|Δy|``
exceeds 0.1 or ``|Δz|`` the resting height, and the dense term is
``-mean over x, y, z of (1 - exp(-0.5 max(|Δ|, b)))``. Success: the fraction
of blocks inside their site at the last step.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import Task, register_task
from ceeus_torchrl.tasks.blocks import check_blocks

__all__ = [
    "MANIPULABILITY_RADIUS",
    "ROBOT_BASE_XY",
    "THROW_DENSE_SCALE",
    "THROW_THRESHOLD",
    "Throw",
    "throw_reward",
    "throw_solved",
    "throw_success",
]

THROW_THRESHOLD = 0.1
"""Half-size of the 0.2 × 0.2 goal site (m); δ = δ_eval."""
THROW_DENSE_SCALE = 1e-3
"""Scale η of the dense exponential-kernel term."""
ROBOT_BASE_XY = (0.69189994, 0.74409998)
"""x-y of the Fetch base, the centre of the goal-site arc."""
MANIPULABILITY_RADIUS = 0.8531
"""Reach of the arm from its base (m); the sites lie 0.16-0.20 m beyond it."""


def throw_solved(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = THROW_THRESHOLD
) -> torch.Tensor:
    """Whether each block centre lies in its site, ``|dx|, |dy| <= threshold`` (``[..., N]``)."""
    check_blocks(objects, goal)
    return ((objects[..., :2] - goal[..., :2]).abs() <= threshold).all(-1)


def throw_success(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = THROW_THRESHOLD
) -> torch.Tensor:
    """Fraction ``[...]`` of blocks in their site."""
    return throw_solved(objects, goal, threshold).to(objects.dtype).mean(-1)


def throw_reward(
    objects: torch.Tensor,
    goal: torch.Tensor,
    *,
    threshold: float = THROW_THRESHOLD,
    dense_scale: float = THROW_DENSE_SCALE,
    form: str = "paper",
    height_threshold: float = 0.4245,
) -> torch.Tensor:
    """Throwing reward ``[...]`` (see the module docstring for both forms).

    Examples:
        >>> throw_reward(torch.zeros(2, 12), torch.zeros(2, 3))
        tensor(0.)
    """
    check_blocks(objects, goal)
    if form == "paper":
        delta = (objects[..., :2] - goal[..., :2]).abs()
        sparse = (delta < threshold).all(-1).to(objects.dtype) - 1.0
        dense = (torch.exp(-0.5 * delta) - 1.0).sum(-1)
        return (sparse + dense_scale * dense).sum(-1)
    if form == "original":
        delta = (objects[..., :3] - goal).abs()
        buffer = torch.tensor(
            (threshold, threshold, height_threshold), dtype=delta.dtype, device=delta.device
        )
        clipped = torch.maximum(delta, buffer)
        unsolved = (clipped > buffer).any(-1).to(objects.dtype)
        dense = (1.0 - torch.exp(-0.5 * clipped)).mean(-1)
        return -(unsolved + dense_scale * dense).sum(-1)
    raise ValueError(f"throw_reward: form must be 'paper' or 'original', got {form!r}")


@register_task
class Throw(Task):
    """CONSTRUCTION Throwing (Table S4: H 35, β 2.0; four blocks, 200 steps).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> get_task("construction", "throw").planner_config().planning_horizon
        35
    """

    name = "throw"
    env = "construction"
    num_objects = 4
    episode_steps = 200
    goal_dim = 3
    reward_forms = ("paper", "original")
    scoring = "final"
    eval_seed = 0  # the original leaves it unset
    goal_marker = "pad"
    block_spacing = 0.08
    planner = {"planning_horizon": 35, "noise_beta": 2.0}

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        n = env.num_objects
        phi = np.linspace(math.radians(50.0), math.radians(130.0), n)
        rng.shuffle(phi)
        radius = MANIPULABILITY_RADIUS + rng.uniform(0.16, 0.20, size=n)
        goals = np.zeros((n, 3))
        goals[:, 0] = ROBOT_BASE_XY[0] + radius * np.sin(phi)
        goals[:, 1] = ROBOT_BASE_XY[1] + radius * np.cos(phi)
        goals[:, 2] = env.height_offset
        return goals

    def constants(self, env: Any) -> dict[str, Any]:
        """The original form's z tolerance is the env's resting height."""
        return {"height_threshold": float(env.height_offset)}

    def reward(
        self, agent, objects, goal, *, form: str = "paper", height_threshold: float = 0.4245,
        **context: Any,
    ) -> torch.Tensor:
        return throw_reward(objects, goal, form=form, height_threshold=height_threshold)

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return throw_success(objects, goal)
