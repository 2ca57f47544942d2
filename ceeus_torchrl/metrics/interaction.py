"""Interaction metrics of free play: how often the agent moves, lifts and flips objects.

Each metric is the fraction of transitions that satisfy a condition, computed
over a batch of transitions (the original computes them over the latest
free-play iteration). The thresholds are those of the original code.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from tensordict import TensorDictBase

from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_OBS

PLAYGROUND_MOVE_THRESHOLD = 1e-3
CONSTRUCTION_MOVE_THRESHOLD = 3e-3
CONSTRUCTION_AIR_THRESHOLD = 0.02
CONSTRUCTION_FLIP_ANGLE = math.radians(45.0)
CONSTRUCTION_FLIP_ANGVEL = 1e-2
ROBODESK_MOVE_THRESHOLD = 1e-3
PLAYGROUND_WALL_POSITION = 1.8
PLAYGROUND_WALL_TOLERANCE = 0.05


def _flat(td: TensorDictBase, key) -> torch.Tensor:
    """Transitions flattened to one leading dim; the trailing feature dims kept."""
    value = td.get(key)
    feature_dims = value.dim() - td.batch_dims
    return value.reshape(-1, *value.shape[value.dim() - feature_dims :])


def _fraction(mask: torch.Tensor) -> float:
    return mask.float().mean().item() if mask.numel() else 0.0


def playground_interaction_metrics(
    transitions: TensorDictBase,
    *,
    wall_check: Literal["position", "original"] = "original",
) -> dict[str, float]:
    """Interaction metrics of PLAYGROUND free play.

    An object is *moved* when any of its x, y or angle changes by more than
    1e-3 in one step. ``rel_wall_time`` is the fraction of steps with the agent
    within 0.05 of the line ``|x| = 1.8`` (or ``|y| = 1.8``).

    Args:
        transitions: TorchRL transitions (any batch shape) with
            ``("objects", "observation")``, ``("next", "objects", "observation")``
            and ``("agent", "observation")``.
        wall_check: ``"position"`` tests the agent position only; ``"original"``
            reproduces the original code, which also tests the velocity dims.

    Returns:
        ``rel_one_object_time``, ``rel_two_objects_time``,
        ``rel_more_than_two_objects_time`` and ``rel_wall_time``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> obj = torch.zeros(3, 4, 6)
        >>> nxt = obj.clone(); nxt[0, 0, 0] = 0.1
        >>> td = TensorDict({("objects", "observation"): obj,
        ...                  ("next", "objects", "observation"): nxt,
        ...                  ("agent", "observation"): torch.zeros(3, 4)}, [3])
        >>> playground_interaction_metrics(td)["rel_one_object_time"]
        0.3333333432674408
    """
    if wall_check not in ("position", "original"):
        raise ValueError(f"wall_check must be 'position' or 'original', got {wall_check!r}")
    objects = _flat(transitions, OBJECTS_OBS)
    next_objects = _flat(transitions, ("next", *OBJECTS_OBS))
    delta = (next_objects[..., :3] - objects[..., :3]).abs()
    moved = (delta > PLAYGROUND_MOVE_THRESHOLD).any(-1).sum(-1)
    agent = _flat(transitions, AGENT_OBS)
    tested = agent if wall_check == "original" else agent[..., :2]
    near_wall = ((tested.abs() - PLAYGROUND_WALL_POSITION).abs() < PLAYGROUND_WALL_TOLERANCE).any(-1)
    return {
        "rel_one_object_time": _fraction(moved == 1),
        "rel_two_objects_time": _fraction(moved == 2),
        "rel_more_than_two_objects_time": _fraction(moved >= 3),
        "rel_wall_time": _fraction(near_wall),
    }


def construction_interaction_metrics(
    transitions: TensorDictBase, *, height_offset: float = 0.4245
) -> dict[str, float]:
    """Interaction metrics of CONSTRUCTION free play.

    A block is *moved* when a position coordinate changes by more than 3 mm in
    one step, *in the air* when its next centre is more than 2 cm above the
    resting height, and *flipped* when an Euler angle jumps by more than 45
    degrees while the matching angular velocity x dt of the state before the
    step exceeds 1e-2 (the original's test, docs/deviations.md D52; the second
    condition rejects angle-wrap jumps).

    Args:
        transitions: TorchRL transitions with ``("objects", "observation")`` and
            ``("next", "objects", "observation")`` (block layout: position 3,
            Euler 3, linear velocity x dt 3, angular velocity x dt 3).
        height_offset: resting height of a block centre on the table.

    Returns:
        ``rel_one_object_time``, ``rel_two_or_more_objects_time``,
        ``rel_air_time`` and ``rel_obj_flip_time``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> obj = torch.zeros(2, 4, 12); obj[..., 2] = 0.4245
        >>> nxt = obj.clone(); nxt[1, 0, 2] = 0.5
        >>> td = TensorDict({("objects", "observation"): obj,
        ...                  ("next", "objects", "observation"): nxt}, [2])
        >>> construction_interaction_metrics(td)["rel_air_time"]
        0.5
    """
    objects = _flat(transitions, OBJECTS_OBS)
    next_objects = _flat(transitions, ("next", *OBJECTS_OBS))
    delta = next_objects - objects
    moved = (delta[..., :3].abs() > CONSTRUCTION_MOVE_THRESHOLD).any(-1).sum(-1)
    in_air = ((next_objects[..., 2] - height_offset) > CONSTRUCTION_AIR_THRESHOLD).any(-1)
    flipped = (
        (delta[..., 3:6].abs() > CONSTRUCTION_FLIP_ANGLE)
        & (objects[..., 9:12].abs() > CONSTRUCTION_FLIP_ANGVEL)
    ).any(-1).any(-1)
    return {
        "rel_one_object_time": _fraction(moved == 1),
        "rel_two_or_more_objects_time": _fraction(moved >= 2),
        "rel_air_time": _fraction(in_air),
        "rel_obj_flip_time": _fraction(flipped),
    }


def robodesk_interaction_metrics(transitions: TensorDictBase) -> dict[str, float]:
    """Interaction metrics of ROBODESK free play: which kinds of entity the arm moves.

    For each entity type (drawer, slide, button, ball, upright block, flat
    block) the share of steps in which one of its entities moved: its position
    changed by more than 1 mm in the step; a button counts while it is pressed
    down past RoboDesk's light threshold (its travel is only 5 mm). Plus the
    share of steps in which any entity moved.

    Args:
        transitions: TorchRL transitions with ``("objects", "observation")`` and
            ``("next", "objects", "observation")`` in the layout of
            :mod:`ceeus_torchrl.tasks.desk`.

    Returns:
        ``rel_<type>_time`` for each type, and ``rel_any_entity_time``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ceeus_torchrl.tasks import desk
        >>> obj = torch.zeros(4, 8, 13); obj[..., 2] = desk.BUTTON_REST_Z
        >>> nxt = obj.clone(); nxt[0, desk.DRAWER, 1] -= 0.01
        >>> nxt[1, desk.GREEN_BUTTON, 2] -= 0.005
        >>> m = robodesk_interaction_metrics(TensorDict(
        ...     {("objects", "observation"): obj, ("next", "objects", "observation"): nxt}, [4]))
        >>> m["rel_drawer_time"], m["rel_button_time"], m["rel_any_entity_time"]
        (0.25, 0.25, 0.5)
    """
    from ceeus_torchrl.tasks import desk

    objects = _flat(transitions, OBJECTS_OBS)
    next_objects = _flat(transitions, ("next", *OBJECTS_OBS))
    moved = ((next_objects - objects)[..., desk.POS].abs() > ROBODESK_MOVE_THRESHOLD).any(-1)
    buttons = list(desk.BUTTONS.values())
    pressed = (next_objects[..., buttons, 2] - desk.BUTTON_REST_Z) < desk.BUTTON_PRESSED
    moved[..., buttons] = pressed
    out = {}
    for kind in desk.ENTITY_TYPES:
        rows = [i for i, name in enumerate(desk.ENTITIES) if desk.ENTITY_TYPE_OF[name] == kind]
        out[f"rel_{kind}_time"] = _fraction(moved[..., rows].any(-1))
    out["rel_any_entity_time"] = _fraction(moved.any(-1))
    return out


__all__ = [
    "construction_interaction_metrics",
    "playground_interaction_metrics",
    "robodesk_interaction_metrics",
]
