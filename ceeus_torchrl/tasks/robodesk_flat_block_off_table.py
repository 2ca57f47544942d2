"""ROBODESK Flat block off table: push the flat block off the desk, leave the others.

Success (RoboDesk's, as written): the flat block's z is below 0.6 m (the desk
top is at 0.76 m) while the ball and the upright block each are within 0.01 m
(3-D) of their positions at reset, the goal. ``success_form="original"``
checks the flat block alone, which is what RoboDesk's code amounts to (its
reset positions are a view of the live simulator array, docs/deviations.md
D49); the zero-shot recipes default to it, as to every task's original form. An episode counts as solved once success
held at some step (``scoring = "max"``).

Reward ``form="original"`` (the original code's cost negated, the published
default): ``R = 1 - z / 0.77478449 - 0.001 · ||ee - flat block||``, with 0.77478449 m
the flat block's resting height in the original. ``form="paper"`` (RoboDesk's
push-off-table terms, on the state alone), with
``z₀`` the flat block's height at reset and ``d_k`` how far the ball and the
upright block moved:
``R = 0.75 · clip(0.8 · (1 - z / z₀) + 0.1 · (1 - d_ball / 5) + 0.1 · (1 - d_upright / 5), 0, 1)
+ 0.25 · clip(1 - ||ee - flat block||, 0, 1)``.

Episode length 300 steps (12 s), the original's: a scripted controller that
reads only the observation (tests/unit/test_robodesk_tasks.py) needs 42-158 steps,
71 in the median (it solves 92 of seeds 0-99: over to just behind the block,
down, push it over the desk's front edge, and again when the fingers slip past
it). Planner: the original's zero-shot controller, 64 samples, 5 elites,
horizon 40 (docs/deviations.md D49).
"""

from __future__ import annotations

from typing import Any

import torch

from ceeus_torchrl.tasks import desk
from ceeus_torchrl.tasks.base import register_task

__all__ = [
    "FlatBlockOffTable",
    "MOVEMENT_SCALE",
    "OFF_TABLE_Z",
    "STAY_PUT_THRESHOLD",
    "FLAT_BLOCK_REST_Z",
    "flat_block_off_table_original_reward",
    "flat_block_off_table_reward",
    "flat_block_off_table_success",
]

OFF_TABLE_Z = 0.6
"""The flat block is off the desk below this height (m)."""
STAY_PUT_THRESHOLD = 0.01
"""The ball and the upright block must stay within this distance (m) of their reset positions."""
MOVEMENT_SCALE = 5.0
"""Distance (m) that scales the reward's stay-put terms (RoboDesk's ``max_dist``)."""
_OTHERS = (desk.BALL, desk.UPRIGHT_BLOCK)
FLAT_BLOCK_REST_Z = 0.77478449
"""The flat block's resting height in the original code (m): its cost's scale."""


def flat_block_off_table_original_reward(agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
    """The original code's push-off-table cost negated, ``[...]`` (see the module docstring)."""
    block = objects[..., desk.FLAT_BLOCK, desk.POS]
    return 1.0 - block[..., 2] / FLAT_BLOCK_REST_Z + desk.original_shaping(agent, block, 0.001)


def flat_block_off_table_reward(
    agent: torch.Tensor, objects: torch.Tensor, goal: torch.Tensor
) -> torch.Tensor:
    """Dense push-off-table reward ``[...]`` in [0, 1] (see the module docstring)."""
    block = objects[..., desk.FLAT_BLOCK, desk.POS]
    pushed = 1.0 - block[..., 2] / goal[..., desk.FLAT_BLOCK, 2]
    stay = [1.0 - desk.moved(objects, goal, index) / MOVEMENT_SCALE for index in _OTHERS]
    task = (0.8 * pushed + 0.1 * stay[0] + 0.1 * stay[1]).clamp(0.0, 1.0)
    return 0.75 * task + 0.25 * desk.reach_reward(agent, block)


def flat_block_off_table_success(
    objects: torch.Tensor, goal: torch.Tensor, form: str = "paper"
) -> torch.Tensor:
    """1 where the flat block is off the desk and the others stayed put, else 0 (``[...]``).

    ``form="original"`` checks the flat block alone: what RoboDesk's check
    amounts to, since the reset positions it compares with are a view of the
    live simulator array (docs/deviations.md D49).
    """
    off = objects[..., desk.FLAT_BLOCK, 2] < OFF_TABLE_Z
    if form == "paper":
        for index in _OTHERS:
            off = off & (desk.moved(objects, goal, index) < STAY_PUT_THRESHOLD)
    return off.to(objects.dtype)


@register_task
class FlatBlockOffTable(desk.DeskTask):
    """ROBODESK Flat block off table (300 steps; 64 samples, 5 elites, horizon 40).

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.tasks import desk, get_task
        >>> task = get_task("robodesk", "flat_block_off_table")
        >>> goal = torch.zeros(desk.NUM_ENTITIES, 3)
        >>> goal[:, 2] = 0.8
        >>> objects = torch.zeros(2, desk.NUM_ENTITIES, desk.ENTITY_DIM)
        >>> objects[..., desk.POS] = goal
        >>> objects[:, desk.FLAT_BLOCK, 2] = 0.1  # on the floor ...
        >>> objects[1, desk.BALL, 0] = 0.02  # ... but the ball rolled 2 cm
        >>> task.success(None, objects, goal).tolist()
        [1.0, 0.0]
        >>> task.success(None, objects, goal, form="original").tolist()  # the flat block alone
        [1.0, 1.0]
    """

    name = "flat_block_off_table"
    episode_steps = 300
    eval_seed = 3104
    success_forms = ("paper", "original")

    def reward(self, agent, objects, goal, *, form: str = "paper", **context: Any) -> torch.Tensor:
        if form == "original":
            return flat_block_off_table_original_reward(agent, objects)
        return flat_block_off_table_reward(agent, objects, goal)

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return flat_block_off_table_success(objects, goal, form)
