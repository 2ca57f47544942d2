"""PLAYGROUND free play: no goal, the planner maximises ensemble disagreement.

Table S1: 250 iterations of 10 episodes of 200 steps, four objects (one of
each type). Table S3: σ_init 0.8, no kept or shifted elites (the original's
ξ = 0.1 is unused, docs/deviations.md D23).
"""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase

from ceeus_torchrl.tasks.base import FreePlayTask, register_task


@register_task
class PlaygroundFreePlay(FreePlayTask):
    """PLAYGROUND free play (the intrinsic phase).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> get_task("playground", "free_play").planner_config().keep_elites
        False
    """

    name = "free_play"
    env = "playground"
    num_objects = 4
    episode_steps = 200
    episodes_per_iteration = 10
    iterations = 250
    planner = {"init_std": 0.8, "keep_elites": False, "shift_elites": False}
    planner_original = {"fraction_elites_reused": 0.1}

    def interaction_metrics(
        self, env: Any, transitions: TensorDictBase, *, wall_check: str = "original"
    ) -> dict[str, float]:
        """Objects moved and time at the walls (``wall_check``: docs/deviations.md D18)."""
        from ceeus_torchrl.metrics import playground_interaction_metrics

        return playground_interaction_metrics(transitions, wall_check=wall_check)

    def heldout_episodes(self, episodes: int, seed: int, **env_kwargs: Any) -> TensorDictBase:
        """A fixed model-test set: the original's directed random policy that pushes objects."""
        from ceeus_torchrl.metrics import directed_random_episodes

        return directed_random_episodes(episodes, seed, **env_kwargs)
