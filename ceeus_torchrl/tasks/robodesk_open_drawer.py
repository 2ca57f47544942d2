"""ROBODESK Open drawer: pull the drawer out by more than 0.2 m.

Success (RoboDesk's): the drawer's joint is below -0.2, i.e.
:func:`~ceeus_torchrl.tasks.desk.drawer_opening` exceeds 0.2 m. An episode
counts as solved once success held at some step (``scoring = "max"``, the
semantics of RoboDesk's ``"success"`` reward).

Reward ``form="original"`` (the original code's cost negated, the published
default): ``R = opening - 0.2 - 0.05 · ||ee - drawer||``, with ``drawer`` the
drawer's body position. ``form="paper"`` (RoboDesk's drawer terms, on the state
alone): ``R = clip(0.75 · opening / 0.3 + 0.25 · clip(1 - ||ee - handle||, 0, 1), 0, 1)``,
with the handle at a fixed offset from the drawer body
(:data:`~ceeus_torchrl.tasks.desk.DRAWER_HANDLE_OFFSET`).

Goal: every entity's position at reset (``[8, 3]``); unused by this task's
reward and success, kept for a uniform ROBODESK task interface.

Episode length 250 steps (10 s), the original's: a scripted controller that
reads only the observation (tests/unit/test_robodesk_tasks.py) needs 36-77 steps
(seeds 0-39: a detour that turns the wrist over, then down behind the
handle's bar and pull). Planner: the original's zero-shot controller, 64
samples, 5 elites, horizon 40 (docs/deviations.md D49).
"""

from __future__ import annotations

from typing import Any

import torch

from ceeus_torchrl.tasks import desk
from ceeus_torchrl.tasks.base import register_task

__all__ = [
    "DRAWER_OPEN_THRESHOLD",
    "DRAWER_PROGRESS_SCALE",
    "OpenDrawer",
    "open_drawer_original_reward",
    "open_drawer_reward",
    "open_drawer_success",
]

DRAWER_OPEN_THRESHOLD = 0.2
"""Opening (m) beyond which the drawer counts as open."""
DRAWER_PROGRESS_SCALE = 0.3
"""Opening (m) at which the reward's progress term saturates (RoboDesk's)."""


def open_drawer_reward(agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
    """Dense drawer reward ``[...]`` in [0, 1] (see the module docstring)."""
    # RoboDesk clips the sum, not the progress: past 0.3 m the reach term still counts.
    progress = desk.drawer_opening(objects).abs() / DRAWER_PROGRESS_SCALE
    reach = desk.reach_reward(agent, desk.drawer_handle(objects))
    return (0.75 * progress + 0.25 * reach).clamp(0.0, 1.0)


def open_drawer_original_reward(agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
    """The original code's drawer cost negated, ``[...]`` (see the module docstring)."""
    progress = desk.drawer_opening(objects) - DRAWER_OPEN_THRESHOLD
    return progress + desk.original_shaping(agent, objects[..., desk.DRAWER, desk.POS], 0.05)


def open_drawer_success(objects: torch.Tensor) -> torch.Tensor:
    """1 where the drawer is open by more than 0.2 m, else 0 (``[...]``)."""
    return (desk.drawer_opening(objects) > DRAWER_OPEN_THRESHOLD).to(objects.dtype)


@register_task
class OpenDrawer(desk.DeskTask):
    """ROBODESK Open drawer (250 steps; 64 samples, 5 elites, horizon 40).

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.tasks import desk, get_task
        >>> task = get_task("robodesk", "open_drawer")
        >>> objects = torch.zeros(2, desk.NUM_ENTITIES, desk.ENTITY_DIM)
        >>> objects[:, desk.DRAWER, 1] = torch.tensor([0.7, 0.6])  # 0.15 and 0.25 m out
        >>> task.success(None, objects, None).tolist()
        [0.0, 1.0]
    """

    name = "open_drawer"
    episode_steps = 250
    eval_seed = 3101

    def reward(self, agent, objects, goal, *, form: str = "paper", **context: Any) -> torch.Tensor:
        if form == "original":
            return open_drawer_original_reward(agent, objects)
        return open_drawer_reward(agent, objects)

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return open_drawer_success(objects)
