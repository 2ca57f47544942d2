"""ROBODESK Push green: press the green button.

Success (RoboDesk's light check): the green button's joint is below
:data:`~ceeus_torchrl.tasks.desk.BUTTON_PRESSED` (-0.00453 m). The button
springs back once released, so an episode counts as solved once success held
at some step (``scoring = "max"``, the semantics of RoboDesk's ``"success"``
reward), not at the final one.

Dense reward (RoboDesk's button terms, on the state alone):
``R = 0.75 · clip(1 - ||ee - button||, 0, 1) + 0.25 · clip(press / -0.00453, 0, 1)``,
with ``button`` the green button's entity position and ``press`` its joint
position. RoboDesk's second term is the pressed indicator; the graded press
depth here equals it from the threshold on and gives a planner a slope
towards it.

Episode length 100 steps (4 s): a scripted controller that reads only the
observation (tests/test_robodesk_tasks.py) needs 9-33 steps (seeds 0-19: above
the button, then down); three times the longest, the shortest episode of the
ROBODESK tasks. Planner (none published for this task): the original's
RoboDesk controller sizes, 64 samples and 5 elites, and a 30-step horizon
(docs/deviations.md D49).
"""

from __future__ import annotations

from typing import Any

import torch

from ceeus_torchrl.tasks import desk
from ceeus_torchrl.tasks.base import register_task

__all__ = ["PushGreen", "push_button_reward", "push_button_success"]


def push_button_reward(agent: torch.Tensor, objects: torch.Tensor, color: str = "green") -> torch.Tensor:
    """Dense button reward ``[...]`` in [0, 1] (see the module docstring)."""
    button = objects[..., desk.BUTTONS[color], desk.POS]
    pressed = (desk.button_press(objects, color) / desk.BUTTON_PRESSED).clamp(0.0, 1.0)
    return 0.75 * desk.reach_reward(agent, button) + 0.25 * pressed


def push_button_success(objects: torch.Tensor, color: str = "green") -> torch.Tensor:
    """1 where the button's joint is below :data:`~ceeus_torchrl.tasks.desk.BUTTON_PRESSED` (``[...]``)."""
    return (desk.button_press(objects, color) < desk.BUTTON_PRESSED).to(objects.dtype)


@register_task
class PushGreen(desk.DeskTask):
    """ROBODESK Push green (100 steps; 64 samples, 5 elites, horizon 30).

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
    episode_steps = 100
    eval_seed = 3103

    def reward(self, agent, objects, goal, *, form: str = "paper", **context: Any) -> torch.Tensor:
        return push_button_reward(agent, objects, "green")

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return push_button_success(objects, "green")
