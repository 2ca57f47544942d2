"""PLAYGROUND free play: no goal, the planner maximises ensemble disagreement.

Table S1: 250 iterations of 10 episodes of 200 steps, four objects (one of
each type). Table S3: σ_init 0.8, no kept or shifted elites (the original's
ξ = 0.1 is unused, docs/deviations.md D23).
"""

from __future__ import annotations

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
