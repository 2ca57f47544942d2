"""ROBODESK free play: no goal, the planner maximises ensemble disagreement.

CEE-US's RoboDesk runs: 300 iterations of 10 episodes of 200 steps, all eight
entities. The planner samples 64 candidates with 5 elites (the original's
RoboDesk controller); the rest is the CONSTRUCTION free-play controller,
σ_init 0.8 in the original profile (docs/deviations.md D48).
"""

from __future__ import annotations

from ceeus_torchrl.tasks.base import FreePlayTask, register_task


@register_task
class RoboDeskFreePlay(FreePlayTask):
    """ROBODESK free play (the intrinsic phase).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> config = get_task("robodesk", "free_play").planner_config()
        >>> config.num_samples, config.num_elites, config.init_std
        (64, 5, 0.8)
    """

    name = "free_play"
    env = "robodesk"
    num_objects = 8
    episode_steps = 200
    episodes_per_iteration = 10
    iterations = 300
    planner = {"num_samples": 64, "num_elites": 5}
    planner_original = {"init_std": 0.8}
