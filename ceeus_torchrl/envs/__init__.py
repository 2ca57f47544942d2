"""Object-centric MuJoCo environments (TorchRL ``EnvBase``) and the model-based env."""

from __future__ import annotations

from ceeus_torchrl.envs.construction import ConstructionEnv
from ceeus_torchrl.envs.factory import (
    ENV_CLASSES,
    env_dims,
    make_env,
    object_kwargs,
    object_range,
)
from ceeus_torchrl.envs.ground_truth import GroundTruthModelEnv, SimulatorTransition
from ceeus_torchrl.envs.model_based import (
    REWARD_PER_MEMBER,
    ObjectCentricModelEnv,
)
from ceeus_torchrl.envs.playground import PlaygroundEnv
from ceeus_torchrl.envs.robodesk import RoboDeskEnv

__all__: list[str] = [
    "ENV_CLASSES",
    "REWARD_PER_MEMBER",
    "ConstructionEnv",
    "GroundTruthModelEnv",
    "ObjectCentricModelEnv",
    "PlaygroundEnv",
    "RoboDeskEnv",
    "SimulatorTransition",
    "env_dims",
    "make_env",
    "object_kwargs",
    "object_range",
]
