"""PLAYGROUND: a planar MuJoCo arena with a force-controlled sphere and objects.

The scene follows docs/method.md, "PLAYGROUND scene" (the CEE-US ``playground`` env): a
2.0 half-size floor inside four walls (inner faces at +-1.9), a sphere agent
of radius 0.1 driven by two motors (gear 100, joint damping 50), and up to
eight objects of four types. Every object moves in the plane only (slide x,
slide y, hinge z). One env step holds the action for 20 substeps of 0.002 s
(dt = 0.04 s).

Observation keys (``ceeus_torchrl.keys``):

* ``("agent", "observation")`` ``[4]``: x, y, vx, vy (velocities raw, m/s).
* ``("objects", "observation")`` ``[N, 6]``: x, y, theta, vx, vy, omega (raw).
* ``("objects", "static")`` ``[N, 3]``: the RGB colour of the object type.
* ``("objects", "goal")`` ``[N, 2]``: tasks with a goal (push); the shared target.

The tasks (goal sampler, reward, success) are in :mod:`ceeus_torchrl.tasks`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from ceeus_torchrl.envs._mujoco_base import (
    OVERVIEW_CAMERA,
    CameraPose,
    ObjectCentricMujocoEnv,
    framing_camera,
)
from ceeus_torchrl.tasks import Task, get_task


@dataclass(frozen=True)
class PlaygroundObjectType:
    """Geometry and physics of one PLAYGROUND object type.

    Attributes:
        name: type name, also the prefix of its bodies and joints.
        geom: the MJCF attributes of its geom (type, size or mesh).
        mass: mass in kg.
        slide_damping: damping of the two slide joints.
        hinge_damping: damping of the z hinge.
        rgb: colour, which is also the object's static feature.
        body_z: height of the body origin above the floor.
    """

    name: str
    geom: str
    mass: float
    slide_damping: float
    hinge_damping: float
    rgb: tuple[float, float, float]
    body_z: float


def _object(
    name: str,
    geom: str,
    mass: float,
    slide: float,
    hinge: float,
    rgb: tuple[float, float, float],
    z: float,
) -> PlaygroundObjectType:
    return PlaygroundObjectType(
        name=name,
        geom=geom,
        mass=mass,
        slide_damping=slide,
        hinge_damping=hinge,
        rgb=rgb,
        body_z=z,
    )


_BOX = 'type="box" size="0.1 0.1 0.1"'
# fmt: off
OBJECT_TYPES: dict[str, PlaygroundObjectType] = {
    t.name: t
    for t in (
        #       name          geom                                 mass slide  hinge  rgb              body z
        _object("cube",       _BOX,                                2.0, 0.5,   0.5,   (0.0, 1.0, 0.0), 0.1),
        _object("cube_light", _BOX,                                0.8, 0.5,   0.5,   (0.8, 0.2, 0.8), 0.1),
        _object("cylinder",   'type="cylinder" size="0.125 0.06"', 1.0, 0.5,   0.5,   (0.0, 0.7, 1.0), 0.06),
        # Square base 0.3 x 0.3 at the body origin, apex 0.3 above it (inline
        # mesh); the body sits 5 mm above the floor as in the original reset.
        _object("pyramid",    'type="mesh" mesh="pyramid"',        5.0, 100.0, 10.0,  (0.5, 0.6, 0.7), 0.005),
    )
}
# fmt: on
"""The four object types, in the fixed creation order of the original."""

VALID_OBJECT_TYPES: tuple[str, ...] = tuple(OBJECT_TYPES)
DEFAULT_OBJECTS: tuple[str, ...] = ("cube", "cube_light", "cylinder", "pyramid")
MAX_OBJECTS = 8

ARENA_SIZE = 2.0
WALL_HALF_THICKNESS = 0.1
TIMESTEP = 0.002
N_SUBSTEPS = 20

AGENT_INIT_RANGE = 1.6
OBJECT_RADIUS_RANGE = (0.3, 1.4)
MIN_SPACING_RANGE = (0.4, 0.6)


OVERVIEW_AZIMUTH = 90.0
"""Heading of the overview camera's view (deg, ``MjvCamera`` convention): towards +y."""

OVERVIEW_ELEVATION = -60.0
"""Pitch of the overview camera (deg): steep, so no object hides another, yet oblique
enough to tell the cubes, cylinders and pyramids apart by shape."""


def arena_camera(arena_size: float = ARENA_SIZE) -> CameraPose:
    """Pose of the overview camera: the whole arena, walls included, in a 4:3 frame.

    Args:
        arena_size: half-size of the floor, as in :func:`playground_xml`.

    Returns:
        The pose (see :func:`~ceeus_torchrl.envs._mujoco_base.framing_camera`).

    Examples:
        >>> pose = arena_camera()
        >>> bool(pose.pos[2] > 0)  # above the floor
        True
    """
    outer = float(arena_size) + WALL_HALF_THICKNESS
    wall_top = 0.2  # the wall boxes of playground_xml: centre z 0.1, half-height 0.1
    corners = np.array(
        [[x, y, z] for x in (-outer, outer) for y in (-outer, outer) for z in (0.0, wall_top)]
    )
    return framing_camera(corners, azimuth=OVERVIEW_AZIMUTH, elevation=OVERVIEW_ELEVATION)


def canonical_object_order(objects: Sequence[str]) -> tuple[str, ...]:
    """Sort object type names into the creation order cube, cube_light, cylinder, pyramid."""
    return tuple(sorted(objects, key=VALID_OBJECT_TYPES.index))


def playground_xml(objects: Sequence[str], arena_size: float = ARENA_SIZE) -> str:
    """Generate the PLAYGROUND MJCF for a list of object types, in the given order.

    Args:
        objects: object type names; bodies are named ``{type}{k}`` with ``k``
            counting per type, joints ``{body}:slide_x``, ``:slide_y``, ``:hinge_z``.
        arena_size: half-size of the floor; the walls are centred at
            ``+-arena_size`` with half-thickness 0.1.

    Returns:
        The MJCF model as a string (no external files).
    """
    s = float(arena_size)
    wl = s + WALL_HALF_THICKNESS
    walls = "\n".join(
        f'      <geom name="wall_{n}" type="box" pos="{x} {y} 0.1" size="{hx} {hy} 0.1" '
        'rgba="0.5 0.5 0.5 1" density="10000000" contype="1" conaffinity="3"/>'
        for n, (x, y, hx, hy) in enumerate(
            ((s, 0, 0.1, wl), (-s, 0, 0.1, wl), (0, s, wl, 0.1), (0, -s, wl, 0.1))
        )
    )
    counts: dict[str, int] = {}
    bodies = []
    for type_name in objects:
        t = OBJECT_TYPES[type_name]
        k = counts.get(type_name, 0)
        counts[type_name] = k + 1
        name = f"{type_name}{k}"
        r, g, b = t.rgb
        sd, hd = t.slide_damping, t.hinge_damping
        bodies.append(
            f'    <body name="{name}" pos="0 0 {t.body_z}">\n'
            f'      <geom name="{name}" {t.geom} mass="{t.mass}" rgba="{r} {g} {b} 1" '
            'contype="3" conaffinity="3"/>\n'
            f'      <joint name="{name}:slide_x" type="slide" axis="1 0 0" limited="false" damping="{sd}"/>\n'
            f'      <joint name="{name}:slide_y" type="slide" axis="0 1 0" limited="false" damping="{sd}"/>\n'
            f'      <joint name="{name}:hinge_z" type="hinge" axis="0 0 1" limited="false" damping="{hd}"/>\n'
            "    </body>"
        )
    body_xml = "\n".join(bodies)
    return f"""<mujoco model="playground">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="{TIMESTEP}" integrator="Euler"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>
  <default>
    <joint armature="0" damping="0" limited="true"/>
    <geom contype="1" conaffinity="1" rgba="1 1 1 1" condim="3" friction="1 0.005 0.0001"
          density="1000" solimp="0.9 0.95 0.001" solref="0.02 1" margin="0" gap="0"/>
  </default>
  <asset>
    <texture name="floor" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.75 0.65 0.5" rgb2="0.7 0.6 0.45"/>
    <material name="floor" texture="floor" texrepeat="8 8"/>
    <mesh name="pyramid" vertex="-0.15 -0.15 0  0.15 -0.15 0  0.15 0.15 0  -0.15 0.15 0  0 0 0.3"/>
  </asset>
  <worldbody>
    <light directional="true" pos="0 0 1.3" dir="0 0 -1" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
    <camera name="top" pos="0 0 6.1" quat="1 0 0 0" fovy="45"/>
    <camera name="oblique" pos="0 -5.5 5.5" quat="0.9396 0.342 0 0" fovy="45"/>
    {arena_camera(s).mjcf(OVERVIEW_CAMERA)}
    <geom name="floor" type="plane" material="floor" size="{s} {s} 0.1"/>
    <body name="agent" pos="0 0 0.11">
      <geom name="agent" type="sphere" size="0.1"/>
      <joint name="agent:slide_x" type="slide" axis="1 0 0" range="-3 3" damping="50"/>
      <joint name="agent:slide_y" type="slide" axis="0 1 0" range="-3 3" damping="50"/>
    </body>
{body_xml}
    <body name="target" mocap="true" pos="0 0 0.001">
      <geom name="target" type="cylinder" size="0.1 0.001" rgba="1 0 0 1" contype="4" conaffinity="4"/>
    </body>
    <body name="walls">
{walls}
    </body>
  </worldbody>
  <actuator>
    <motor name="agent:x" joint="agent:slide_x" gear="100" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="agent:y" joint="agent:slide_y" gear="100" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


class PlaygroundEnv(ObjectCentricMujocoEnv):
    """The CEE-US PLAYGROUND environment as a TorchRL env.

    The original code creates objects in a fixed type order (cubes, light
    cubes, cylinders, pyramids), whatever the configuration lists. By default
    the given list is sorted into that order (``sort_objects=True``, faithful), so
    ``("pyramid", "cube")`` yields a cube at index 0. Pass
    ``sort_objects=False`` to keep the user's order. :attr:`object_types`
    holds the order the observation uses; the static colours come from the
    object definitions in :data:`OBJECT_TYPES`.

    Reset (docs/method.md, "PLAYGROUND reset"): agent at ``U(-1.6, 1.6)^2``; a spacing
    ``d ~ U(0.4, 0.6)``; each object at polar ``r ~ U(0.3, 1.4)``,
    ``phi ~ U(0, 2 pi)`` around the origin, redrawn until it is more than
    ``d`` from the agent and all objects placed before; zero rotation and
    velocity. The task then draws its goal (push: one target shared by all
    objects). All draws use the env's own generator.

    Args:
        objects: object type names, 1 to 8 of ``"cube"``, ``"cube_light"``,
            ``"cylinder"``, ``"pyramid"`` (repeats allowed).
        task: a PLAYGROUND task of :mod:`ceeus_torchrl.tasks` by name
            (``"free_play"``: no goal, reward 0; ``"push"``) or a :class:`Task`.
        seed: seed of the env's generator (same seed, same resets).
        max_episode_steps: episode length; ``None`` takes the task's (free
            play 200; push 500, 700 with more than five objects).
        reward_form: ``"paper"`` or ``"original"``; see the task
            (:mod:`ceeus_torchrl.tasks.push`). ``None``: the form behind the
            published numbers (push: ``"original"``), as the recipes use.
        success_form: ``"paper"`` or ``"original"``; see the task (``None``: as
            ``reward_form``).
        sort_objects: sort ``objects`` into the canonical type order.
        device: device of the returned tensors.
        observe_sim_state: add the simulator's full state (``"sim_state"``) to
            the observation, for :class:`~ceeus_torchrl.envs.GroundTruthModelEnv`.

    Rendering: :meth:`render` shows the ``"overview"`` camera by default
    (:func:`arena_camera`: the whole arena, 640 x 480); the ``"top"`` and
    ``"oblique"`` cameras remain.

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.envs import PlaygroundEnv
        >>> env = PlaygroundEnv(task="push", seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "objects", "observation"].shape
        torch.Size([3, 4, 6])
        >>> td["objects", "goal"].shape
        torch.Size([3, 4, 2])
    """

    agent_dim = 4
    object_dim = 6
    static_dim = 3
    action_dim = 2
    render_camera = OVERVIEW_CAMERA

    def __init__(
        self,
        objects: Sequence[str] = DEFAULT_OBJECTS,
        task: str | Task = "free_play",
        *,
        seed: int | None = None,
        max_episode_steps: int | None = None,
        reward_form: str | None = None,
        success_form: str | None = None,
        sort_objects: bool = True,
        device: torch.device | str | None = None,
        observe_sim_state: bool = False,
    ) -> None:
        if isinstance(objects, str):
            objects = (objects,)
        objects = tuple(objects)
        unknown = [o for o in objects if o not in OBJECT_TYPES]
        if unknown:
            raise ValueError(
                f"PlaygroundEnv: unknown object type(s) {unknown}; valid types are "
                f"{VALID_OBJECT_TYPES}"
            )
        if not 1 <= len(objects) <= MAX_OBJECTS:
            raise ValueError(
                f"PlaygroundEnv: needs 1 to {MAX_OBJECTS} objects, got {len(objects)}"
            )
        task_def = get_task("playground", task) if isinstance(task, str) else task
        if task_def.env != "playground":
            raise ValueError(f"PlaygroundEnv: {task_def!r} is not a PLAYGROUND task")
        self.object_types: tuple[str, ...] = (
            canonical_object_order(objects) if sort_objects else objects
        )
        super().__init__(
            num_objects=len(objects),
            task=task_def,
            max_episode_steps=max_episode_steps,
            seed=seed,
            device=device,
            reward_form=reward_form,
            success_form=success_form,
            observe_sim_state=observe_sim_state,
        )
        self.n_substeps = N_SUBSTEPS
        self.xml = playground_xml(self.object_types)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self._index_model()
        self._static = np.array(
            [OBJECT_TYPES[t].rgb for t in self.object_types], dtype=np.float32
        )
        if not self.goal_dim:  # hide the target marker
            self.model.geom_rgba[self.model.geom("target").id, 3] = 0.0
        self._make_specs()

    @property
    def dt(self) -> float:
        """Duration of one env step in seconds (0.04)."""
        return self.model.opt.timestep * self.n_substeps

    def _index_model(self) -> None:
        m = self.model

        def adr(joint: str) -> tuple[int, int]:
            j = m.joint(joint)
            return int(j.qposadr[0]), int(j.dofadr[0])

        agent = [adr(f"agent:slide_{a}") for a in "xy"]
        self._agent_qpos = np.array([a[0] for a in agent])
        self._agent_qvel = np.array([a[1] for a in agent])
        counts: dict[str, int] = {}
        names = []
        for t in self.object_types:
            k = counts.get(t, 0)
            counts[t] = k + 1
            names.append(f"{t}{k}")
        self.object_names: tuple[str, ...] = tuple(names)
        joints = [
            [adr(f"{n}:{j}") for j in ("slide_x", "slide_y", "hinge_z")] for n in names
        ]
        self._obj_qpos = np.array([[a[0] for a in row] for row in joints])  # [N, 3]
        self._obj_qvel = np.array([[a[1] for a in row] for row in joints])  # [N, 3]
        self._target_mocap = int(m.body("target").mocapid[0])

    # ------------------------------------------------------------------ hooks
    def _sample_layout(self) -> tuple[np.ndarray, np.ndarray]:
        rng = self._rng
        while True:  # restart in the (very unlikely) case the spacing cannot be met
            agent = rng.uniform(-AGENT_INIT_RANGE, AGENT_INIT_RANGE, size=2)
            spacing = rng.uniform(*MIN_SPACING_RANGE)
            placed = [agent]
            for _ in range(self.num_objects):
                for _attempt in range(1000):
                    r = rng.uniform(*OBJECT_RADIUS_RANGE)
                    phi = rng.uniform(0.0, 2.0 * math.pi)
                    p = np.array([r * math.cos(phi), r * math.sin(phi)])
                    if all(np.linalg.norm(p - q) > spacing for q in placed):
                        placed.append(p)
                        break
                else:
                    break
            if len(placed) == self.num_objects + 1:
                return agent, np.stack(placed[1:])

    def _reset_simulation(self) -> None:
        m, d = self.model, self.data
        agent, objects = self._sample_layout()
        mujoco.mj_resetData(m, d)
        d.qpos[self._agent_qpos] = agent
        d.qpos[self._obj_qpos[:, 0]] = objects[:, 0]
        d.qpos[self._obj_qpos[:, 1]] = objects[:, 1]
        self._sample_goal()
        if self._goal is not None:  # the marker shows the first object's goal
            d.mocap_pos[self._target_mocap, :2] = self._goal[0, :2]
        mujoco.mj_forward(m, d)

    def _simulate(self, action: np.ndarray) -> None:
        self.data.ctrl[:] = action
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)

    def _observation(self) -> dict[str, np.ndarray]:
        qpos, qvel = self.data.qpos, self.data.qvel
        out = {
            "agent": np.concatenate([qpos[self._agent_qpos], qvel[self._agent_qvel]]),
            "objects": np.concatenate(
                [qpos[self._obj_qpos], qvel[self._obj_qvel]], axis=1
            ),
            "static": self._static,
        }
        if self._goal is not None:
            out["goal"] = self._goal
        return out

    # ------------------------------------------------------------- inspection
    @property
    def goal(self) -> np.ndarray | None:
        """The current (shared) target ``(x, y)``, or ``None`` without a goal."""
        return None if self._goal is None else self._goal[0].copy()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(objects={self.object_types}, task={self.task!r}, "
            f"max_episode_steps={self.max_episode_steps})"
        )


__all__ = [
    "DEFAULT_OBJECTS",
    "OBJECT_TYPES",
    "OVERVIEW_CAMERA",
    "PlaygroundEnv",
    "PlaygroundObjectType",
    "VALID_OBJECT_TYPES",
    "arena_camera",
    "canonical_object_order",
    "playground_xml",
]
