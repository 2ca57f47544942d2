"""Uncertainty heatmaps: the ensemble's disagreement over hypothetical agent positions.

The figure of the paper's Fig. 3 (PLAYGROUND), Fig. S4 (its close-ups) and
Fig. S5 (CONSTRUCTION), supplementary §C.6. One recorded state (by default an
env's reset state) is kept fixed, objects included, and the agent (the
PLAYGROUND sphere, the CONSTRUCTION gripper) is put hypothetically at every
cell of a grid, ignoring collisions: inside objects and walls too, where the
paper notes that some uncertainty always remains. At every cell the world
model predicts the next state for a set of actions and the intrinsic reward
of free play, the ensemble disagreement of Eq. 6
(:class:`~ceeus_torchrl.rewards.EnsembleDisagreementReward` with its
defaults, the reward the planner maximises), is reduced over the actions.

* PLAYGROUND: bins of ``r / 10`` (``r`` the agent radius read off the env's
  MuJoCo model, 0.1, so 1 cm bins) over the whole floor (``+-2.0``: the arena
  and the inner half of its walls, whose inner faces are at ``+-1.9``); the 8
  unit actions ``(cos 2 pi k / 8, sin 2 pi k / 8)``.
* CONSTRUCTION: the gripper over an 80 cm x 80 cm square centred on its
  recorded position, at its recorded height; 100 random actions per cell,
  uniform on ``[-1, 1]^4`` from a seeded generator, the same 100 at every
  cell (so the map varies with position only). The paper's bin is 5 mm
  (a tenth of the 5 cm block), 160 x 160 cells; the default here is 2 cm
  (40 x 40 cells) to keep a CPU heatmap near a minute, see
  :data:`CONSTRUCTION_BIN`.

Choices the paper does not state: the agent is placed **at rest** (its
velocity entries zeroed, ``velocity="zero"``; ``"recorded"`` keeps the
recorded state's), and a cell's value is the **mean** over the actions
(``reduction="mean"``; ``"max"`` is the other option): the planner's
expected gain from being there, not the best single action's.

Cost: every (cell, action) pair is one model evaluation of all members,
computed in chunks of ``chunk_size`` pairs under ``torch.no_grad()`` (and the
GNN's folded inference weights). A PLAYGROUND heatmap at the paper's bins is
160,000 cells x 8 actions = 1.28 M evaluations: for the paper's GNN (5
members, width 64) 75-125 us per evaluation on one thread of this project's
(slow, shared) CPU, so 100-160 s (measured 160 s with other jobs on the
machine; 4 cm bins: 6.5 s). A CONSTRUCTION heatmap at the default 2 cm is
1,600 cells x 100 actions = 160,000 evaluations of the width-128 GNN: 33 s
(4 cm: 7 s; the paper's 5 mm: 16x the 2 cm time). ``compile=True`` compiles
the chunk's evaluation (every chunk the same size): about 1.8x faster after a
compile of 10-30 s, so the paper's PLAYGROUND grid takes about a minute.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from ceeus_torchrl.compile import compile_or_none
from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC
from ceeus_torchrl.rewards import EnsembleDisagreementReward

__all__ = [
    "CONSTRUCTION_ACTIONS",
    "CONSTRUCTION_BIN",
    "CONSTRUCTION_SIDE",
    "DEFAULT_CHUNK_SIZE",
    "HEATMAP_ENVS",
    "PLAYGROUND_ACTIONS",
    "PLAYGROUND_BIN_FRACTION",
    "Heatmap",
    "ObjectOutline",
    "disagreement_heatmap",
    "heatmap_actions",
    "make_heatmap_env",
    "recorded_state",
]

PLAYGROUND_ACTIONS = 8
"""Unit actions per cell in PLAYGROUND (equidistant on the unit circle, §C.6)."""
PLAYGROUND_BIN_FRACTION = 0.1
"""PLAYGROUND bin size as a fraction of the agent radius (``r / 10``, §C.6)."""
CONSTRUCTION_ACTIONS = 100
"""Random actions per cell in CONSTRUCTION (§C.6)."""
CONSTRUCTION_SIDE = 0.8
"""Side of the CONSTRUCTION grid square around the gripper, in metres (§C.6)."""
CONSTRUCTION_BIN = 0.02
"""Default CONSTRUCTION bin (m). The paper's is 0.005 (a tenth of the block):
16x the cells, about 16x the time (minutes to a quarter of an hour on one CPU
thread); pass ``bin_size=0.005`` for it."""
DEFAULT_CHUNK_SIZE = 2048
"""(cell, action) pairs per model call: 75-80 us per pair on one CPU thread
for the PLAYGROUND GNN from 512 to 2048, slower above (the edge tensors leave
the cache); memory stays a few MB."""

Velocity = Literal["zero", "recorded"]
Reduction = Literal["mean", "max"]

HEATMAP_ENVS: tuple[str, ...] = ("playground", "construction")
"""The envs with heatmaps: those with a grid of hypothetical agent positions."""
# Where each env's agent state holds its position and velocities (envs' docs).
_AGENT_VELOCITY = {"playground": slice(2, 4), "construction": slice(5, 10)}


@dataclass(frozen=True)
class ObjectOutline:
    """An object's footprint in the plane, for drawing it on a heatmap.

    Attributes:
        shape: ``"circle"`` or ``"square"``.
        x: centre x (m).
        y: centre y (m).
        size: radius (circle) or half side (square), in metres.
        angle: rotation about z (rad), for squares.
        label: the object's name (its type in PLAYGROUND).
    """

    shape: Literal["circle", "square"]
    x: float
    y: float
    size: float
    angle: float = 0.0
    label: str = ""


@dataclass
class Heatmap:
    """One uncertainty heatmap: the grid values and what to draw around them.

    Attributes:
        values: ``[ny, nx]`` disagreement per cell; row ``i`` is the cell
            centre ``y_centres[i]``, column ``j`` is ``x_centres[j]``.
        extent: ``(x_min, x_max, y_min, y_max)``, the outer cell edges
            (matplotlib's ``imshow`` extent), in metres.
        bin_size: cell side (m).
        num_actions: actions evaluated per cell.
        reduction: how the actions' rewards became a cell value (``"mean"``, ``"max"``).
        velocity: the placed agent's velocity (``"zero"`` or ``"recorded"``).
        env: ``"playground"`` or ``"construction"``.
        objects: the objects' outlines at the recorded state.
        agent_xy: the recorded agent (gripper) position.
        height: the gripper height of the grid (CONSTRUCTION), else ``None``.
        walls: the arena's inner wall faces (PLAYGROUND: ``+-1.9``), else ``None``.
        seconds: wall-clock time of the evaluation.
        meta: anything else (e.g. the checkpoint and its iteration).
    """

    values: np.ndarray
    extent: tuple[float, float, float, float]
    bin_size: float
    num_actions: int
    reduction: str
    velocity: str
    env: str
    objects: tuple[ObjectOutline, ...]
    agent_xy: tuple[float, float]
    height: float | None = None
    walls: float | None = None
    seconds: float = 0.0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def x_centres(self) -> np.ndarray:
        """Cell centres along x, ``[nx]``."""
        return self.extent[0] + (np.arange(self.values.shape[1]) + 0.5) * self.bin_size

    @property
    def y_centres(self) -> np.ndarray:
        """Cell centres along y, ``[ny]``."""
        return self.extent[2] + (np.arange(self.values.shape[0]) + 0.5) * self.bin_size

    def value_at(self, x: float, y: float) -> float:
        """The value of the cell holding ``(x, y)``."""
        j = int(np.clip((x - self.extent[0]) // self.bin_size, 0, self.values.shape[1] - 1))
        i = int(np.clip((y - self.extent[2]) // self.bin_size, 0, self.values.shape[0] - 1))
        return float(self.values[i, j])

    def summary(self) -> dict[str, Any]:
        """Min, max, mean and the grid's settings, as JSON-ready numbers."""
        return {
            "env": self.env, "min": float(self.values.min()), "max": float(self.values.max()),
            "mean": float(self.values.mean()), "shape": list(self.values.shape),
            "extent": [float(e) for e in self.extent], "bin_size": self.bin_size,
            "num_actions": self.num_actions, "reduction": self.reduction,
            "velocity": self.velocity, "seconds": round(self.seconds, 3),
            **{k: v for k, v in self.meta.items() if isinstance(v, (int, float, str, type(None)))},
        }


# ----------------------------------------------------------------- envs
def _base_env(env: Any) -> Any:
    """The MuJoCo env inside a ``TransformedEnv`` (or the env itself)."""
    return getattr(env, "base_env", env)


def _env_name(env: Any) -> str:
    from ceeus_torchrl.envs import ConstructionEnv, PlaygroundEnv

    base = _base_env(env)
    if isinstance(base, PlaygroundEnv):
        return "playground"
    if isinstance(base, ConstructionEnv):
        return "construction"
    raise TypeError(f"heatmaps need a PlaygroundEnv or ConstructionEnv (a grid of agent "
                    f"positions), got {type(base).__name__}")


def make_heatmap_env(env: str, *, seed: int = 0, **env_kwargs: Any) -> Any:
    """The free-play env ``env`` whose reset state a heatmap is drawn for.

    Args:
        env: ``"playground"`` or ``"construction"``.
        seed: the env's seed (same seed, same object layout).
        **env_kwargs: the env's own arguments (``objects=``, ``num_blocks=``, ...).

    Returns:
        A :class:`~ceeus_torchrl.envs.PlaygroundEnv` or
        :class:`~ceeus_torchrl.envs.ConstructionEnv` with task ``free_play``.

    Examples:
        >>> make_heatmap_env("playground", seed=0).object_types
        ('cube', 'cube_light', 'cylinder', 'pyramid')
    """
    from ceeus_torchrl.envs import ENV_CLASSES

    if env not in HEATMAP_ENVS:
        raise ValueError(f"heatmaps exist for {' and '.join(HEATMAP_ENVS)} only, not {env!r}")
    return ENV_CLASSES[env](task="free_play", seed=seed, **env_kwargs)


def recorded_state(env: Any) -> TensorDict:
    """The env's next reset state with the keys a heatmap reads (agent, objects, static).

    Each call resets the env again (a new layout); a fresh env of the same
    seed gives the same first state.

    Examples:
        >>> state = recorded_state(make_heatmap_env("playground", seed=0))
        >>> state["agent", "observation"].shape, state["objects", "observation"].shape
        (torch.Size([4]), torch.Size([4, 6]))
    """
    td = env.reset()
    keys = [k for k in (AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC) if k in td.keys(True)]
    return td.select(*keys).clone()


def _outlines(env: Any, name: str, objects: torch.Tensor) -> tuple[ObjectOutline, ...]:
    """The objects' footprints at the recorded state (shapes from the env's geometry)."""
    obj = objects.detach().cpu().double().numpy()
    if name == "playground":
        from ceeus_torchrl.envs.playground import OBJECT_TYPES

        out = []
        for i, kind in enumerate(_base_env(env).object_types):
            geom = OBJECT_TYPES[kind].geom
            # Footprints of the MJCF geoms: boxes 0.1 half side, the cylinder's
            # radius 0.125, the pyramid's 0.3 x 0.3 base centred on its origin.
            if "cylinder" in geom:
                shape, size = "circle", float(geom.split('size="')[1].split()[0])
            elif "box" in geom:
                shape, size = "square", float(geom.split('size="')[1].split()[0])
            else:
                shape, size = "square", 0.15
            out.append(ObjectOutline(shape, obj[i, 0], obj[i, 1], size, obj[i, 2], kind))
        return tuple(out)
    from ceeus_torchrl.envs.fetch_assets import BLOCK_HALF_SIZE

    # Blocks: 5 cm cubes; their yaw is the last Euler angle (exact when upright).
    return tuple(ObjectOutline("square", obj[i, 0], obj[i, 1], BLOCK_HALF_SIZE, obj[i, 5],
                               f"block{i}") for i in range(obj.shape[0]))


def _agent_radius(env: Any) -> float:
    """The PLAYGROUND sphere's radius, read off the env's MuJoCo model."""
    model = _base_env(env).model
    return float(model.geom_size[model.geom("agent").id][0])


# ---------------------------------------------------------------- actions
def heatmap_actions(env: str, num_actions: int, action_dim: int, *, seed: int = 0) -> torch.Tensor:
    """The actions evaluated at every cell, ``[num_actions, action_dim]``.

    PLAYGROUND: unit vectors equidistant on the unit circle, starting at
    angle 0. CONSTRUCTION: uniform on ``[-1, 1]^action_dim`` from a
    generator seeded with ``seed`` (the global RNG is not touched).

    Examples:
        >>> heatmap_actions("playground", 4, 2).round(decimals=3).abs()
        tensor([[1., 0.],
                [0., 1.],
                [1., 0.],
                [0., 1.]])
        >>> heatmap_actions("construction", 3, 4, seed=1).shape
        torch.Size([3, 4])
    """
    if num_actions < 1:
        raise ValueError(f"num_actions must be >= 1, got {num_actions}")
    if env == "playground":
        angle = torch.arange(num_actions, dtype=torch.float64) * (2 * math.pi / num_actions)
        return torch.stack([angle.cos(), angle.sin()], -1).float()
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(num_actions, action_dim, generator=generator) * 2 - 1


# ----------------------------------------------------------------- the grid
def _axis(centre: float, half: float, bin_size: float) -> tuple[int, float]:
    """Cells along one axis (covering ``centre +- half``) and the first edge."""
    cells = max(1, math.ceil(round(2 * half / bin_size, 9)))
    return cells, centre - cells * bin_size / 2


@torch.no_grad()
def disagreement_heatmap(
    model: nn.Module,
    state: TensorDictBase,
    *,
    env: Any,
    bin_size: float | None = None,
    num_actions: int | None = None,
    half_extent: float | None = None,
    center: tuple[float, float] | None = None,
    velocity: Velocity = "zero",
    reduction: Reduction = "mean",
    actions: torch.Tensor | None = None,
    reward: nn.Module | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    seed: int = 0,
    compile: bool = False,
) -> Heatmap:
    """The ensemble disagreement (Eq. 6) on a grid of hypothetical agent positions.

    Args:
        model: an :class:`~ceeus_torchrl.models.EnsembleWorldModel` (GNN or
            MLP) or its net; evaluated on its own device, its state untouched.
        state: the recorded state, unbatched: ``("agent", "observation")``
            ``[d_agent]``, ``("objects", "observation")`` ``[N, d_obj]`` and,
            for models with static features, ``("objects", "static")``.
        env: the env the state is of (a ``PlaygroundEnv`` or
            ``ConstructionEnv``, or a ``TransformedEnv`` of one): its kind, the
            agent radius and the objects' shapes are read off it.
        bin_size: cell side in metres. ``None``: PLAYGROUND ``r / 10``,
            CONSTRUCTION :data:`CONSTRUCTION_BIN`.
        num_actions: actions per cell. ``None``: 8 (PLAYGROUND), 100 (CONSTRUCTION).
        half_extent: half the grid's side (m). ``None``: PLAYGROUND the
            floor's half size 2.0 (walls' inner halves included),
            CONSTRUCTION 0.4 (the 80 cm square).
        center: the grid's centre ``(x, y)``. ``None``: PLAYGROUND the
            arena's centre, CONSTRUCTION the recorded gripper position.
        velocity: ``"zero"`` (default: the agent placed at rest) or
            ``"recorded"`` (the recorded state's velocities).
        reduction: ``"mean"`` (default) or ``"max"`` over the actions.
        actions: ``[K, d_action]`` actions to use instead of :func:`heatmap_actions`.
        reward: the disagreement module; ``None``: ``EnsembleDisagreementReward()``.
        chunk_size: (cell, action) pairs per model call (memory stays bounded).
        seed: seed of CONSTRUCTION's random actions.
        compile: ``torch.compile`` the model-and-reward call of a chunk
            (every chunk has the same shape, the last one padded): about 1.8x
            faster on a CPU after a compile of 10-30 s, worth it for the
            paper's grids (PLAYGROUND 400 x 400 cells x 8 actions); falls back
            to eager code where compiling fails.

    Returns:
        The :class:`Heatmap`.

    Examples:
        >>> from ceeus_torchrl.models import GNNEnsemble
        >>> env = make_heatmap_env("playground", seed=0)
        >>> model = GNNEnsemble.preset("playground", hidden=8, ensemble_size=3)
        >>> result = disagreement_heatmap(model, recorded_state(env), env=env, bin_size=0.5)
        >>> result.values.shape, result.extent, result.num_actions
        ((8, 8), (-2.0, 2.0, -2.0, 2.0), 8)
    """
    name = _env_name(env)
    if velocity not in ("zero", "recorded"):
        raise ValueError(f"velocity must be 'zero' or 'recorded', got {velocity!r}")
    if reduction not in ("mean", "max"):
        raise ValueError(f"reduction must be 'mean' or 'max', got {reduction!r}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if state.batch_dims:
        raise ValueError(f"state must be unbatched (one recorded state), got batch {tuple(state.batch_size)}")
    net = getattr(model, "module", model)
    param = next(net.parameters())
    device, dtype = param.device, param.dtype
    agent0 = state[AGENT_OBS].to(device, dtype)
    objects = state[OBJECTS_OBS].to(device, dtype)
    static = state.get(OBJECTS_STATIC, None) if net.static_dim else None
    if net.static_dim and static is None:
        raise ValueError("the model has static object features but the state has no ('objects', 'static')")

    construction = name == "construction"
    if bin_size is None:
        bin_size = CONSTRUCTION_BIN if construction else PLAYGROUND_BIN_FRACTION * _agent_radius(env)
    if not bin_size > 0:
        raise ValueError(f"bin_size must be > 0, got {bin_size}")
    if half_extent is None:
        from ceeus_torchrl.envs.playground import ARENA_SIZE

        half_extent = CONSTRUCTION_SIDE / 2 if construction else ARENA_SIZE
    if center is None:
        center = (float(agent0[0]), float(agent0[1])) if construction else (0.0, 0.0)
    if actions is None:
        k = num_actions or (CONSTRUCTION_ACTIONS if construction else PLAYGROUND_ACTIONS)
        actions = heatmap_actions(name, k, net.action_dim, seed=seed)
    actions = actions.to(device, dtype)
    k = actions.shape[0]
    reward = EnsembleDisagreementReward() if reward is None else reward

    nx, x0 = _axis(center[0], half_extent, bin_size)
    ny, y0 = _axis(center[1], half_extent, bin_size)
    xs = x0 + (torch.arange(nx, device=device, dtype=torch.float64) + 0.5) * bin_size
    ys = y0 + (torch.arange(ny, device=device, dtype=torch.float64) + 0.5) * bin_size
    # The agent of every cell, row-major over (y, x); height and fingers as recorded.
    cells = agent0.expand(ny * nx, -1).clone()
    cells[:, 0] = xs.repeat(ny).to(dtype)
    cells[:, 1] = ys.repeat_interleave(nx).to(dtype)
    if velocity == "zero":
        cells[:, _AGENT_VELOCITY[name]] = 0.0

    start = time.perf_counter()
    e = net.ensemble_size
    total = ny * nx * k
    # Every pair's reward first, the reduction at the end: the values do not
    # depend on where the chunks split the cells.
    rewards = torch.empty(total, device=device, dtype=dtype)

    def chunk_rewards(*inputs: torch.Tensor) -> torch.Tensor:
        next_agent, next_objects = net(*inputs)
        td = TensorDict({AGENT_OBS: next_agent, OBJECTS_OBS: next_objects}, [inputs[-1].shape[0]])
        return reward(td)["reward"].reshape(-1)

    step = compile_or_none(chunk_rewards, compile, device, owner="disagreement_heatmap")
    step = step or chunk_rewards
    # Compiled, every chunk has the same size (no recompiles): the last one is padded.
    size = min(chunk_size, total)
    prepared = net.prepared() if hasattr(net, "prepared") else contextlib.nullcontext()
    with prepared:
        for lo in range(0, total, chunk_size):
            b = min(chunk_size, total - lo)
            idx = torch.arange(lo, lo + (size if compile else b), device=device) % total
            n = idx.numel()
            agent = cells[idx // k].unsqueeze(1).expand(n, e, -1)
            objs = objects.expand(n, e, *objects.shape)
            inputs = [agent, objs]
            if static is not None:
                inputs.append(static.to(device, dtype).expand(n, *static.shape))
            inputs.append(actions[idx % k])
            rewards[lo:lo + b] = step(*inputs)[:b]
    per_pair = rewards.view(ny, nx, k)
    values = per_pair.mean(-1) if reduction == "mean" else per_pair.amax(-1)
    seconds = time.perf_counter() - start

    walls = None
    if not construction:
        from ceeus_torchrl.envs.playground import ARENA_SIZE, WALL_HALF_THICKNESS

        walls = ARENA_SIZE - WALL_HALF_THICKNESS
    return Heatmap(
        values=values.double().cpu().numpy(),
        extent=(x0, x0 + nx * bin_size, y0, y0 + ny * bin_size),
        bin_size=float(bin_size), num_actions=k, reduction=reduction, velocity=velocity,
        env=name, objects=_outlines(env, name, objects), agent_xy=(float(agent0[0]), float(agent0[1])),
        height=float(agent0[2]) if construction else None, walls=walls, seconds=seconds,
        meta={"model": type(model).__name__, "ensemble_size": e, "chunk_size": chunk_size},
    )
