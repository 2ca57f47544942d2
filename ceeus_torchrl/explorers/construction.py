"""CONSTRUCTION's scripted explorer: the gripper grasps, lifts, carries, drops and knocks blocks.

Each plan picks a block and one of three skills:

- *carry*: above the block with open fingers, down, close, lift to a random
  height, carry to a random point over the blocks' area, then either open in
  the air (a drop) or lower to the table first (a placement) and open;
- *knock*: to one side of the block at its height, fingers closed, then sweep
  through it (pushes a block, topples a tower);
- *touch*: down onto a random point of the block's top face and up again.

The action moves the mocap by ``a[:3] * 0.05`` m and ``a[3]`` opens (+1) or
closes (-1) the fingers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ceeus_torchrl.envs.construction import ACTION_SCALE
from ceeus_torchrl.explorers.base import Waypoint, WaypointExplorer

__all__ = ["ConstructionHandler"]

HALF_BLOCK = 0.025
"""Half the edge of a block (m)."""
AREA = 0.2
"""Half-width of the square around the gripper's start where blocks are carried to (m);
the blocks start within 0.15 of it."""
OPEN, CLOSED = 1.0, -1.0


class ConstructionHandler(WaypointExplorer):
    """Grasps, carries, drops, places, knocks and touches blocks (actions ``[4]``).

    Args:
        skill_probs: chances of the ``carry``, ``knock`` and ``touch`` skills.
        noise_std, seed: see :class:`~ceeus_torchrl.explorers.ScriptedExplorer`.

    Examples:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> from ceeus_torchrl.envs import ConstructionEnv
        >>> env = TransformedEnv(ConstructionEnv(num_blocks=2, seed=0), InitTracker())
        >>> env.rollout(3, ConstructionHandler())["action"].shape
        torch.Size([3, 4])
    """

    step_scale = ACTION_SCALE

    def __init__(self, *, skill_probs: tuple[float, float, float] = (0.6, 0.25, 0.15),
                 noise_std: float = 0.1, seed: int = 0) -> None:
        super().__init__(action_dim=4, noise_std=noise_std, seed=seed)
        probs = np.asarray(skill_probs, dtype=float)
        if probs.shape != (3,) or (probs < 0).any() or probs.sum() <= 0:
            raise ValueError(f"ConstructionHandler: skill_probs must be 3 chances >= 0, "
                             f"got {skill_probs}")
        self.skill_probs = probs / probs.sum()

    def new_episode(self, rng, agent, objects) -> dict[str, Any]:
        # The blocks' area is centred on the gripper's start; the table's block height
        # is the lowest block's height at the start.
        return {**super().new_episode(rng, agent, objects), "centre": agent[:3].copy(),
                "table_z": float(objects[:, 2].min())}

    def limit(self, state, target) -> np.ndarray:
        # Never below the table (the fingertips reach about 2 cm under the grip site).
        return np.maximum(target, [-np.inf, -np.inf, state["table_z"] - HALF_BLOCK + 0.01])

    def plan(self, state, rng, objects) -> list[Waypoint]:
        i = int(rng.integers(len(objects)))

        def block(o: np.ndarray) -> np.ndarray:  # the block's current position
            return o[i, :3]

        centre, table_z = state["centre"], state["table_z"]
        skill = rng.choice(("carry", "knock", "touch"), p=self.skill_probs)
        if skill == "carry":
            height = table_z + rng.uniform(0.05, 0.3)
            dest = np.append(centre[:2] + rng.uniform(-AREA, AREA, 2), height)
            plan = [
                Waypoint(lambda o: block(o) + [0, 0, 0.08], OPEN, 0.015, 40),
                Waypoint(lambda o: block(o) + [0, 0, -0.005], OPEN, 0.008, 20),
                Waypoint(None, CLOSED, 0.0, 6),  # hold still and close
                Waypoint(lambda o: np.append(block(o)[:2], height), CLOSED, 0.02, 30),
                Waypoint(lambda o: dest, CLOSED, 0.02, 40),
            ]
            if rng.uniform() < 0.5:  # place it: down to the table first
                plan.append(Waypoint(lambda o: np.append(dest[:2], table_z + 0.005), CLOSED,
                                     0.01, 30))
            return plan + [Waypoint(None, OPEN, 0.0, 6),
                           Waypoint(lambda o: dest + [0, 0, 0.06], OPEN, 0.02, 15)]
        if skill == "knock":
            angle = rng.uniform(0.0, 2.0 * np.pi)
            d = np.array([np.cos(angle), np.sin(angle), 0.0])
            z = rng.uniform(0.0, 0.05)  # at the block's height, or a little above (a tower's top)
            return [
                Waypoint(lambda o: block(o) - 0.08 * d + [0, 0, 0.1], CLOSED, 0.02, 40),
                Waypoint(lambda o: block(o) - 0.08 * d + [0, 0, z], CLOSED, 0.015, 25),
                Waypoint(lambda o: block(o) + 0.1 * d + [0, 0, z], CLOSED, 0.0,
                         int(rng.integers(8, 20))),
                Waypoint(lambda o: block(o) + [0, 0, 0.12], CLOSED, 0.02, 20),
            ]
        offset = np.append(rng.uniform(-HALF_BLOCK, HALF_BLOCK, 2), 0.0)
        fingers = float(rng.choice((OPEN, CLOSED)))
        return [
            Waypoint(lambda o: block(o) + offset + [0, 0, 0.08], fingers, 0.015, 40),
            Waypoint(lambda o: block(o) + offset + [0, 0, 0.02], fingers, 0.0, 12),
            Waypoint(lambda o: block(o) + offset + [0, 0, 0.1], fingers, 0.02, 20),
        ]
