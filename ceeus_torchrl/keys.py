"""TensorDict keys shared by the real environments, the model env and all modules.

Real and imagined environments use the same keys, so a module written against
them can move between a MuJoCo env, the model-based env and other pipelines.
"""

from __future__ import annotations

AGENT_OBS = ("agent", "observation")
"""Robot / agent state, ``[*B, d_agent]`` (``[*B, E, d_agent]`` in imagination)."""

OBJECTS_OBS = ("objects", "observation")
"""Dynamic object state, ``[*B, N, d_obj]`` (``[*B, E, N, d_obj]`` in imagination)."""

OBJECTS_STATIC = ("objects", "static")
"""Time-invariant object features, ``[*B, N, d_static]``; absent when there are none."""

OBJECTS_GOAL = ("objects", "goal")
"""Per-object goal, ``[*B, N, d_goal]``; present when the task has one."""

ACTION = "action"
"""Action in ``[-1, 1]``, ``[*B, d_action]``."""

SUCCESS = "success"
"""Fraction of objects solved at this step, ``[*B, 1]`` float."""

SIM_STATE = "sim_state"
"""The simulator's full integration state (MuJoCo's ``mjSTATE_INTEGRATION``), ``[*B, S]``
float64; only in the observation of an env built with ``observe_sim_state=True``
(:class:`~ceeus_torchrl.envs.GroundTruthModelEnv` plans from it)."""

REWARD_PER_MEMBER = "reward_per_member"
"""Per-member rewards ``[*B, E, 1]``, written by the model env when the reward module keeps E."""

__all__ = ["ACTION", "REWARD_PER_MEMBER", "AGENT_OBS", "SIM_STATE", "OBJECTS_GOAL", "OBJECTS_OBS", "OBJECTS_STATIC", "SUCCESS"]
