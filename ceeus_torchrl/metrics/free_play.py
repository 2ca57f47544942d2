"""What a free play measures in each env: its interaction metrics, and the fixed held-out
episodes its world model is tested on (the env's free-play task holds only the loop sizes)."""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase

from ceeus_torchrl.metrics.eval_data import (
    directed_random_episodes,
    uniform_random_episodes,
)
from ceeus_torchrl.metrics.interaction import (
    construction_interaction_metrics,
    playground_interaction_metrics,
    robodesk_interaction_metrics,
)


def interaction_metrics(env_name: str, env: Any, transitions: TensorDictBase, *,
                        wall_check: str = "original") -> dict[str, float]:
    """How the agent interacted with the objects in ``transitions`` (fractions of steps).

    PLAYGROUND: objects moved and time at the walls (``wall_check``,
    docs/deviations.md D18); CONSTRUCTION: blocks moved, lifted and flipped
    (``env`` gives the table height); ROBODESK: the share of steps each kind of
    entity moved. ``wall_check`` is PLAYGROUND's.
    """
    if env_name == "playground":
        return playground_interaction_metrics(transitions, wall_check=wall_check)
    if env_name == "construction":
        return construction_interaction_metrics(transitions, height_offset=env.height_offset)
    if env_name == "robodesk":
        return robodesk_interaction_metrics(transitions)
    raise ValueError(f"interaction_metrics: unknown env {env_name!r}")


def heldout_episodes(env_name: str, episodes: int, seed: int, **env_kwargs: Any) -> TensorDictBase:
    """A fixed set of episodes (batch ``[episodes, T]``) to test a world model on.

    PLAYGROUND: the original's directed random policy that pushes objects;
    CONSTRUCTION and ROBODESK: uniform random actions (the original ships no
    such set, docs/deviations.md D31, D48). ``env_kwargs`` go to the env.
    """
    from ceeus_torchrl.envs import ConstructionEnv, RoboDeskEnv

    if env_name == "playground":
        return directed_random_episodes(episodes, seed, **env_kwargs)
    classes = {"construction": ConstructionEnv, "robodesk": RoboDeskEnv}
    if env_name not in classes:
        raise ValueError(f"heldout_episodes: unknown env {env_name!r}")
    env = classes[env_name](task="free_play", seed=seed, **env_kwargs)
    data = uniform_random_episodes(env, episodes, seed)
    env.close()
    return data
