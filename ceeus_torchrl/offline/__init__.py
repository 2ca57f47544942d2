"""Offline RL on free-play data (paper §C.5): goal-conditioned CQL with hindsight relabelling."""

from __future__ import annotations

from ceeus_torchrl.offline.cql import CQLSettings, CQLTrainer, make_cql_loss
from ceeus_torchrl.offline.data import (
           GoalObservation,
           goal_transitions,
           make_goal_buffer,
)

__all__ = ["CQLSettings", "CQLTrainer", "GoalObservation", "evaluate_policy", "goal_transitions",
           "make_cql_loss", "make_goal_buffer"]
