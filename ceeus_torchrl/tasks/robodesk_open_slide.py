"""ROBODESK Open slide: slide the cabinet door open by more than 0.55 m.

Success (RoboDesk's): the slide's joint exceeds 0.55 (of its 0.6 m range),
i.e. :func:`~ceeus_torchrl.tasks.desk.slide_opening` > 0.55. An episode counts
as solved once success held at some step (``scoring = "max"``).

Reward ``form="original"`` (the original code's cost negated, the published
default): ``R = opening - 0.55 - 0.05 · ||ee - slide||``, with ``slide`` the
sliding door's body position. ``form="paper"`` (RoboDesk's slide terms, on the
state alone): ``R = 0.9 · (0.75 · clip(opening / 0.6, 0, 1) + 0.25 · clip(1 - ||ee - t||, 0, 1))
+ 0.1 · (0.33 [flat block stayed] + 0.33 [upright block stayed] + 0.34 [ball stayed])``,
where ``t`` is the handle (:data:`~ceeus_torchrl.tasks.desk.SLIDE_HANDLE_OFFSET`
from the slide body) less 0.15 m in x, the side from which the door is
pushed open, and an entity "stayed" while it is within 0.01 m of its
position at reset (the goal).

Episode length 250 steps (10 s), the original's: a scripted controller that
reads only the observation (tests/unit/test_robodesk_tasks.py) needs 52-91 steps
(seeds 0-39: to the handle's left side, then push it 0.35-0.55 m to the
right). Planner: the original's zero-shot controller, 64 samples, 5 elites,
horizon 40 (docs/deviations.md D49).
"""

from __future__ import annotations

from typing import Any

import torch

from ceeus_torchrl.tasks import desk
from ceeus_torchrl.tasks.base import register_task

__all__ = [
    "OpenSlide",
    "SLIDE_OPEN_THRESHOLD",
    "SLIDE_PROGRESS_SCALE",
    "SLIDE_TARGET_SHIFT",
    "STAY_PUT_THRESHOLD",
    "open_slide_original_reward",
    "open_slide_reward",
    "open_slide_success",
]

SLIDE_OPEN_THRESHOLD = 0.55
"""Opening (m) beyond which the slide counts as open."""
SLIDE_PROGRESS_SCALE = 0.6
"""The slide's full travel (m): the reward's progress term is the opened fraction."""
SLIDE_TARGET_SHIFT = 0.15
"""The reaching target lies this far (m) left (-x) of the handle."""
STAY_PUT_THRESHOLD = 0.01
"""A free body that moved less than this (m) from its reset position stayed put."""
_STAY_PUT_WEIGHTS = ((desk.FLAT_BLOCK, 0.33), (desk.UPRIGHT_BLOCK, 0.33), (desk.BALL, 0.34))


def open_slide_original_reward(agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
    """The original code's slide cost negated, ``[...]`` (see the module docstring)."""
    progress = desk.slide_opening(objects) - SLIDE_OPEN_THRESHOLD
    return progress + desk.original_shaping(agent, objects[..., desk.SLIDE, desk.POS], 0.05)


def open_slide_reward(agent: torch.Tensor, objects: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Dense slide reward ``[...]`` in [0, 1] (see the module docstring)."""
    progress = (desk.slide_opening(objects) / SLIDE_PROGRESS_SCALE).clamp(0.0, 1.0)
    target = desk.slide_handle(objects)
    target = target - target.new_tensor((SLIDE_TARGET_SHIFT, 0.0, 0.0))
    task = 0.75 * progress + 0.25 * desk.reach_reward(agent, target)
    stayed = sum(
        weight * (desk.moved(objects, goal, index) < STAY_PUT_THRESHOLD).to(objects.dtype)
        for index, weight in _STAY_PUT_WEIGHTS
    )
    return 0.9 * task + 0.1 * stayed


def open_slide_success(objects: torch.Tensor) -> torch.Tensor:
    """1 where the slide is open by more than 0.55 m, else 0 (``[...]``)."""
    return (desk.slide_opening(objects) > SLIDE_OPEN_THRESHOLD).to(objects.dtype)


@register_task
class OpenSlide(desk.DeskTask):
    """ROBODESK Open slide (250 steps; 64 samples, 5 elites, horizon 40).

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.tasks import desk, get_task
        >>> task = get_task("robodesk", "open_slide")
        >>> objects = torch.zeros(2, desk.NUM_ENTITIES, desk.ENTITY_DIM)
        >>> objects[:, desk.SLIDE, 0] = torch.tensor([0.2, 0.3])  # 0.5 and 0.6 m open
        >>> task.success(None, objects, None).tolist()
        [0.0, 1.0]
    """

    name = "open_slide"
    episode_steps = 250
    eval_seed = 3102

    def reward(self, agent, objects, goal, *, form: str = "paper", **context: Any) -> torch.Tensor:
        if form == "original":
            return open_slide_original_reward(agent, objects)
        return open_slide_reward(agent, objects, goal)

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return open_slide_success(objects)
