"""Building a real env by name: the registry's env and task, its object arguments, its sizes."""

from __future__ import annotations

from typing import Any

import torch
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from ceeus_torchrl.envs.construction import MAX_BLOCKS, ConstructionEnv
from ceeus_torchrl.envs.playground import MAX_OBJECTS, PlaygroundEnv
from ceeus_torchrl.envs.robodesk import RoboDeskEnv
from ceeus_torchrl.tasks import get_task
from ceeus_torchrl.tasks.desk import NUM_ENTITIES

ENV_CLASSES: dict[str, type] = {
    "playground": PlaygroundEnv, "construction": ConstructionEnv, "robodesk": RoboDeskEnv,
}
"""The real env class of each env name of the task registry."""


def make_env(env: str, task: str, *, device: torch.device | str, seed: int | None,
             max_episode_steps: int, **env_kwargs: Any) -> TransformedEnv:
    """The real env ``env`` for ``task``, with TorchRL's ``InitTracker`` for the planner.

    ``env_kwargs``: the env's own arguments (``objects=`` or ``num_blocks=``,
    ``reward_form=``, ...; ROBODESK has no object argument, :func:`object_kwargs`).
    """
    base = ENV_CLASSES[env](task=task, seed=seed, max_episode_steps=max_episode_steps,
                            device=device, **env_kwargs)
    return TransformedEnv(base, InitTracker())


def env_dims(env: EnvBase) -> dict[str, int]:
    """Agent, object, static and action sizes read off an env's specs (a world model's sizes)."""
    obs = env.observation_spec
    objects = obs["objects"]
    return {
        "agent_dim": obs["agent", "observation"].shape[-1],
        "object_dim": objects["observation"].shape[-1],
        "static_dim": objects["static"].shape[-1] if "static" in objects.keys() else 0,
        "action_dim": env.action_spec.shape[-1],
    }


def object_range(env: str) -> tuple[int, int]:
    """The fewest and most objects (PLAYGROUND), blocks (CONSTRUCTION) or entities
    (ROBODESK: always eight) an env holds.

    Examples:
        >>> object_range("construction"), object_range("robodesk")
        ((1, 8), (8, 8))
    """
    if env == "robodesk":
        return NUM_ENTITIES, NUM_ENTITIES
    return 1, MAX_OBJECTS if env == "playground" else MAX_BLOCKS


def object_kwargs(env: str, task: str, num_objects: int) -> dict[str, Any]:
    """The env constructor's object argument for ``num_objects`` objects of ``task``.

    Examples:
        >>> object_kwargs("construction", "stack", 3), object_kwargs("robodesk", "open_drawer", 8)
        ({'num_blocks': 3}, {})
    """
    if env == "playground":
        return {"objects": get_task(env, task).object_types(num_objects)}
    if env == "construction":
        return {"num_blocks": num_objects}
    return {}  # ROBODESK: one fixed scene
