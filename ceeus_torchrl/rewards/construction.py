"""CONSTRUCTION task rewards and success functions as pure torch functions.

Every function reads the object-centric state tensors and broadcasts over any
leading dims, so the same code scores a real env step (``objects [N, 12]``), a
batch of real states (``[B, N, 12]``) and imagined states (``[B, E, N, 12]``):

- ``agent`` ``[..., 10]``: grip position 0:3, finger qpos 3:5, grip velocity
  5:8, finger velocity 8:10;
- ``objects`` ``[..., N, 12]``: block position 0:3, XYZ Euler angles 3:6,
  linear 6:9 and angular 9:12 velocity (times dt);
- ``goal`` ``[..., N, 3]``: goal position (Flip: goal Euler angles).

Leading dims broadcast as in torch (right-aligned), so a goal ``[N, 3]`` works
with objects ``[B, E, N, 12]``. Rewards return the leading shape (no trailing
1); success functions return a float tensor of the same shape.

Rewards follow the paper's Eqs. S3-S8 (supplementary C.3.1). Where the
original code's planning cost differs in more than its sign and an additive
constant, the original form is a named option (Throwing, ``form="original"``;
method.md D16). For Stacking, Pick & Place and Flipping the original costs
(configs ``controller_stack``: dense + shaped, ``controller_pp``: dense,
``controller_flip``: sparse + shaped) equal minus the paper rewards.

Examples:
    >>> import torch
    >>> objects = torch.zeros(4, 12); goal = torch.zeros(4, 3)
    >>> round(float(pick_and_place_reward(objects, goal)), 4)
    -0.1
    >>> float(pick_and_place_success(objects, goal))
    1.0
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "FLIP_EVAL_THRESHOLD",
    "FLIP_SHAPING",
    "FLIP_THRESHOLD",
    "PICK_AND_PLACE_EVAL_THRESHOLD",
    "PICK_AND_PLACE_THRESHOLD",
    "STACK_SHAPING",
    "STACK_THRESHOLD",
    "THROW_DENSE_SCALE",
    "THROW_THRESHOLD",
    "block_distances",
    "flip_reward",
    "flip_solved",
    "flip_success",
    "num_solved_blocks",
    "pick_and_place_reward",
    "pick_and_place_success",
    "stack_reward",
    "stack_success",
    "throw_reward",
    "throw_solved",
    "throw_success",
]

STACK_THRESHOLD = 0.02
"""Stacking: a block is in place when its distance to the goal is below this (m); δ = δ_eval."""
STACK_SHAPING = 0.01
"""Stacking: scale η of the gripper-to-next-block distance."""
PICK_AND_PLACE_THRESHOLD = 0.025
"""Pick & Place: distance buffer δ of the reward (m)."""
PICK_AND_PLACE_EVAL_THRESHOLD = 0.05
"""Pick & Place: success threshold δ_eval (m)."""
THROW_THRESHOLD = 0.1
"""Throwing: half-size of the 0.2 x 0.2 goal site (m); δ = δ_eval."""
THROW_DENSE_SCALE = 1e-3
"""Throwing: scale η of the dense exponential-kernel term."""
FLIP_THRESHOLD = math.radians(5.0)
"""Flipping: reward threshold on the first Euler angle (rad, 5 deg)."""
FLIP_EVAL_THRESHOLD = 0.087
"""Flipping: success threshold on the first Euler angle (rad, the original's 0.087)."""
FLIP_SHAPING = 1e-3
"""Flipping: scale η of the gripper-to-initial-position distance."""


def _check(objects: torch.Tensor, goal: torch.Tensor | None = None) -> None:
    if objects.dim() < 2 or objects.shape[-1] < 6:
        raise ValueError(
            f"objects must have shape [..., N, 12] (position, Euler, velocities), "
            f"got {tuple(objects.shape)}"
        )
    if goal is not None and (
        goal.dim() < 2 or goal.shape[-1] != 3 or goal.shape[-2] != objects.shape[-2]
    ):
        raise ValueError(
            f"goal must have shape [..., N, 3] with N = {objects.shape[-2]} as in objects, "
            f"got {tuple(goal.shape)}"
        )


def block_distances(objects: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Euclidean distance of each block position to its goal.

    Args:
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions.

    Returns:
        ``[..., N]`` distances d_i.
    """
    _check(objects, goal)
    return torch.linalg.vector_norm(objects[..., :3] - goal, dim=-1)


def num_solved_blocks(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = STACK_THRESHOLD
) -> torch.Tensor:
    """Number of blocks whose distance to their goal is below ``threshold``.

    This is the stacking reward's "next block to stack" when evaluated at the
    current real state (bottom-up order: goals are numbered from the table up).

    Args:
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions.
        threshold: distance threshold (m).

    Returns:
        ``[...]`` int64 counts.
    """
    return (block_distances(objects, goal) < threshold).sum(-1)


def stack_reward(
    agent: torch.Tensor,
    objects: torch.Tensor,
    goal: torch.Tensor,
    next_block: int | torch.Tensor,
    *,
    threshold: float = STACK_THRESHOLD,
    shaping: float = STACK_SHAPING,
    resting_position: tuple[float, float, float] | torch.Tensor = (0.0, 0.0, 0.0),
    mask_shaping: bool = True,
) -> torch.Tensor:
    """Stacking reward, Eq. S3 (single tower and multi-tower).

    ``R = sum_i (-1 + [d_i < threshold]) - shaping * ||grip - s_next||``, where
    ``s_next`` is the position of block ``next_block`` in the (predicted) state,
    or ``resting_position`` once ``next_block >= N`` (the paper's (0, 0, 0)).
    With ``mask_shaping`` (the original's rule, method.md D17) the shaping term
    is 0 at states where more than ``next_block`` blocks are solved.

    Args:
        agent: ``[..., 10]`` agent states.
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions.
        next_block: number of blocks solved at the current real state (see
            :func:`num_solved_blocks`); an int or a tensor that broadcasts
            against the leading dims of ``objects`` (right-aligned: for counts
            ``[B]`` and imagined states ``[B, E, N, 12]`` pass ``k[:, None]``).
        threshold: the block-in-place threshold δ (m).
        shaping: the scale η of the shaping term.
        resting_position: gripper target once all blocks are solved.
        mask_shaping: drop the shaping where more than ``next_block`` blocks are solved.

    Returns:
        ``[...]`` rewards.
    """
    _check(objects, goal)
    n = objects.shape[-2]
    pos = objects[..., :3]
    solved = (torch.linalg.vector_norm(pos - goal, dim=-1) < threshold).to(pos.dtype)
    sparse = (solved - 1.0).sum(-1)
    k = torch.as_tensor(next_block, device=pos.device)
    if k.dtype.is_floating_point:
        k = k.round().long()
    onehot = (torch.arange(n, device=pos.device) == k.unsqueeze(-1)).to(pos.dtype)
    done = (k >= n).to(pos.dtype).unsqueeze(-1)
    rest = torch.as_tensor(resting_position, dtype=pos.dtype, device=pos.device)
    target = (onehot.unsqueeze(-1) * pos).sum(-2) + done * rest
    dist = torch.linalg.vector_norm(agent[..., :3] - target, dim=-1)
    if mask_shaping:
        dist = dist * (solved.sum(-1) <= k).to(pos.dtype)
    return sparse - shaping * dist


def stack_success(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = STACK_THRESHOLD
) -> torch.Tensor:
    """Stacking success at one step: 1.0 only if every block is within ``threshold``.

    The stability window (the tower standing for more than 5 steps) is tracked
    over time by :class:`~ceeus_torchrl.envs.ConstructionEnv`.

    Args:
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions.
        threshold: δ_eval = δ = 0.02 m.

    Returns:
        ``[...]`` floats in {0, 1}.
    """
    return (block_distances(objects, goal) < threshold).all(-1).to(objects.dtype)


def pick_and_place_reward(
    objects: torch.Tensor,
    goal: torch.Tensor,
    *,
    threshold: float = PICK_AND_PLACE_THRESHOLD,
) -> torch.Tensor:
    """Pick & Place reward, Eq. S4: ``R = -sum_i max(d_i, threshold)``.

    Args:
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions.
        threshold: the buffer δ (m).

    Returns:
        ``[...]`` rewards.
    """
    return -block_distances(objects, goal).clamp_min(threshold).sum(-1)


def pick_and_place_success(
    objects: torch.Tensor,
    goal: torch.Tensor,
    threshold: float = PICK_AND_PLACE_EVAL_THRESHOLD,
) -> torch.Tensor:
    """Fraction of blocks within ``threshold`` (δ_eval = 0.05) of their goal.

    Args:
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions.
        threshold: δ_eval (m).

    Returns:
        ``[...]`` fractions in [0, 1].
    """
    return (block_distances(objects, goal) < threshold).to(objects.dtype).mean(-1)


def throw_solved(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = THROW_THRESHOLD
) -> torch.Tensor:
    """Whether each block centre lies inside its goal site: ``|dx|, |dy| <= threshold``.

    Args:
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions (z ignored).
        threshold: half-size of the goal site (m).

    Returns:
        ``[..., N]`` bools.
    """
    _check(objects, goal)
    return ((objects[..., :2] - goal[..., :2]).abs() <= threshold).all(-1)


def throw_success(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = THROW_THRESHOLD
) -> torch.Tensor:
    """Fraction of blocks inside their goal site (:func:`throw_solved`).

    Args:
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions.
        threshold: half-size of the goal site (m).

    Returns:
        ``[...]`` fractions in [0, 1].
    """
    return throw_solved(objects, goal, threshold).to(objects.dtype).mean(-1)


def throw_reward(
    objects: torch.Tensor,
    goal: torch.Tensor,
    *,
    threshold: float = THROW_THRESHOLD,
    dense_scale: float = THROW_DENSE_SCALE,
    form: str = "paper",
    height_threshold: float = 0.4245,
) -> torch.Tensor:
    """Throwing reward, Eqs. S5-S7.

    ``form="paper"``: on x-y only,
    ``R = sum_i (-1 + prod_d [|s_d - g_d| < threshold]) + dense_scale * sum_d (-1 + exp(-0.5 |s_d - g_d|))``.

    ``form="original"`` (minus the original planning cost, method.md D16): a
    block is unsolved if ``|dx| > threshold or |dy| > threshold or
    |dz| > height_threshold``, and the dense term is ``-mean over x, y, z of
    (1 - exp(-0.5 max(|Δ|, b)))`` with ``b = (threshold, threshold,
    height_threshold)``, flat inside the goal site.

    Args:
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal positions.
        threshold: half-size δ of the goal site (m).
        dense_scale: η.
        form: ``"paper"`` or ``"original"``.
        height_threshold: the original's z tolerance (the env's ``height_offset``).

    Returns:
        ``[...]`` rewards.
    """
    _check(objects, goal)
    if form == "paper":
        delta = (objects[..., :2] - goal[..., :2]).abs()
        sparse = (delta < threshold).all(-1).to(objects.dtype) - 1.0
        dense = (torch.exp(-0.5 * delta) - 1.0).sum(-1)
        return (sparse + dense_scale * dense).sum(-1)
    if form == "original":
        delta = (objects[..., :3] - goal).abs()
        buffer = torch.tensor(
            (threshold, threshold, height_threshold),
            dtype=delta.dtype,
            device=delta.device,
        )
        clipped = torch.maximum(delta, buffer)
        unsolved = (clipped > buffer).any(-1).to(objects.dtype)
        dense = (1.0 - torch.exp(-0.5 * clipped)).mean(-1)
        return -(unsolved + dense_scale * dense).sum(-1)
    raise ValueError(f"throw_reward: form must be 'paper' or 'original', got {form!r}")


def flip_solved(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = FLIP_EVAL_THRESHOLD
) -> torch.Tensor:
    """Whether each block's first Euler angle is within ``threshold`` of the goal's.

    Only the first (x) angle counts; the goal is +90 deg, so -90 deg fails.

    Args:
        objects: ``[..., N, 12]`` block states (Euler angles at 3:6).
        goal: ``[..., N, 3]`` goal Euler angles.
        threshold: tolerance (rad).

    Returns:
        ``[..., N]`` bools.
    """
    _check(objects, goal)
    return (objects[..., 3] - goal[..., 0]).abs() <= threshold


def flip_success(
    objects: torch.Tensor, goal: torch.Tensor, threshold: float = FLIP_EVAL_THRESHOLD
) -> torch.Tensor:
    """Fraction of blocks flipped (:func:`flip_solved`, 0.087 rad = 5 deg).

    Args:
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal Euler angles.
        threshold: tolerance (rad).

    Returns:
        ``[...]`` fractions in [0, 1].
    """
    return flip_solved(objects, goal, threshold).to(objects.dtype).mean(-1)


def flip_reward(
    agent: torch.Tensor,
    objects: torch.Tensor,
    goal: torch.Tensor,
    initial_gripper_pos: torch.Tensor | tuple[float, float, float],
    *,
    threshold: float = FLIP_THRESHOLD,
    shaping: float = FLIP_SHAPING,
) -> torch.Tensor:
    """Flipping reward, Eq. S8.

    ``R = sum_i (-1 + [|alpha_x,i - g_x,i| < threshold]) - shaping * ||grip - s_init||``.
    The original config (``controller_flip``: sparse, shaped) uses the same
    cost, with η = 0.001 (method.md D24 resolved).

    Args:
        agent: ``[..., 10]`` agent states.
        objects: ``[..., N, 12]`` block states.
        goal: ``[..., N, 3]`` goal Euler angles.
        initial_gripper_pos: ``[3]`` (or broadcastable) gripper position after reset.
        threshold: δ (rad, 5 deg).
        shaping: η.

    Returns:
        ``[...]`` rewards.
    """
    _check(objects, goal)
    solved = ((objects[..., 3] - goal[..., 0]).abs() < threshold).to(objects.dtype)
    init = torch.as_tensor(initial_gripper_pos, dtype=agent.dtype, device=agent.device)
    dist = torch.linalg.vector_norm(agent[..., :3] - init, dim=-1)
    return (solved - 1.0).sum(-1) - shaping * dist
