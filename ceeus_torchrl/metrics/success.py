"""Episode scores of the zero-shot tasks, from the per-step solved fraction.

The envs report ``("next", "success")``, the fraction of objects solved at each
step. How a whole episode is scored is the task's ``scoring``
(:mod:`ceeus_torchrl.tasks`) under a ``counting`` rule (docs/method.md,
"Zero-shot evaluation protocol"; docs/deviations.md D14, D15):

- ``"final"``: the solved fraction at the last step (push, throw, flip);
- ``"sustained"`` (pick & place): the largest solved fraction that holds often
  enough: with ``counting="total"`` (the original's evaluation, the default) the
  largest exact value that occurs on more than ``stable_steps`` steps in all;
  with ``"consecutive"`` the largest value held on more than ``stable_steps``
  consecutive steps;
- ``"tower"`` (stacking): 1 when the full tower stood long enough, else 0: with
  ``"total"``, more than ``stable_steps`` steps at which the tower was complete
  at this step and the one before; with ``"consecutive"``, more than
  ``stable_steps`` consecutive complete steps;
- ``"max"``: the episode maximum (ROBODESK).
"""

from __future__ import annotations

import torch

from ceeus_torchrl.tasks.base import EpisodeScoring

COUNTINGS = ("total", "consecutive")
"""How often a success must occur to count: in all (the original's) or in a row."""


def _consecutive(success: torch.Tensor, window: int) -> torch.Tensor:
    """Largest value reached on ``window`` consecutive steps, per episode ``[..., T]``."""
    if success.shape[-1] < window:
        return torch.zeros(success.shape[:-1], dtype=success.dtype, device=success.device)
    return success.unfold(-1, window, 1).amin(-1).amax(-1)


def _frequent(success: torch.Tensor, more_than: int) -> torch.Tensor:
    """Largest exact value that occurs on more than ``more_than`` steps in all (0 if none)."""
    occurrences = (success.unsqueeze(-1) == success.unsqueeze(-2)).sum(-1)  # [..., T]
    return torch.where(occurrences > more_than, success, torch.zeros_like(success)).amax(-1)


def episode_score(
    success: torch.Tensor, scoring: EpisodeScoring, *, stable_steps: int = 5,
    counting: str = "total",
) -> torch.Tensor:
    """Score episodes from their per-step solved fraction.

    Args:
        success: solved fraction per step, ``[..., T]`` or ``[..., T, 1]``.
        scoring: ``"final"``, ``"sustained"``, ``"tower"`` or ``"max"`` (module doc).
        stable_steps: a success counts when it occurs on more than this many
            steps (the original's ``stable_T`` = 5).
        counting: ``"total"`` (steps in all, the original's evaluation) or
            ``"consecutive"`` (steps in a row).

    Returns:
        The score per episode, ``[...]``.

    Examples:
        >>> import torch
        >>> flicker = torch.tensor([0.5, 0.0] * 4 + [1.0, 0.5])  # 0.5 on 5 steps, never 2 in a row
        >>> episode_score(flicker, "sustained", stable_steps=4).item()
        0.5
        >>> episode_score(flicker, "sustained", stable_steps=4, counting="consecutive").item()
        0.0
        >>> episode_score(flicker, "final").item(), episode_score(flicker, "max").item()
        (0.5, 1.0)
    """
    if success.dim() >= 2 and success.shape[-1] == 1:
        success = success.squeeze(-1)
    if success.shape[-1] == 0:
        raise ValueError("episode_score: the episode has no steps")
    if counting not in COUNTINGS:
        raise ValueError(f"unknown counting {counting!r}; expected one of "
                         f"{', '.join(repr(c) for c in COUNTINGS)}")
    total = counting == "total"
    if scoring == "final":
        return success[..., -1]
    if scoring == "max":
        return success.amax(-1)
    if scoring == "sustained":
        return _frequent(success, stable_steps) if total else _consecutive(success, stable_steps + 1)
    if scoring == "tower":
        full = (success >= 1.0).to(success.dtype)
        if total:  # complete at a step and at the one before it, on more than stable_steps steps
            held = (full[..., 1:] * full[..., :-1]).sum(-1)
            return (held > stable_steps).to(success.dtype)
        return _consecutive(full, stable_steps + 1)
    raise ValueError(f"unknown scoring {scoring!r}; expected one of 'final', 'sustained', "
                     "'tower', 'max'")


def score_is_final(
    success: torch.Tensor, scoring: EpisodeScoring, *, stable_steps: int = 5,
    counting: str = "total",
) -> bool:
    """Whether no later step can change the score of an episode's steps so far.

    A ``"max"``, ``"sustained"`` or ``"tower"`` score never falls as an episode goes on
    (under either counting rule), so
    once it is 1.0 the rest of the episode cannot change it; a ``"final"``
    score is known only at the last step. An evaluation may stop such an
    episode early and report the same score.

    Examples:
        >>> import torch
        >>> score_is_final(torch.tensor([0.0, 1.0]), "max"), score_is_final(torch.ones(2), "final")
        (True, False)
    """
    if scoring == "final":
        return False
    return bool(episode_score(success, scoring, stable_steps=stable_steps,
                              counting=counting) >= 1.0)


__all__ = ["COUNTINGS", "EpisodeScoring", "episode_score", "score_is_final"]
