"""CONSTRUCTION free play: no goal, the planner maximises ensemble disagreement.

Table S1: 300 iterations of 20 episodes of 100 steps with four blocks. The
paper gives σ_init 0.5 ("as in the general settings"); the original config
uses 0.8 (docs/deviations.md D4).
"""

from __future__ import annotations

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
