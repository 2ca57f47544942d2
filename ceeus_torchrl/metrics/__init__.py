"""Free-play interaction metrics and zero-shot episode scores."""

from __future__ import annotations

from ceeus_torchrl.metrics.interaction import (
    construction_interaction_metrics,
    playground_interaction_metrics,
)
from ceeus_torchrl.metrics.success import TASK_SCORING, episode_score

__all__ = [
    "TASK_SCORING",
    "construction_interaction_metrics",
    "episode_score",
    "playground_interaction_metrics",
]
