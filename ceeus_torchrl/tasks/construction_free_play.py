"""CONSTRUCTION free play: no goal, the planner maximises ensemble disagreement.

Table S1: 300 iterations of 20 episodes of 100 steps with four blocks. The
paper gives σ_init 0.5 ("as in the general settings"); the original config
uses 0.8 (docs/deviations.md D4).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from ceeus_torchrl.tasks.base import FreePlayTask, register_task


@register_task
class ConstructionFreePlay(FreePlayTask):
    """CONSTRUCTION free play (the intrinsic phase).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> get_task("construction", "free_play").planner_config("original").init_std
        0.8
    """

    name = "free_play"
    env = "construction"
    num_objects = 4
    episode_steps = 100
    episodes_per_iteration = 20
    iterations = 300
    planner_original = {"init_std": 0.8}

    def interaction_metrics(
        self, env: Any, transitions: TensorDictBase, *, wall_check: str = "original"
    ) -> dict[str, float]:
        """Blocks moved, lifted and flipped (``wall_check`` is PLAYGROUND's and unused here)."""
        from ceeus_torchrl.metrics import construction_interaction_metrics

        return construction_interaction_metrics(transitions, height_offset=env.height_offset)

    def heldout_episodes(self, episodes: int, seed: int, **env_kwargs: Any) -> TensorDictBase:
        """A fixed model-test set of uniform random actions (the original ships none, docs/deviations.md D31)."""
        from ceeus_torchrl.envs import ConstructionEnv

        env = ConstructionEnv(task="free_play", seed=seed, **env_kwargs)
        generator = torch.Generator().manual_seed(seed)
        low, high = env.action_spec.space.low, env.action_spec.space.high

        def policy(td: TensorDictBase) -> TensorDictBase:
            a = torch.rand(env.action_spec.shape, generator=generator)
            return td.set("action", low + (high - low) * a)

        data = torch.stack(
            [
                env.rollout(env.max_episode_steps, policy, break_when_any_done=False)
                for _ in range(episodes)
            ]
        )
        env.close()
        return data
