"""ROBODESK's state layout and scene constants, shared by the env and its tasks.

The entity order, the one-hot entity types and the slices of the agent and
entity vectors are those of CEE-US's RoboDesk port (docs/method.md, "ROBODESK
scene"). The scene constants are positions of the fixed desk that the
tasks' success checks compare against; :class:`~ceeus_torchrl.envs.RoboDeskEnv`
checks them against the installed ``robodesk`` assets when it loads them.

Examples:
    >>> ENTITIES.index("green_button"), ENTITY_TYPE_OF["green_button"]
    (3, 'button')
    >>> import torch
    >>> objects = torch.zeros(NUM_ENTITIES, ENTITY_DIM)
    >>> objects[DRAWER, 1] = DRAWER_CLOSED_Y - 0.25  # the drawer 25 cm out
    >>> round(float(drawer_opening(objects)), 3)
    0.25
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ceeus_torchrl.tasks.base import Task

__all__ = [
    "ACTION_DIM",
    "DeskTask",
    "AGENT_DIM",
    "ARM_QPOS",
    "ARM_QVEL",
    "BALL",
    "BLOCKS",
    "BUTTONS",
    "BUTTON_PRESSED",
    "BUTTON_REST_Z",
    "DRAWER",
    "DRAWER_CLOSED_Y",
    "DRAWER_HANDLE_OFFSET",
    "EE_POS",
    "EE_VEL",
    "ENTITIES",
    "ENTITY_DIM",
    "ENTITY_TYPES",
    "ENTITY_TYPE_OF",
    "FINGER_QPOS",
    "FINGER_QVEL",
    "FLAT_BLOCK",
    "NUM_ENTITIES",
    "POS",
    "QUAT",
    "LIN_VEL",
    "ANG_VEL",
    "SLIDE",
    "SLIDE_CLOSED_X",
    "SLIDE_HANDLE_OFFSET",
    "STATIC_DIM",
    "UPRIGHT_BLOCK",
    "button_press",
    "drawer_handle",
    "drawer_opening",
    "moved",
    "original_shaping",
    "reach_reward",
    "slide_handle",
    "slide_opening",
]

ENTITIES: tuple[str, ...] = (
    "drawer", "slide", "red_button", "green_button", "blue_button",
    "ball", "upright_block", "flat_block",
)
"""The entity nodes in observation order; each is also the name of its body and joint
(the drawer's joint is ``drawer_joint``, the slide's ``slide_joint``)."""
ENTITY_TYPES: tuple[str, ...] = ("drawer", "slide", "button", "ball", "upright_block", "flat_block")
"""The one-hot static feature's categories (the three buttons share one)."""
ENTITY_TYPE_OF: dict[str, str] = {
    name: "button" if name.endswith("_button") else name for name in ENTITIES
}
NUM_ENTITIES = len(ENTITIES)
STATIC_DIM = len(ENTITY_TYPES)

DRAWER, SLIDE, RED_BUTTON, GREEN_BUTTON, BLUE_BUTTON, BALL, UPRIGHT_BLOCK, FLAT_BLOCK = range(8)
BUTTONS: dict[str, int] = {"red": RED_BUTTON, "green": GREEN_BUTTON, "blue": BLUE_BUTTON}
BLOCKS: tuple[int, ...] = (BALL, UPRIGHT_BLOCK, FLAT_BLOCK)
"""The free bodies (ball and the two blocks)."""

# Entity vector [13]: body position, quaternion (w, x, y, z), linear and angular
# velocity (world frame, m/s and rad/s); a button's joint position and velocity
# are added to its z entries, since its holder body never moves.
POS, QUAT, LIN_VEL, ANG_VEL = slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13)
ENTITY_DIM = 13

# Agent vector [24]: end-effector site position, the two finger joints, the seven
# arm joints, then the velocities in the same order.
EE_POS, FINGER_QPOS, ARM_QPOS = slice(0, 3), slice(3, 5), slice(5, 12)
EE_VEL, FINGER_QVEL, ARM_QVEL = slice(12, 15), slice(15, 17), slice(17, 24)
AGENT_DIM = 24
ACTION_DIM = 8
"""Mocap position delta (3), quaternion delta (4), gripper (1)."""

DRAWER_CLOSED_Y = 0.85
"""y of the drawer body with its joint at 0 (closed); opening moves it to -y."""
SLIDE_CLOSED_X = -0.3
"""x of the sliding cabinet's body with its joint at 0 (closed); opening moves it to +x."""
BUTTON_REST_Z = 0.76
"""z of every button holder: a button entity's z is this plus its joint position."""
BUTTON_PRESSED = -0.00453
"""A button counts as pressed below this joint position (RoboDesk's light check)."""


def drawer_opening(objects: torch.Tensor) -> torch.Tensor:
    """How far the drawer is pulled out (its joint position negated, m), ``objects.shape[:-2]``."""
    return DRAWER_CLOSED_Y - objects[..., DRAWER, 1]


def slide_opening(objects: torch.Tensor) -> torch.Tensor:
    """How far the sliding cabinet is opened (its joint position, m), ``objects.shape[:-2]``."""
    return objects[..., SLIDE, 0] - SLIDE_CLOSED_X


def button_press(objects: torch.Tensor, color: str) -> torch.Tensor:
    """A button's joint position (0 at rest, negative when pushed, m), ``objects.shape[:-2]``."""
    return objects[..., BUTTONS[color], 2] - BUTTON_REST_Z


DRAWER_HANDLE_OFFSET = (-0.000016, -0.320881, 0.009748)
"""Position of the drawer handle (the centre of its ``drawer_handle`` mesh, RoboDesk's
drawer target) relative to the drawer body (m); the handle's bar lies at y - 0.04."""
SLIDE_HANDLE_OFFSET = (0.0, -0.11, 0.0)
"""Position of the ``slide_handle`` site (the vertical bar) relative to the slide body (m)."""


def _offset(objects: torch.Tensor, index: int, offset: tuple[float, float, float]) -> torch.Tensor:
    # Python floats, not a tensor made per call: no host-to-device copy in the planner's step.
    pos = objects[..., index, POS]
    return torch.stack([pos[..., i] + offset[i] for i in range(3)], dim=-1)


def drawer_handle(objects: torch.Tensor) -> torch.Tensor:
    """World position of the drawer handle, ``objects.shape[:-2] + (3,)``."""
    return _offset(objects, DRAWER, DRAWER_HANDLE_OFFSET)


def slide_handle(objects: torch.Tensor) -> torch.Tensor:
    """World position of the sliding cabinet's handle, ``objects.shape[:-2] + (3,)``."""
    return _offset(objects, SLIDE, SLIDE_HANDLE_OFFSET)


def reach_reward(agent: torch.Tensor, point: torch.Tensor, max_dist: float = 1.0) -> torch.Tensor:
    """RoboDesk's reaching term ``clip(1 - ||ee - point|| / max_dist, 0, 1)``, shape ``point.shape[:-1]``.

    Examples:
        >>> agent = torch.zeros(AGENT_DIM)
        >>> float(reach_reward(agent, torch.tensor([0.0, 0.3, 0.4])))
        0.5
    """
    dist = torch.linalg.vector_norm(agent[..., EE_POS] - point, dim=-1)
    return (1.0 - dist / max_dist).clamp(0.0, 1.0)


def original_shaping(agent: torch.Tensor, point: torch.Tensor, weight: float) -> torch.Tensor:
    """The original code's distance shaping ``-weight * ||ee - point||``, shape ``point.shape[:-1]``.

    Every ROBODESK cost of the original (its ``cost_fn``) is a linear progress term
    minus this; the point is the entity's body position, not its handle.
    """
    return -weight * torch.linalg.vector_norm(agent[..., EE_POS] - point, dim=-1)


def moved(objects: torch.Tensor, goal: torch.Tensor, index: int) -> torch.Tensor:
    """How far (m, 3-D) entity ``index`` is from its position in ``goal`` (the reset positions)."""
    return torch.linalg.vector_norm(objects[..., index, POS] - goal[..., index, :3], dim=-1)


class DeskTask(Task):
    """Base of the ROBODESK tasks with a goal: what the four of Table S9 share.

    Eight entities; the goal is every entity's position at reset (the
    reference of the "stay put" terms), drawn from nothing; an episode is
    solved once success held at some step (RoboDesk's ``"success"`` reward:
    a button springs back); the original's zero-shot controller (its
    ``controller_tasks.yaml``: 64 samples, 5 elites, horizon 40, docs/deviations.md
    D49). Two reward forms: ``"original"`` (the published default), the original
    code's dense cost of the observation negated (a linear progress term with a
    weak pull of the end effector towards the entity's body); ``"paper"``,
    RoboDesk's own dense reward terms written on the state (clipped to [0, 1]).
    """

    env = "robodesk"
    num_objects = NUM_ENTITIES
    goal_dim = 3
    scoring = "max"
    reward_forms = ("paper", "original")
    planner = {"num_samples": 64, "num_elites": 5, "planning_horizon": 40}

    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray:
        """The entity positions at reset (``env.initial_positions``; draws nothing from ``rng``)."""
        return env.initial_positions.copy()
