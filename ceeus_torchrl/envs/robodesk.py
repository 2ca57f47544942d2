"""ROBODESK: a Franka Panda arm at a desk with a drawer, a sliding cabinet, three
buttons, a ball and two blocks (the CEE-US variant of RoboDesk, on dm_control).

The scene is RoboDesk's own ``desk.xml``, read from the installed ``robodesk``
distribution (its Python module, which needs gym and renders on every step, is
never imported). At load time CEE-US's edit of the scene is made in code
through ``mujoco.MjSpec``: a mocap body welded to ``panda0_link7`` (solref
0.02 1, solimp 0.9 0.95 0.001; identity relative pose); the library adds an
``"overview"`` camera that frames the desk. It is simulated through
``dm_control.mujoco.Physics``; set-up and reset use its named indexing.

Action ``[8]`` in [-1, 1] (the original semantics, docs/method.md, "ROBODESK
scene"): each step the mocap is reset to ``panda0_link7``'s pose, moved by
``a[:3] * 0.02`` m and its quaternion set to the link's quaternion plus
``a[3:7] * 0.02`` (MuJoCo normalises it); both finger actuators get ``a[7]``,
clipped to their control range [0, 0.04]. The arm's seven position actuators
stay at control 0, as in the original, so they pull against the weld (a zero
action does not hold the arm still: it drifts towards the joints' zero). One step
runs 20 substeps of 0.002 s (dt = 0.04 s), then ``mj_forward`` so that every
observed position is fresh (docs/deviations.md D47).

Observation keys (``ceeus_torchrl.keys``); the layout is in
:mod:`ceeus_torchrl.tasks.desk`:

* ``("agent", "observation")`` ``[24]``: end-effector position, the two finger
  joints, the seven arm joints, end-effector linear velocity, finger and arm
  joint velocities (raw units).
* ``("objects", "observation")`` ``[8, 13]``: for the drawer, the slide, the
  red, green and blue buttons, the ball, the upright and the flat block: body
  position, quaternion (w, x, y, z), linear and angular velocity of the body
  frame (world coordinates, what mujoco-py's ``get_body_xvelp``/``xvelr``
  give); a button's joint position and velocity are added to its z entries.
* ``("objects", "static")`` ``[8, 6]``: the one-hot entity type (drawer, slide,
  button, ball, upright block, flat block).
* ``("objects", "goal")`` ``[8, 3]``: tasks with a goal; every entity's position
  at reset (the flat-block task's "the others stay put" reference).
"""

from __future__ import annotations

import importlib.metadata
import warnings
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

from ceeus_torchrl.envs._mujoco_base import (
    OVERVIEW_CAMERA,
    ObjectCentricMujocoEnv,
    framing_camera,
)
from ceeus_torchrl.tasks import Task, desk, get_task

__all__ = ["RoboDeskEnv", "desk_asset_path"]

N_SUBSTEPS = 20
POSITION_SCALE = 0.02
"""Metres of mocap motion per unit of ``a[:3]`` (CEE-US's ``end_effector_scale``)."""
QUAT_SCALE = 0.02
"""Quaternion change per unit of ``a[3:7]``."""
ROBOT_INIT_QPOS = (-0.30, -0.4, 0.28, -2.5, 0.13, 1.87, 0.91, 0.01, 0.01)
"""RoboDesk's reset pose of the seven arm joints and two fingers."""
ROBOT_INIT_NOISE = 0.15
"""The reset pose is perturbed by this times a uniform draw over each actuator's control range."""
ARM_JOINTS = tuple(f"panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda0_finger_joint1", "panda0_finger_joint2")
WELD_SOLREF = (0.02, 1.0)
WELD_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
OVERVIEW_AZIMUTH = 90.0
"""The overview camera looks from the robot towards the desk (+y) ..."""
OVERVIEW_ELEVATION = -55.0
"""... from above."""

_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
_JOINT_OF = {"drawer": "drawer_joint", "slide": "slide_joint"}

def _physics(model: mujoco.MjModel) -> Any:
    """``dm_control.mujoco.Physics`` of a compiled model (dm_control imported on first use)."""
    with warnings.catch_warnings():
        # dm_control looks for a GL backend at import; its own renderer is never
        # used here (rendering goes through mujoco.Renderer), so its GLFW warning
        # on a machine without a display is noise.
        warnings.simplefilter("ignore")
        from dm_control.mujoco import Physics
        from dm_control.mujoco.wrapper import MjModel

    return Physics.from_model(MjModel(model))


def desk_asset_path() -> Path:
    """Path of ``desk.xml`` in the installed ``robodesk`` distribution.

    Raises:
        ModuleNotFoundError: naming the install command, when it is missing.
    """
    try:
        dist = importlib.metadata.distribution("robodesk")
    except importlib.metadata.PackageNotFoundError:
        raise ModuleNotFoundError(
            "RoboDeskEnv needs the scene of the robodesk package: "
            "pip install -e \".[robodesk]\" (or pip install robodesk==1.0.0)"
        ) from None
    path = Path(dist.locate_file("robodesk/assets/desk.xml"))
    if not path.is_file():
        raise FileNotFoundError(f"the robodesk distribution has no {path}")
    return path


def _desk_points() -> np.ndarray:
    """World points the overview camera keeps in view: the desk top and shelf, the arm's base."""
    xs, ys, zs = (-0.6, 0.6), (0.575, 1.125), (0.76, 1.11)
    corners = [[x, y, z] for x in xs for y in ys for z in zs]
    return np.array(corners + [[0.0, 0.1, 0.55], [0.0, 0.1, 1.2]])


def _build_spec() -> mujoco.MjSpec:
    """RoboDesk's desk with CEE-US's mocap weld and the overview camera added."""
    path = desk_asset_path()
    spec = mujoco.MjSpec.from_file(str(path))
    # Absolute asset folders, so that RoboDeskEnv.xml loads from a string anywhere.
    spec.meshdir = spec.texturedir = str(path.parent)
    spec.worldbody.add_body(name="mocap", mocap=True)
    weld = spec.add_equality(
        type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1="mocap", name2="panda0_link7",
    )
    weld.solref = WELD_SOLREF
    weld.solimp = WELD_SOLIMP
    # Anchor 0, identity relative pose, torque scale 1: gym's reset_mocap_welds.
    weld.data = np.array([0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0], dtype=np.float64)
    pose = framing_camera(_desk_points(), azimuth=OVERVIEW_AZIMUTH, elevation=OVERVIEW_ELEVATION)
    camera = spec.worldbody.add_camera(name=OVERVIEW_CAMERA, pos=pose.pos, quat=pose.quat)
    camera.fovy = pose.fovy
    return spec


class RoboDeskEnv(ObjectCentricMujocoEnv):
    """The CEE-US ROBODESK environment (Franka arm at a desk) as a TorchRL env.

    Tasks are the ROBODESK tasks of :mod:`ceeus_torchrl.tasks` (``free_play``,
    ``open_drawer``, ``open_slide``, ``push_green``, ``flat_block_off_table``).
    There are always eight entities. Reset follows RoboDesk: the drawer is
    pulled out by ``0.1 U``, the slide opened by ``0.2 U``, the flat block, the
    ball and the upright block shifted in x and y, and the arm set to RoboDesk's
    start pose plus ``0.15`` times a uniform draw over each actuator's control
    range (``U`` uniform in [0, 1); all drawn from the env's own generator, in
    that order).

    Args:
        task: a ROBODESK task of :mod:`ceeus_torchrl.tasks` by name, or a :class:`Task`.
        seed: seed of the env's own generator (``None``: random).
        max_episode_steps: episode length; ``None`` takes the task's default.
        reward_form: one of the task's ``reward_forms`` (``None``: the published
            one, the original's cost functions).
        success_form: one of the task's ``success_forms`` (``None``: the published one).
        device: device of the returned tensors.
        observe_sim_state: add the simulator's full state (``"sim_state"``) to
            the observation, for :class:`~ceeus_torchrl.envs.GroundTruthModelEnv`.

    Attributes:
        physics: the ``dm_control.mujoco.Physics`` of the scene.
        initial_positions: ``[8, 3]`` entity positions after the latest reset.

    Rendering: :meth:`render` shows the ``"overview"`` camera, which frames the
    desk and the arm, by default at 640 x 480; RoboDesk's ``"fixed"`` camera remains.

    Examples:
        >>> env = RoboDeskEnv(task="free_play", seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "objects", "observation"].shape, td["next", "agent", "observation"].shape
        (torch.Size([3, 8, 13]), torch.Size([3, 24]))
        >>> td["objects", "static"][0].argmax(-1).tolist()
        [0, 1, 2, 2, 2, 3, 4, 5]
    """

    agent_dim = desk.AGENT_DIM
    object_dim = desk.ENTITY_DIM
    static_dim = desk.STATIC_DIM
    action_dim = desk.ACTION_DIM
    render_camera = OVERVIEW_CAMERA

    def __init__(
        self,
        task: str | Task = "free_play",
        *,
        seed: int | None = None,
        max_episode_steps: int | None = None,
        reward_form: str | None = None,
        success_form: str | None = None,
        device: torch.device | str | None = None,
        observe_sim_state: bool = False,
    ) -> None:
        task_def = get_task("robodesk", task) if isinstance(task, str) else task
        if task_def.env != "robodesk":
            raise ValueError(f"RoboDeskEnv: {task_def!r} is not a ROBODESK task")
        super().__init__(
            num_objects=desk.NUM_ENTITIES,
            task=task_def,
            max_episode_steps=max_episode_steps,
            seed=seed,
            device=device,
            reward_form=reward_form,
            success_form=success_form,
            observe_sim_state=observe_sim_state,
        )
        self.n_substeps = N_SUBSTEPS
        spec = _build_spec()
        self.xml = spec.to_xml()
        self.physics = _physics(spec.compile())
        self.model, self.data = self.physics.model.ptr, self.physics.data.ptr
        self.dt = self.model.opt.timestep * self.n_substeps
        self._lookup_ids()
        self._check_scene_constants()
        self._env_setup()
        self.initial_positions = self._entity_positions()
        self._make_specs()

    # ------------------------------------------------------------------ setup
    def _lookup_ids(self) -> None:
        m = self.model
        self._ee_site = m.site("end_effector").id
        self._link7 = m.body("panda0_link7").id
        self._mocap_id = int(m.body("mocap").mocapid[0])
        self._bodies = np.array([m.body(name).id for name in desk.ENTITIES])
        self._button_rows = np.array(list(desk.BUTTONS.values()))
        buttons = [m.joint(f"{color}_button") for color in desk.BUTTONS]
        self._button_qpos = np.array([j.qposadr[0] for j in buttons])
        self._button_dof = np.array([j.dofadr[0] for j in buttons])
        robot = [m.joint(name) for name in (*FINGER_JOINTS, *ARM_JOINTS)]
        self._robot_qpos = np.array([j.qposadr[0] for j in robot])
        self._robot_dof = np.array([j.dofadr[0] for j in robot])
        fingers = [m.actuator(a).id for a in ("r_gripper_finger_joint", "l_gripper_finger_joint")]
        self._finger_ctrl = np.array(fingers)
        self._grip_low = m.actuator_ctrlrange[fingers, 0].copy()
        self._grip_high = m.actuator_ctrlrange[fingers, 1].copy()
        static = np.zeros((desk.NUM_ENTITIES, desk.STATIC_DIM))
        for i, name in enumerate(desk.ENTITIES):
            static[i, desk.ENTITY_TYPES.index(desk.ENTITY_TYPE_OF[name])] = 1.0
        self._static = static

    def _check_scene_constants(self) -> None:
        """Fail at load if the installed desk does not have the tasks' fixed geometry."""
        named = self.physics.named
        self.physics.forward()
        found = [  # (what, in this scene, in ceeus_torchrl.tasks.desk)
            ("DRAWER_CLOSED_Y", named.data.xpos["drawer", "y"] - named.data.qpos["drawer_joint"][0],
             desk.DRAWER_CLOSED_Y),
            ("SLIDE_CLOSED_X", named.data.xpos["slide", "x"] - named.data.qpos["slide_joint"][0],
             desk.SLIDE_CLOSED_X),
            ("BUTTON_REST_Z", named.data.xpos["green_button", "z"], desk.BUTTON_REST_Z),
            ("DRAWER_HANDLE_OFFSET",
             named.data.geom_xpos["drawer_handle"] - named.data.xpos["drawer"],
             desk.DRAWER_HANDLE_OFFSET),
            ("SLIDE_HANDLE_OFFSET",
             named.data.site_xpos["slide_handle"] - named.data.xpos["slide"],
             desk.SLIDE_HANDLE_OFFSET),
        ]
        # desk.drawer_opening & co. read the joints off positions along these axes.
        axes = {"drawer_joint": (0, 1, 0), "slide_joint": (1, 0, 0)}
        axes.update({f"{color}_button": (0, 0, 1) for color in desk.BUTTONS})
        found += [(f"the axis of {joint}", named.model.jnt_axis[joint], axis)
                  for joint, axis in axes.items()]
        for name, value, expected in found:
            if not np.allclose(value, expected, atol=1e-6):
                raise RuntimeError(
                    f"RoboDeskEnv: the installed robodesk scene has {name} = "
                    f"{np.round(value, 6).tolist()}, not {expected} (ceeus_torchrl.tasks.desk); "
                    "a different robodesk version? This library is checked with robodesk 1.0.0"
                )

    def _env_setup(self) -> None:
        """CEE-US's one-time set-up: 10 env steps, which let the objects and buttons
        settle; reset starts from here. As in the original the mocap stays at the
        world origin meanwhile, so the weld drags the arm down; every reset
        overwrites the arm's state and re-anchors the mocap."""
        m, d = self.model, self.data
        mujoco.mj_forward(m, d)
        for _ in range(10):
            mujoco.mj_step(m, d, nstep=self.n_substeps)
        mujoco.mj_forward(m, d)
        self._initial_state = np.empty(mujoco.mj_stateSize(m, _STATE_SPEC))
        mujoco.mj_getState(m, d, self._initial_state, _STATE_SPEC)

    # ------------------------------------------------------------------ hooks
    def _reset_simulation(self) -> None:
        m, rng = self.model, self._rng
        mujoco.mj_setState(m, self.data, self._initial_state, _STATE_SPEC)
        qpos = self.physics.named.data.qpos
        qpos["drawer_joint"] = -0.10 * rng.random()
        qpos["slide_joint"] = 0.20 * rng.random()
        # (x, y) shifts of the free bodies, in RoboDesk's order and ranges.
        for body, (sx, ox, sy) in (
            ("flat_block", (0.3, 0.0, 0.07)),
            ("ball", (0.48, 0.0, 0.08)),
            ("upright_block", (0.3, 0.05, 0.05)),
        ):
            free = qpos[body].copy()  # x, y, z, quaternion
            free[0] += sx * rng.random() + ox
            free[1] += sy * rng.random()
            qpos[body] = free
        ctrl_range = m.actuator_ctrlrange[:9]
        noise = rng.uniform(ctrl_range[:, 0], ctrl_range[:, 1])
        names = (*ARM_JOINTS, *FINGER_JOINTS)
        qpos[list(names)] = np.asarray(ROBOT_INIT_QPOS) + ROBOT_INIT_NOISE * noise
        self.physics.named.data.qvel[list(names)] = 0.0
        mujoco.mj_forward(m, self.data)
        # Every step re-anchors the mocap; doing it here too changes no episode but
        # leaves no stale pull on the arm between a reset and its first step.
        self.data.mocap_pos[self._mocap_id] = self.data.xpos[self._link7]
        self.data.mocap_quat[self._mocap_id] = self.data.xquat[self._link7]
        self.initial_positions = self._entity_positions()
        self._sample_goal()

    def physics_twin(self) -> RoboDeskEnv:
        twin = super().physics_twin()
        twin.physics = None  # the dm_control Physics wraps this env's data, not the twin's
        return twin

    def _simulate(self, action: np.ndarray) -> None:
        m, d = self.model, self.data
        d.mocap_pos[self._mocap_id] = d.xpos[self._link7] + action[:3] * POSITION_SCALE
        d.mocap_quat[self._mocap_id] = d.xquat[self._link7] + action[3:7] * QUAT_SCALE
        d.ctrl[self._finger_ctrl] = np.clip(action[7], self._grip_low, self._grip_high)
        mujoco.mj_step(m, d, nstep=self.n_substeps)
        mujoco.mj_forward(m, d)

    # ------------------------------------------------------------ observation
    def _entity_positions(self) -> np.ndarray:
        pos = self.data.xpos[self._bodies].copy()
        pos[self._button_rows, 2] += self.data.qpos[self._button_qpos]
        return pos

    def _observation(self) -> dict[str, np.ndarray]:
        d = self.data
        agent = np.empty(desk.AGENT_DIM)
        agent[desk.EE_POS] = d.site_xpos[self._ee_site]
        agent[desk.EE_VEL] = self._velocity(mujoco.mjtObj.mjOBJ_SITE, self._ee_site)[3:6]
        qpos, qvel = d.qpos[self._robot_qpos], d.qvel[self._robot_dof]
        agent[desk.FINGER_QPOS], agent[desk.ARM_QPOS] = qpos[:2], qpos[2:]
        agent[desk.FINGER_QVEL], agent[desk.ARM_QVEL] = qvel[:2], qvel[2:]
        objects = np.empty((desk.NUM_ENTITIES, desk.ENTITY_DIM))
        objects[:, desk.POS] = self._entity_positions()
        objects[:, desk.QUAT] = d.xquat[self._bodies]
        for i, body in enumerate(self._bodies):
            vel = self._velocity(mujoco.mjtObj.mjOBJ_XBODY, body)  # the body frame
            objects[i, desk.LIN_VEL] = vel[3:6]
            objects[i, desk.ANG_VEL] = vel[0:3]
        objects[self._button_rows, desk.LIN_VEL.start + 2] += d.qvel[self._button_dof]
        out = {"agent": agent, "objects": objects, "static": self._static}
        if self.goal_dim:
            out["goal"] = self._goal
        return out
