"""ROBODESK Push green: press the green button.

Success (RoboDesk's light check): the green button's joint is below
:data:`~ceeus_torchrl.tasks.desk.BUTTON_PRESSED` (-0.00453 m). The button
springs back once released, so an episode counts as solved once success held
at some step (``scoring = "max"``, the semantics of RoboDesk's ``"success"``
reward), not at the final one.

Reward ``form="original"`` (the original code's cost negated, the published
default): ``R = -(press + 0.0005238) - 0.05 · ||ee - (x, y, 0.76)||``, with
``(x, y)`` the button's position, 0.76 m its holder's height and 0.0005238 m
the joint's rest depth. ``form="paper"`` (RoboDesk's button terms, on the state
alone): ``R = 0.75 · clip(1 - ||ee - button||, 0, 1) + 0.25 · clip(press / -0.00453, 0, 1)``,
with ``button`` the green button's entity position and ``press`` its joint
position. RoboDesk's second term is the pressed indicator; the graded press
depth here equals it from the threshold on and gives a planner a slope
towards it.

Episode length 150 steps (6 s), the original's: a scripted controller that
reads only the observation (tests/unit/test_robodesk_tasks.py) needs 9-33 steps
(seeds 0-19: above the button, then down). Planner: the original's zero-shot
controller, 64 samples, 5 elites, horizon 40 (docs/deviations.md D49).
"""

from __future__ import annotations

from typing import Any

import torch

from ceeus_torchrl.tasks import desk
from ceeus_torchrl.tasks.base import register_task

__all__ = ["BUTTON_REST_DEPTH", "PushGreen", "push_button_original_reward",
           "push_button_reward", "push_button_success"]

BUTTON_REST_DEPTH = -0.0005238
"""A button's joint position at rest (m): the original cost's offset."""


def push_button_reward(agent: torch.Tensor, objects: torch.Tensor, color: str = "green") -> torch.Tensor:
    """Dense button reward ``[...]`` in [0, 1] (see the module docstring)."""
    button = objects[..., desk.BUTTONS[color], desk.POS]
    pressed = (desk.button_press(objects, color) / desk.BUTTON_PRESSED).clamp(0.0, 1.0)
    return 0.75 * desk.reach_reward(agent, button) + 0.25 * pressed


def push_button_original_reward(agent: torch.Tensor, objects: torch.Tensor,
                                color: str = "green") -> torch.Tensor:
    """The original code's button cost negated, ``[...]`` (see the module docstring)."""
    button = objects[..., desk.BUTTONS[color], desk.POS]
    holder = torch.stack([button[..., 0], button[..., 1],
                          torch.full_like(button[..., 2], desk.BUTTON_REST_Z)], dim=-1)
    progress = BUTTON_REST_DEPTH - desk.button_press(objects, color)
    return progress + desk.original_shaping(agent, holder, 0.05)


def push_button_success(objects: torch.Tensor, color: str = "green") -> torch.Tensor:
    """1 where the button's joint is below :data:`~ceeus_torchrl.tasks.desk.BUTTON_PRESSED` (``[...]``)."""
    return (desk.button_press(objects, color) < desk.BUTTON_PRESSED).to(objects.dtype)


@register_task
class PushGreen(desk.DeskTask):
    """ROBODESK Push green (150 steps; 64 samples, 5 elites, horizon 40).

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.tasks import desk, get_task
        >>> task = get_task("robodesk", "push_green")
        >>> objects = torch.zeros(2, desk.NUM_ENTITIES, desk.ENTITY_DIM)
        >>> objects[:, desk.GREEN_BUTTON, 2] = desk.BUTTON_REST_Z + torch.tensor([-0.004, -0.005])
        >>> task.success(None, objects, None).tolist()
        [0.0, 1.0]
    """

    name = "push_green"
    episode_steps = 150
    eval_seed = 3103

    def reward(self, agent, objects, goal, *, form: str = "paper", **context: Any) -> torch.Tensor:
        if form == "original":
            return push_button_original_reward(agent, objects, "green")
        return push_button_reward(agent, objects, "green")

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return push_button_success(objects, "green")
