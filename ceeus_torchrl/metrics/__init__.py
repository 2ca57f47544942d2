"""Interaction metrics, zero-shot episode scores, model evaluation data and errors."""

from __future__ import annotations

from ceeus_torchrl.metrics.eval_data import (
    DirectedRandomPolicy,
    directed_random_episodes,
    uniform_random_episodes,
)
from ceeus_torchrl.metrics.free_play import heldout_episodes, interaction_metrics
from ceeus_torchrl.metrics.interaction import (
    construction_interaction_metrics,
    playground_interaction_metrics,
    robodesk_interaction_metrics,
)
from ceeus_torchrl.metrics.prediction_error import (
    HELDOUT_ERROR_KEYS,
    PARTS,
    MultistepError,
    error_table,
    heldout_state_error,
    multistep_prediction_error,
)
from ceeus_torchrl.metrics.success import episode_score, score_is_final

__all__ = [
    "HELDOUT_ERROR_KEYS",
    "PARTS",
    "DirectedRandomPolicy",
    "MultistepError",
    "construction_interaction_metrics",
    "directed_random_episodes",
    "episode_score",
    "error_table",
    "heldout_episodes",
    "heldout_state_error",
    "interaction_metrics",
    "multistep_prediction_error",
    "playground_interaction_metrics",
    "robodesk_interaction_metrics",
    "score_is_final",
    "uniform_random_episodes",
]
