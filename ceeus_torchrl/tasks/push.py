"""PLAYGROUND Push: move every object to one shared target (Eq. S2).

Reward ``R = Σ_i -max(||s_i - g||, 0.23)`` (``form="paper"``), or the
original code's cost ``-||max(|s - g|, 0.23)||_2`` with the maximum per
coordinate and one norm over the 2N vector (``form="original"``, docs/deviations.md
D12). Success is the fraction of objects within 0.35 of the target (L2,
``"paper"``) or inside the square box of half-width 0.35 (0.40 with more
than five objects; ``"original"``, docs/deviations.md D13, behind the published rates). One
target ``g ~ U(-1.7, 1.7)²`` is drawn per episode and shared by all objects.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import Task, register_task

__all__ = [
    "PUSH_GOAL_RANGE",
    "PUSH_REWARD_THRESHOLD",
    "PUSH_SUCCESS_THRESHOLD",
    "PUSH_SUCCESS_THRESHOLD_MANY",
    "Push",
    "push_reward",
    "push_solved",
    "push_success",
]

PUSH_GOAL_RANGE = 1.7
"""Half-width of the square the target is drawn from (the arena's 2.0 less 0.3)."""
PUSH_REWARD_THRESHOLD = 0.23
"""Dead-zone radius δ of the reward."""
PUSH_SUCCESS_THRESHOLD = 0.35
"""Evaluation threshold δ_eval."""
PUSH_SUCCESS_THRESHOLD_MANY = 0.40
"""Box half-width of the original success check with more than five objects."""
_FORMS = ("paper", "original")


def _diff(object_xy: torch.Tensor, goal: torch.Tensor, what: str) -> torch.Tensor:
    if object_xy.dim() < 2 or object_xy.shape[-1] != 2:
        raise ValueError(f"{what}: object_xy must have shape [..., N, 2], got {tuple(object_xy.shape)}")
    if goal.shape[-1] != 2:
        raise ValueError(f"{what}: goal must end in 2 (x, y), got {tuple(goal.shape)}")
    return object_xy - goal


def _check_form(form: str, what: str) -> None:
    if form not in _FORMS:
        raise ValueError(f"{what}: unknown form {form!r}; valid forms are {_FORMS}")


def push_reward(
    object_xy: torch.Tensor,
    goal: torch.Tensor,
    *,
    form: str = "paper",
    threshold: float = PUSH_REWARD_THRESHOLD,
) -> torch.Tensor:
    """Push reward of each state ``[...]`` from positions ``[..., N, 2]`` and goals.

    Examples:
        >>> push_reward(torch.tensor([[0.0, 0.0], [1.0, 0.0]]), torch.zeros(2, 2))
        tensor(-1.2300)
    """
    _check_form(form, "push_reward")
    diff = _diff(object_xy, goal, "push_reward")
    if form == "paper":
        return -torch.linalg.vector_norm(diff, dim=-1).clamp_min(threshold).sum(-1)
    return -torch.linalg.vector_norm(diff.abs().clamp_min(threshold).flatten(-2), dim=-1)


def push_solved(
    object_xy: torch.Tensor,
    goal: torch.Tensor,
    *,
    form: str = "paper",
    threshold: float | None = None,
) -> torch.Tensor:
    """Per-object success flags ``[..., N]`` (L2 for ``"paper"``, box for ``"original"``).

    ``threshold=None`` takes 0.35, or 0.40 for the box with more than five objects.
    """
    _check_form(form, "push_solved")
    diff = _diff(object_xy, goal, "push_solved")
    if threshold is None:
        many = form == "original" and diff.shape[-2] > 5
        threshold = PUSH_SUCCESS_THRESHOLD_MANY if many else PUSH_SUCCESS_THRESHOLD
    if form == "paper":
        return torch.linalg.vector_norm(diff, dim=-1) < threshold
    return (diff.abs() < threshold).all(-1)


def push_success(
    object_xy: torch.Tensor,
    goal: torch.Tensor,
    *,
    form: str = "paper",
    threshold: float | None = None,
) -> torch.Tensor:
    """Fraction of objects at the target ``[...]`` (see :func:`push_solved`).

    Examples:
        >>> push_success(torch.tensor([[0.0, 0.0], [1.0, 0.0]]), torch.zeros(2, 2))
        tensor(0.5000)
    """
    solved = push_solved(object_xy, goal, form=form, threshold=threshold)
    dtype = object_xy.dtype if object_xy.is_floating_point() else torch.float32
    return solved.to(dtype).mean(-1)


@register_task
class Push(Task):
    """PLAYGROUND Push (Table S4: H 40, σ_init 0.8; 500 steps, 700 above five objects).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> push = get_task("playground", "push")
        >>> push.episode_length(4), push.episode_length(6)
        (500, 700)
    """

    name = "push"
    env = "playground"
    num_objects = 4
    episode_steps = 500
    goal_dim = 2
    reward_forms = _FORMS
    scoring = "final"
    eval_seed = 2775251499
    success_forms = _FORMS
    planner = {"planning_horizon": 40, "init_std": 0.8}

    def episode_length(self, num_objects: int) -> int:
        """500 steps, or 700 with more than five objects (the original push6)."""
        return 700 if num_objects > 5 else self.episode_steps

    def object_types(self, num_objects: int) -> list[str]:
        """Six objects: the original push6 mix (1 cube, 1 light cube, 2 cylinders, 2 pyramids)."""
        if num_objects == 6:
            return ["cube", "cube_light", "cylinder", "cylinder", "pyramid", "pyramid"]
        return super().object_types(num_objects)

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        target = rng.uniform(-PUSH_GOAL_RANGE, PUSH_GOAL_RANGE, size=2)
        return np.broadcast_to(target, (env.num_objects, 2)).copy()

    def reward(self, agent, objects, goal, *, form: str = "paper", **context: Any) -> torch.Tensor:
        return push_reward(objects[..., :2], goal[..., :2], form=form)

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return push_success(objects[..., :2], goal[..., :2], form=form)
