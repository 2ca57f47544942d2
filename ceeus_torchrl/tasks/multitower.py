"""CONSTRUCTION Multi-tower stacking: the blocks go to 1-3 towers (Eq. S3, as Stacking).

One tower for N < 3, two for 3 ≤ N ≤ 5, else three; N = 4 gives the paper's
"2+2". Tower bases are at least 0.06 m apart; block ``i`` goes to tower
``i mod towers``. Reward, success and scoring are those of Stacking.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ceeus_torchrl.tasks.base import register_task
from ceeus_torchrl.tasks.blocks import TARGET_RANGE
from ceeus_torchrl.tasks.stack import Stack


def num_towers(num_blocks: int) -> int:
    """Towers for ``num_blocks`` blocks: 1 below 3, 2 up to 5, else 3."""
    return 1 if num_blocks < 3 else (2 if num_blocks <= 5 else 3)


@register_task
class Multitower(Stack):
    """CONSTRUCTION Multi-tower stacking (Table S4 as Stacking; four blocks, 2+2).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> get_task("construction", "multitower").num_objects
        4
    """

    name = "multitower"
    num_objects = 4

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        n, g0, h = env.num_objects, env.initial_gripper_pos, env.height_offset
        towers = num_towers(n)
        bases: list[np.ndarray] = []
        for _ in range(towers):
            xy = g0[:2] + rng.uniform(-TARGET_RANGE, TARGET_RANGE, 2)
            while not all(np.linalg.norm(xy - b) >= 0.06 for b in bases):
                xy = g0[:2] + rng.uniform(-TARGET_RANGE, TARGET_RANGE, 2)
            bases.append(xy)
        heights = [h] * towers
        goals = np.zeros((n, 3))
        for i in range(n):
            t = i % towers
            goals[i, :2] = bases[t]
            goals[i, 2] = heights[t]
            heights[t] += 0.05
        return goals
