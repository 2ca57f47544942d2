"""Free-play collection on TorchRL's collectors: batched envs, the planning policy,
scaled-out workers (``MultiSyncCollector``, ``RayCollector``) and weight sync.

One collection loop runs on any of three collectors (:func:`make_collector`:
``single``, ``multisync``, ``ray``). :class:`PlanningPolicy` wraps the iCEM
planner and records what each call planned with; :class:`CollectionStats`
sums an iteration's collection metrics; :class:`WorkerSpec` is what a
worker builds its own env and planner from.
"""

from __future__ import annotations

from ceeus_torchrl.collection.envs import (
    base_envs,
    env_seeds,
    flat_transitions,
    make_collection_env,
    stream_seed,
)
from ceeus_torchrl.collection.policy import (
    PLANNING_KEY,
    CollectionStats,
    PlanningPolicy,
    StepHook,
    planning_metrics,
    reward_scales,
    weights_fingerprint,
)
from ceeus_torchrl.collection.workers import (
    DISTRIBUTED_INSTALL,
    WEIGHT_WAIT_S,
    PatientWeightSync,
    WorkerSpec,
    make_collector,
    push_weights,
    ray_init_config,
    require_ray,
    shutdown_collector,
    worker_env,
    worker_explorer,
    worker_policy,
    worker_specs,
)

__all__ = [
    "DISTRIBUTED_INSTALL",
    "PLANNING_KEY",
    "WEIGHT_WAIT_S",
    "CollectionStats",
    "PatientWeightSync",
    "PlanningPolicy",
    "StepHook",
    "WorkerSpec",
    "base_envs",
    "env_seeds",
    "flat_transitions",
    "make_collection_env",
    "make_collector",
    "planning_metrics",
    "push_weights",
    "ray_init_config",
    "require_ray",
    "reward_scales",
    "shutdown_collector",
    "stream_seed",
    "weights_fingerprint",
    "worker_env",
    "worker_explorer",
    "worker_policy",
    "worker_specs",
]
