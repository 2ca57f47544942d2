"""Goal-reaching tasks with the sparse reward of Eq. S9 (the offline-RL tasks of §C.5).

One point of the state, the *achieved goal* (the agent's or the end
effector's position, or the first object's), is to reach one target, the
*desired goal*. Reward and success are both ``1[||achieved - desired|| < δ]``
(Eq. S9) with the task's threshold δ. The target is stored in every row of
the ``goal`` entry (``[N, goal_dim]``, shared as in Push), so the
object-centric envs, the world-model planner and the offline-RL recipe read
it like any other goal; only row 0 is used. Subclasses set ``threshold`` and
implement :meth:`GoalReachingTask.achieved_goal` and ``sample_goal``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch

from ceeus_torchrl.tasks.base import Task

__all__ = ["GoalReachingTask", "shared_goal", "sparse_goal_reward"]


def sparse_goal_reward(achieved: torch.Tensor, desired: torch.Tensor, threshold: float) -> torch.Tensor:
    """Eq. S9: ``1[||achieved - desired||_2 < threshold]`` as a float ``[...]``.

    Examples:
        >>> sparse_goal_reward(torch.tensor([[0.0, 0.0], [0.3, 0.0]]), torch.zeros(2), 0.2)
        tensor([1., 0.])
    """
    if achieved.shape[-1] != desired.shape[-1]:
        raise ValueError(
            f"sparse_goal_reward: achieved goal ends in {achieved.shape[-1]}, desired goal in "
            f"{desired.shape[-1]}")
    distance = torch.linalg.vector_norm(achieved - desired, dim=-1)
    return (distance < threshold).to(achieved.dtype if achieved.is_floating_point() else torch.float32)


def shared_goal(target: np.ndarray, num_objects: int) -> np.ndarray:
    """The target ``[goal_dim]`` in every object's row ``[N, goal_dim]``."""
    return np.broadcast_to(np.asarray(target, dtype=np.float64), (num_objects, len(target))).copy()


class GoalReachingTask(Task):
    """Base of the Eq. S9 tasks: one achieved goal, one target, threshold δ.

    Attributes:
        threshold: δ of Eq. S9 (env units: metres in CONSTRUCTION).
    """

    threshold: ClassVar[float]
    scoring = "final"

    def achieved_goal(self, agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        """The point that should reach the target, ``[..., goal_dim]``."""
        raise NotImplementedError

    def reward(self, agent, objects, goal, *, form: str = "paper", **context: Any) -> torch.Tensor:
        return sparse_goal_reward(self.achieved_goal(agent, objects), goal[..., 0, :], self.threshold)

    def success(self, agent, objects, goal, *, form: str = "paper") -> torch.Tensor:
        return sparse_goal_reward(self.achieved_goal(agent, objects), goal[..., 0, :], self.threshold)
