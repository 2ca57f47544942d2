"""Episode scores of the zero-shot tasks, from the per-step solved fraction.

The envs report ``("next", "success")``, the fraction of objects solved at each
step. How a whole episode is scored is the task's ``scoring``
(:mod:`ceeus_torchrl.tasks`; the original's evaluation rules, docs/method.md,
"Zero-shot evaluation protocol"):

- ``"final"``: the solved fraction at the last step (push, throw, flip);
- ``"sustained"``: the largest fraction held on more than ``stable_steps``
  consecutive steps (pick & place);
- ``"max"``: the episode maximum (stacking, whose env success is already 1.0
  only once the towers have stood for more than ``stable_steps`` steps).
"""

from __future__ import annotations

import torch

from ceeus_torchrl.tasks.base import EpisodeScoring


def _sustained(success: torch.Tensor, window: int) -> torch.Tensor:
    """Largest value reached on ``window`` consecutive steps, per episode ``[..., T]``."""
    if success.shape[-1] < window:
        return torch.zeros(success.shape[:-1], dtype=success.dtype, device=success.device)
    return success.unfold(-1, window, 1).amin(-1).amax(-1)


def episode_score(
    success: torch.Tensor, scoring: EpisodeScoring, *, stable_steps: int = 5
) -> torch.Tensor:
    """Score episodes from their per-step solved fraction.

    Args:
        success: solved fraction per step, ``[..., T]`` or ``[..., T, 1]``.
        scoring: ``"final"``, ``"sustained"`` or ``"max"`` (see module doc).
        stable_steps: a value counts as sustained when it holds on more than
            this many consecutive steps (the original's ``stable_T`` = 5).

    Returns:
        The score per episode, ``[...]``.

    Examples:
        >>> import torch
        >>> s = torch.tensor([0.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 1.0, 0.5])
        >>> episode_score(s, "final").item(), episode_score(s, "sustained").item()
        (0.5, 0.5)
        >>> episode_score(s, "max").item()
        1.0
    """
    if success.dim() >= 2 and success.shape[-1] == 1:
        success = success.squeeze(-1)
    if success.shape[-1] == 0:
        raise ValueError("episode_score: the episode has no steps")
    window = stable_steps + 1
    if scoring == "final":
        return success[..., -1]
    if scoring == "sustained":
        return _sustained(success, window)
    if scoring == "max":
        return success.amax(-1)
    raise ValueError(f"unknown scoring {scoring!r}; expected one of 'final', 'sustained', 'max'")


def score_is_final(
    success: torch.Tensor, scoring: EpisodeScoring, *, stable_steps: int = 5
) -> bool:
    """Whether no later step can change the score of an episode's steps so far.

    A ``"max"`` or ``"sustained"`` score never falls as an episode goes on, so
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
    return bool(episode_score(success, scoring, stable_steps=stable_steps) >= 1.0)


__all__ = ["EpisodeScoring", "episode_score", "score_is_final"]
