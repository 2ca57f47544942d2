"""ROBODESK's scripted explorer: the arm pulls the drawer, slides the door, presses buttons, pushes bodies.

Each plan is one skill, drawn with the explorer's chances:

- ``open_drawer``: over the wrist detour to above the drawer handle's bar, down
  behind it, and pull towards the robot for a random number of steps;
- ``open_slide``: to the left of the sliding door's handle and push it to the
  right for a random number of steps;
- ``press_button``: above a random button (red, green, blue) and down onto it;
- ``push_body``: from above to one side of the ball or a block, down to its
  height and through it in a random horizontal direction.

The hand (the end-effector site) moves by ``a[:3] * 0.02`` m a step; the
orientation action is 0 and the fingers stay closed, as in the tasks' own
scripted checks.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ceeus_torchrl.envs.robodesk import POSITION_SCALE
from ceeus_torchrl.explorers.base import Waypoint, WaypointExplorer
from ceeus_torchrl.tasks import desk

__all__ = ["DESK_SKILLS", "DeskExplorer"]

DRAWER_BAR = np.array([0.0, -0.36, 0.01])
"""The drawer handle's bar (the capsule at ``0 -.36 .01`` in RoboDesk's desk.xml)
relative to the drawer body."""
WRIST_DETOUR = np.array([0.25, 0.5, 0.9])
"""Going here first turns the wrist over, so that the hand can reach close to the base."""
CLOSED = -1.0
DESK_SKILLS: tuple[str, ...] = ("open_drawer", "open_slide", "press_button", "push_body")


def _drawer_bar(objects: np.ndarray) -> np.ndarray:
    return objects[desk.DRAWER, desk.POS] + DRAWER_BAR


def _slide_handle(objects: np.ndarray) -> np.ndarray:
    return objects[desk.SLIDE, desk.POS] + np.array(desk.SLIDE_HANDLE_OFFSET)


def open_drawer(pull_steps: int) -> list[Waypoint]:
    """Hook behind the drawer handle's bar and pull for ``pull_steps`` steps."""
    return [
        Waypoint(lambda o: WRIST_DETOUR, CLOSED, 0.04, 40),
        Waypoint(lambda o: _drawer_bar(o) + [0.03, 0.045, 0.09], CLOSED, 0.02, 40),
        Waypoint(lambda o: _drawer_bar(o) + [0.03, 0.045, 0.0], CLOSED, 0.015, 30),
        Waypoint(lambda o: _drawer_bar(o) + [0.03, -0.1, 0.0], CLOSED, 0.0, pull_steps),
        Waypoint(lambda o: _drawer_bar(o) + [0.03, -0.05, 0.12], CLOSED, 0.03, 20),
    ]


def open_slide(push_steps: int) -> list[Waypoint]:
    """From the left of the sliding door's handle, push it right for ``push_steps`` steps."""
    return [
        Waypoint(lambda o: _slide_handle(o) + [-0.07, -0.08, 0.0], CLOSED, 0.03, 60),
        Waypoint(lambda o: _slide_handle(o) + [-0.05, 0.0, 0.0], CLOSED, 0.015, 40),
        Waypoint(lambda o: _slide_handle(o) + [0.1, 0.0, 0.0], CLOSED, 0.0, push_steps),
        Waypoint(lambda o: _slide_handle(o) + [0.0, -0.12, 0.0], CLOSED, 0.03, 20),
    ]


def press_button(button: int, press_steps: int = 15) -> list[Waypoint]:
    """Above the button (an entity index), then down onto it for ``press_steps`` steps."""
    return [
        Waypoint(lambda o: o[button, desk.POS] + [0.0, 0.0, 0.1], CLOSED, 0.02, 60),
        Waypoint(lambda o: o[button, desk.POS] + [0.0, 0.0, -0.05], CLOSED, 0.0, press_steps),
        Waypoint(lambda o: o[button, desk.POS] + [0.0, 0.0, 0.12], CLOSED, 0.03, 15),
    ]


def push_body(body: int, direction: np.ndarray, push_steps: int) -> list[Waypoint]:
    """From above one side of a free body (ball, blocks), down and through it along ``direction``."""
    d = np.append(np.asarray(direction, dtype=float)[:2], 0.0)
    return [
        Waypoint(lambda o: o[body, desk.POS] - 0.1 * d + [0.0, 0.0, 0.15], CLOSED, 0.03, 50),
        Waypoint(lambda o: o[body, desk.POS] - 0.1 * d + [0.0, 0.0, 0.03], CLOSED, 0.02, 25),
        Waypoint(lambda o: o[body, desk.POS] + 0.1 * d + [0.0, 0.0, 0.03], CLOSED, 0.0,
                 push_steps),
        Waypoint(lambda o: o[body, desk.POS] + [0.0, 0.0, 0.2], CLOSED, 0.03, 20),
    ]


class DeskExplorer(WaypointExplorer):
    """Opens the drawer and the door, presses buttons, pushes the ball and blocks (actions ``[8]``).

    Args:
        skills: each skill's chance (keys of :data:`DESK_SKILLS`); default: equal.
        noise_std, seed: see :class:`~ceeus_torchrl.explorers.ScriptedExplorer`.

    Examples:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> from ceeus_torchrl.envs import RoboDeskEnv
        >>> env = TransformedEnv(RoboDeskEnv(seed=0), InitTracker())
        >>> env.rollout(3, DeskExplorer())["action"].shape
        torch.Size([3, 8])
    """

    hand = desk.EE_POS
    step_scale = POSITION_SCALE

    def __init__(self, *, skills: Mapping[str, float] | None = None,
                 noise_std: float = 0.1, seed: int = 0) -> None:
        super().__init__(action_dim=desk.ACTION_DIM, noise_std=noise_std, seed=seed)
        skills = dict.fromkeys(DESK_SKILLS, 1.0) if skills is None else dict(skills)
        unknown = sorted(set(skills) - set(DESK_SKILLS))
        if unknown or not skills or min(skills.values()) < 0 or sum(skills.values()) <= 0:
            raise ValueError(f"DeskExplorer: skills must give chances >= 0 to some of "
                             f"{', '.join(DESK_SKILLS)}; got {skills}")
        self.skills = tuple(skills)
        self.chances = np.array([skills[s] for s in self.skills]) / sum(skills.values())

    def action(self, move: np.ndarray, fingers: float) -> np.ndarray:
        return np.concatenate([move, np.zeros(4), [fingers]])  # no change of orientation

    def plan(self, state, rng, objects) -> list[Waypoint]:
        skill = self.skills[int(rng.choice(len(self.skills), p=self.chances))]
        if skill == "open_drawer":
            return open_drawer(int(rng.integers(10, 40)))
        if skill == "open_slide":
            return open_slide(int(rng.integers(10, 60)))
        if skill == "press_button":
            return press_button(int(rng.choice(list(desk.BUTTONS.values()))))
        angle = rng.uniform(0.0, 2.0 * np.pi)
        return push_body(int(rng.choice(desk.BLOCKS)), np.array([np.cos(angle), np.sin(angle)]),
                         int(rng.integers(8, 25)))
