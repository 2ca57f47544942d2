"""PLAYGROUND's scripted explorer: the agent pushes random objects in random directions.

It picks an object and a direction, goes round the object to the point behind
it (seen along the direction), pushes it for a random number of steps at a
random strength, and picks again; now and then it wanders to a random point
instead. The action is a force (``gear 100`` against ``damping 50``: about
2 m/s at full action), steered by a proportional-derivative law.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ceeus_torchrl.explorers.base import ScriptedExplorer

__all__ = ["PlaygroundPusher"]

REACH = 1.6
"""Where targets and pushes aim: inside the walls (inner faces at +-1.9) with room."""
BEHIND = 0.35
"""Agent centre behind the object centre when a push starts: the agent's radius
(0.1), the largest object's (the pyramid's corner, 0.21) and a margin."""


def _steer(agent: np.ndarray, point: np.ndarray, gain: float = 3.0) -> np.ndarray:
    """A PD force towards ``point`` (the velocity term damps the approach)."""
    return np.clip(gain * (point - agent[:2]) - 0.3 * agent[2:4], -1.0, 1.0)


class PlaygroundPusher(ScriptedExplorer):
    """Pushes objects around the arena (actions ``[2]``: the agent's force).

    Args:
        wander_prob: chance that the next segment wanders to a random point
            rather than pushing an object.
        noise_std, seed: see :class:`ScriptedExplorer`.

    Examples:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> from ceeus_torchrl.envs import PlaygroundEnv
        >>> env = TransformedEnv(PlaygroundEnv(seed=0), InitTracker())
        >>> env.rollout(5, PlaygroundPusher())["action"].shape
        torch.Size([5, 2])
    """

    def __init__(self, *, wander_prob: float = 0.1, noise_std: float = 0.1,
                 seed: int = 0) -> None:
        super().__init__(action_dim=2, noise_std=noise_std, seed=seed)
        self.wander_prob = float(wander_prob)

    def new_episode(self, rng, agent, objects) -> dict[str, Any]:
        return {"phase": "choose", "steps": 0}

    def _choose(self, state: dict[str, Any], rng: np.random.Generator,
                objects: np.ndarray) -> None:
        state["steps"] = 0
        if rng.uniform() < self.wander_prob:
            state.update(phase="wander", point=rng.uniform(-REACH, REACH, 2))
            return
        index = int(rng.integers(len(objects)))
        for _ in range(10):  # prefer directions that keep the object off the walls
            angle = rng.uniform(0.0, 2.0 * np.pi)
            direction = np.array([np.cos(angle), np.sin(angle)])
            if np.all(np.abs(objects[index, :2] + 0.5 * direction) < REACH):
                break
        state.update(phase="approach", index=index, direction=direction,
                     push_steps=int(rng.integers(10, 40)), strength=rng.uniform(0.4, 1.0))

    def act(self, state, rng, agent, objects) -> np.ndarray:
        if state["phase"] == "choose":
            self._choose(state, rng, objects)
        state["steps"] += 1
        if state["phase"] == "wander":
            if state["steps"] > 30 or np.linalg.norm(state["point"] - agent[:2]) < 0.1:
                state["phase"] = "choose"
            return _steer(agent, state["point"])
        obj, d = objects[state["index"], :2], state["direction"]
        if state["phase"] == "approach":
            behind = obj - BEHIND * d
            rel = agent[:2] - obj
            side = np.array([-d[1], d[0]])
            lateral = float(rel @ side)
            if rel @ d > -0.1 and abs(lateral) < BEHIND:  # in front of it: go round
                waypoint = obj + np.copysign(BEHIND + 0.1, lateral or 1.0) * side - 0.1 * d
            else:
                waypoint = behind
            if np.linalg.norm(agent[:2] - behind) < 0.08:
                state.update(phase="push", steps=0)
            elif state["steps"] > 80:  # could not get there: choose again
                state["phase"] = "choose"
            return _steer(agent, waypoint)
        # Push: towards a point beyond the object's centre, so the push stays on its line.
        aim = obj + 0.3 * d - agent[:2]
        if state["steps"] >= state["push_steps"] or np.linalg.norm(agent[:2] - obj) > 0.6:
            state["phase"] = "choose"
        return state["strength"] * aim / max(np.linalg.norm(aim), 1e-6)
