"""PLAYGROUND-Pushing reward and success as pure, broadcasting torch functions.

Every function takes object positions ``object_xy`` of shape ``[..., N, 2]``
and goals ``goal`` broadcastable to it (``[..., N, 2]``; the push task tiles
one shared target over the N objects) and reduces over the last two dims, so
the same code scores a real state ``[N, 2]``, a batch ``[B, N, 2]`` or an
imagined ensemble rollout ``[B, E, N, 2]``. The object positions are the first
two entries of the object observation, ``obs[..., :2]``.

Two forms exist for each quantity (``method.md`` §14, D12 / D13):

* ``"paper"`` (default): Eq. S2 of the supplementary,
  ``R = sum_i -max(||s_i - g||_2, 0.23)``, and success as the fraction of
  objects with ``||s_i - g||_2 < 0.35``.
* ``"original"``: the original code's cost ``||max(|s - g|, 0.23)||_2``, with
  the maximum taken per coordinate and one L2 norm over the concatenated
  ``2N`` vector (the reward is its negative), and a square success box
  ``|dx| < t and |dy| < t`` with ``t = 0.35``, or ``0.40`` with more than five
  objects. The published success rates used the box.

Examples:
    >>> import torch
    >>> from ceeus_torchrl.rewards import push_reward, push_success
    >>> xy = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    >>> goal = torch.zeros(2, 2)
    >>> push_reward(xy, goal)
    tensor(-1.2300)
    >>> push_success(xy, goal)
    tensor(0.5000)
"""

from __future__ import annotations

from typing import Literal

import torch

PUSH_REWARD_THRESHOLD = 0.23
"""Dead-zone radius ``delta`` of the push reward (paper Eq. S2)."""

PUSH_SUCCESS_THRESHOLD = 0.35
"""Evaluation threshold ``delta_eval`` of the push success."""

PUSH_SUCCESS_THRESHOLD_MANY = 0.40
"""Box half-width of the original success check with more than five objects."""

PushForm = Literal["paper", "original"]
PUSH_FORMS: tuple[str, ...] = ("paper", "original")


def _check_form(form: str, what: str) -> None:
    if form not in PUSH_FORMS:
        raise ValueError(f"{what}: unknown form {form!r}; valid forms are {PUSH_FORMS}")


def _check_xy(object_xy: torch.Tensor, goal: torch.Tensor, what: str) -> torch.Tensor:
    if object_xy.dim() < 2 or object_xy.shape[-1] != 2:
        raise ValueError(
            f"{what}: object_xy must have shape [..., N, 2], got {tuple(object_xy.shape)}"
        )
    if goal.shape[-1] != 2:
        raise ValueError(f"{what}: goal must end in 2 (x, y), got {tuple(goal.shape)}")
    return object_xy - goal


def push_reward(
    object_xy: torch.Tensor,
    goal: torch.Tensor,
    *,
    form: PushForm = "paper",
    threshold: float = PUSH_REWARD_THRESHOLD,
) -> torch.Tensor:
    """Push reward of each state, reduced over the objects.

    Args:
        object_xy: object positions ``[..., N, 2]``.
        goal: goal positions, broadcastable to ``object_xy``.
        form: ``"paper"`` for Eq. S2, ``sum_i -max(||s_i - g||, threshold)``;
            ``"original"`` for ``-||max(|s - g|, threshold)||_2`` over the
            concatenated ``2N`` coordinates.
        threshold: the dead-zone ``delta`` (0.23).

    Returns:
        The reward, shape ``[...]`` (the broadcast leading dims).
    """
    _check_form(form, "push_reward")
    diff = _check_xy(object_xy, goal, "push_reward")
    if form == "paper":
        dist = torch.linalg.vector_norm(diff, dim=-1)
        return -dist.clamp_min(threshold).sum(-1)
    dead = diff.abs().clamp_min(threshold)
    return -torch.linalg.vector_norm(dead.flatten(-2), dim=-1)


def push_solved(
    object_xy: torch.Tensor,
    goal: torch.Tensor,
    *,
    form: PushForm = "paper",
    threshold: float | None = None,
) -> torch.Tensor:
    """Per-object push success flags.

    Args:
        object_xy: object positions ``[..., N, 2]``.
        goal: goal positions, broadcastable to ``object_xy``.
        form: ``"paper"`` for the L2 check ``||s_i - g|| < threshold``;
            ``"original"`` for the box ``|dx|, |dy| < threshold``.
        threshold: ``None`` takes 0.35, or 0.40 for the original form with
            more than five objects.

    Returns:
        A bool tensor ``[..., N]``.
    """
    _check_form(form, "push_solved")
    diff = _check_xy(object_xy, goal, "push_solved")
    num_objects = diff.shape[-2]
    if threshold is None:
        threshold = PUSH_SUCCESS_THRESHOLD
        if form == "original" and num_objects > 5:
            threshold = PUSH_SUCCESS_THRESHOLD_MANY
    if form == "paper":
        return torch.linalg.vector_norm(diff, dim=-1) < threshold
    return (diff.abs() < threshold).all(-1)


def push_success(
    object_xy: torch.Tensor,
    goal: torch.Tensor,
    *,
    form: PushForm = "paper",
    threshold: float | None = None,
) -> torch.Tensor:
    """Fraction of objects at the goal (see :func:`push_solved`).

    Args:
        object_xy: object positions ``[..., N, 2]``.
        goal: goal positions, broadcastable to ``object_xy``.
        form: ``"paper"`` (L2 distance) or ``"original"`` (square box).
        threshold: ``None`` for the form's default (0.35; 0.40 for the box
            with more than five objects).

    Returns:
        The solved fraction in ``[0, 1]``, shape ``[...]``, in the dtype of
        ``object_xy`` (float32 for integer inputs).
    """
    solved = push_solved(object_xy, goal, form=form, threshold=threshold)
    dtype = object_xy.dtype if object_xy.is_floating_point() else torch.float32
    return solved.to(dtype).mean(-1)


__all__ = [
    "PUSH_FORMS",
    "PUSH_REWARD_THRESHOLD",
    "PUSH_SUCCESS_THRESHOLD",
    "PUSH_SUCCESS_THRESHOLD_MANY",
    "push_reward",
    "push_solved",
    "push_success",
]
