"""CONSTRUCTION free play: no goal, the planner maximises ensemble disagreement.

Table S1: 300 iterations of 20 episodes of 100 steps with four blocks. The
paper gives σ_init 0.5 ("as in the general settings"); the original config
uses 0.8 (docs/deviations.md D4).
"""

from __future__ import annotations

from typing import Any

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
        from ceeus_torchrl.metrics import uniform_random_episodes

        env = ConstructionEnv(task="free_play", seed=seed, **env_kwargs)
        data = uniform_random_episodes(env, episodes, seed)
        env.close()
        return data
