"""Object-centric MuJoCo environments (TorchRL ``EnvBase``) and the model-based env."""

from __future__ import annotations

from ceeus_torchrl.envs.construction import ConstructionEnv
from ceeus_torchrl.envs.model_based import (
    REWARD_PER_MEMBER,
    ObjectCentricModelEnv,
)
from ceeus_torchrl.envs.playground import PlaygroundEnv

__all__: list[str] = [
    "REWARD_PER_MEMBER",
    "ConstructionEnv",
    "ObjectCentricModelEnv",
    "PlaygroundEnv",
]
