"""CONSTRUCTION: the Fetch robot and 1 to 8 blocks on a table (CEE-US).

The scene follows docs/method.md, "CONSTRUCTION scene" (CEE-US ``fpp_construction``): the
Fetch robot of gymnasium-robotics with a mocap-driven gripper, an infinite
table plane at z = 0.4 and N free 5 cm blocks of 2 kg. One env step runs 20
substeps of 0.002 s (dt = 0.04 s), then ``mj_forward`` so positions are fresh.

Action ``[4]`` in [-1, 1] (the original semantics): each step the mocap is
reset to the current ``gripper_link`` pose, moved by ``a[:3] * 0.05`` m, and
its quaternion set to body quaternion + (1, 0, 1, 0) (a pull towards the
downward orientation); both fingers get ``ctrl = qpos + a[3]``, clipped to
[0, 0.2].

Observation keys (``ceeus_torchrl.keys``), velocities multiplied by dt:

* ``("agent", "observation")`` ``[10]``: grip position, finger qpos (r, l),
  grip linear velocity, finger qvel.
* ``("objects", "observation")`` ``[N, 12]``: block position, XYZ Euler angles
  (intrinsic, gym's ``mat2euler``), linear and angular velocity.
* ``("objects", "goal")`` ``[N, 3]``: for every task but free play; the goal
  position (Flip: the goal Euler angles, (pi/2, 0, 0)).

There are no static object features.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from ceeus_torchrl.envs._mujoco_base import ObjectCentricMujocoEnv
from ceeus_torchrl.envs.fetch_assets import (
    OVERVIEW_CAMERA,
    TABLE_HEIGHT,
    apply_mujoco2_semantics,
    block_area_points,
    construction_scene_xml,
    fetch_assets,
    overview_camera,
    simple_scene_xml,
)
from ceeus_torchrl.tasks import Task, get_task
from ceeus_torchrl.tasks.blocks import TARGET_RANGE

__all__ = [
    "MAX_BLOCKS",
    "ConstructionEnv",
    "mat2euler",
]

MAX_BLOCKS = 8
BACKENDS: tuple[str, ...] = ("fetch", "simple")

N_SUBSTEPS = 20
ACTION_SCALE = 0.05
OBJ_RANGE = TARGET_RANGE
GRIPPER_EXTRA_HEIGHT = 0.2
SHOULDER_POS = (0.8415, 0.7452, 0.786)
"""Fetch's shoulder-lift joint after the setup; centre of the simple backend's reach sphere."""
SIMPLE_REACH_RADIUS = 1.0
"""Simple backend: the mocap target is kept within this distance of :data:`SHOULDER_POS` (m)."""
ORIGINAL_GRIPPER_INIT = (1.344, 0.749, 0.5319)
"""``gripper_init`` hard-coded in CEE-US (MuJoCo 2.0); this port measures its own."""

_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def mat2euler(mat: np.ndarray) -> np.ndarray:
    """XYZ Euler angles (intrinsic, R = Rx(a) Ry(b) Rz(c)) of rotation matrices.

    The same convention and degenerate-case handling as gym's
    ``rotations.mat2euler`` (= scipy ``Rotation.as_euler("XYZ")``).

    Args:
        mat: ``[..., 3, 3]`` rotation matrices.

    Returns:
        ``[..., 3]`` angles (a, b, c) in radians.
    """
    mat = np.asarray(mat, dtype=np.float64)
    cy = np.hypot(mat[..., 2, 2], mat[..., 1, 2])
    regular = cy > 4.0 * np.finfo(np.float64).eps
    a = np.where(regular, np.arctan2(-mat[..., 1, 2], mat[..., 2, 2]), 0.0)
    b = np.arctan2(mat[..., 0, 2], cy)
    c = np.where(
        regular,
        np.arctan2(-mat[..., 0, 1], mat[..., 0, 0]),
        np.arctan2(mat[..., 1, 0], mat[..., 1, 1]),
    )
    return np.stack([a, b, c], axis=-1)


def _in_subtree(model: mujoco.MjModel, body: int, root: int) -> bool:
    """Whether ``body`` is ``root`` or one of its descendants."""
    while body > 0 and body != root:
        body = int(model.body_parentid[body])
    return body == root


def _geom_box_corners(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> np.ndarray:
    """World corners ``[8 * G, 3]`` of the geoms' tight local bounding boxes (``geom_aabb``)."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    local = model.geom_aabb[geoms, None, :3] + signs * model.geom_aabb[geoms, None, 3:]
    rot = data.geom_xmat[geoms].reshape(-1, 3, 3)
    world = data.geom_xpos[geoms, None] + np.einsum("gij,gkj->gki", rot, local)
    return world.reshape(-1, 3)


class ConstructionEnv(ObjectCentricMujocoEnv):
    """The CEE-US CONSTRUCTION environment (Fetch + blocks) as a TorchRL env.

    Tasks are those of :mod:`ceeus_torchrl.tasks` for CONSTRUCTION
    (``free_play``, ``stack``, ``multitower``, ``pick_and_place``, ``throw``,
    ``flip``); each task file holds its goal sampler (drawn with the env's own
    seeded generator), reward, success and episode length.

    The reward is the task's reward (the same function a planner uses on
    imagined states) evaluated at the new state, with the task's state context
    of the state *before* the step (Stacking's "next block to stack" is the
    count of blocks solved at the planner's current real state).
    ``("next", "success")`` is the task's solved fraction at the new state
    (stacking: 1.0 while the whole tower is in place); how long it must hold
    for an episode to count is the task's ``scoring``
    (:func:`~ceeus_torchrl.metrics.episode_score`, docs/deviations.md D15).

    Args:
        num_blocks: number of blocks, 1 to 8.
        task: a CONSTRUCTION task of :mod:`ceeus_torchrl.tasks` by name, or a :class:`Task`.
        seed: seed of the env's own generator (``None``: random).
        max_episode_steps: episode length; ``None`` takes the task's default.
        reward_form: ``"paper"`` (Eqs. S3-S8) or ``"original"`` (the original
            planning costs, negated; only Throwing differs, docs/deviations.md D16);
            ``None``: the task's published form (``"original"``), as the recipes use.
        success_form: one of the task's ``success_forms`` (the built-in
            CONSTRUCTION tasks have only ``"paper"``; ``None``: the published one).
        disable_base_contacts: remove the meaningless robot-base/table contacts
            (default: kept, as in the original, docs/deviations.md D28).
        backend: ``"fetch"`` (the gymnasium-robotics Fetch robot) or
            ``"simple"`` (a dependency-free mocap gripper with Fetch's finger
            parameters and the same names, docs/deviations.md D26; no arm, so
            the mocap target is clipped to a sphere of
            :data:`SIMPLE_REACH_RADIUS` around Fetch's shoulder and to z >= 0.4;
            no arm-link collisions; a box palm). Same observation and action.
        device: device of the returned tensors.
        observe_sim_state: add the simulator's full state (``"sim_state"``) to
            the observation, for :class:`~ceeus_torchrl.envs.GroundTruthModelEnv`.

    Attributes:
        initial_gripper_pos: grip-site position after the one-time setup (the
            original's ``initial_gripper_xpos``; the reset gripper position).
        height_offset: z of a block resting on the table (block 0 after the
            setup, about 0.4246).
        xml: the generated scene MJCF (with the overview camera's final pose).

    Rendering: :meth:`render` shows the ``"overview"`` camera by default, 640 x 480.
    Its pose is fitted once, after the setup, so that the robot's arm (or the
    simple gripper), the block area and the task's goal markers fill the frame;
    the original's ``"fixed"`` and ``"top_cam"`` cameras remain.

    Examples:
        >>> env = ConstructionEnv(num_blocks=2, task="stack", seed=0)
        >>> env.num_blocks
        2
        >>> td = env.rollout(3)
        >>> td["next", "objects", "observation"].shape
        torch.Size([3, 2, 12])
        >>> td["next", "objects", "goal"].shape
        torch.Size([3, 2, 3])
    """

    agent_dim = 10
    object_dim = 12
    static_dim = 0
    action_dim = 4
    render_camera = OVERVIEW_CAMERA

    def __init__(
        self,
        num_blocks: int = 4,
        task: str | Task = "free_play",
        *,
        seed: int | None = None,
        max_episode_steps: int | None = None,
        reward_form: str | None = None,
        success_form: str | None = None,
        disable_base_contacts: bool = False,
        backend: str = "fetch",
        device: torch.device | str | None = None,
        observe_sim_state: bool = False,
    ) -> None:
        try:
            valid = (
                not isinstance(num_blocks, bool)
                and int(num_blocks) == num_blocks
                and 1 <= int(num_blocks) <= MAX_BLOCKS
            )
        except (TypeError, ValueError):
            valid = False
        if not valid:
            raise ValueError(
                f"num_blocks must be an integer in 1..{MAX_BLOCKS}, got {num_blocks!r}"
            )
        task_def = get_task("construction", task) if isinstance(task, str) else task
        if task_def.env != "construction":
            raise ValueError(f"ConstructionEnv: {task_def!r} is not a CONSTRUCTION task")
        if backend not in BACKENDS:
            raise ValueError(
                f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}"
            )
        super().__init__(
            num_objects=int(num_blocks),
            task=task_def,
            max_episode_steps=max_episode_steps,
            seed=seed,
            device=device,
            reward_form=reward_form,
            success_form=success_form,
            observe_sim_state=observe_sim_state,
        )
        self.backend = backend
        self.n_substeps = N_SUBSTEPS
        targets = task_def.goal_marker or "none"
        if backend == "fetch":
            self.xml = construction_scene_xml(
                self.num_objects, targets=targets, assets=fetch_assets()
            )
            self.model = mujoco.MjModel.from_xml_string(self.xml)
            apply_mujoco2_semantics(
                self.model, disable_base_contacts=disable_base_contacts
            )
        else:
            self.xml = simple_scene_xml(self.num_objects, targets=targets)
            self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self.dt = self.model.opt.timestep * self.n_substeps
        self._lookup_ids()
        self._env_setup()
        self._frame_overview_camera(targets)
        self._make_specs()

    # ------------------------------------------------------------------ setup
    def _lookup_ids(self) -> None:
        m = self.model
        n = self.num_objects
        self._grip_site = m.site("robot0:grip").id
        self._object_sites = np.array([m.site(f"object{i}").id for i in range(n)])
        self._object_qpos = np.array(
            [m.joint(f"object{i}:joint").qposadr[0] for i in range(n)]
        )
        fingers = ("robot0:r_gripper_finger_joint", "robot0:l_gripper_finger_joint")
        self._finger_qpos = np.array([m.joint(j).qposadr[0] for j in fingers])
        self._finger_dof = np.array([m.joint(j).dofadr[0] for j in fingers])
        self._actuator_qpos = np.array(
            [m.jnt_qposadr[m.actuator_trnid[a, 0]] for a in range(m.nu)]
        )
        self._ctrl_low = m.actuator_ctrlrange[:, 0].copy()
        self._ctrl_high = m.actuator_ctrlrange[:, 1].copy()
        weld = next(
            e for e in range(m.neq) if int(m.eq_type[e]) == int(mujoco.mjtEq.mjEQ_WELD)
        )
        self._mocap_body = int(m.eq_obj1id[weld])
        self._mocap_id = int(m.body_mocapid[self._mocap_body])
        self._welded_body = int(m.eq_obj2id[weld])
        # The original hides the mocap's visual-only geoms (visualize_mocap: false).
        m.geom_rgba[m.geom_bodyid == self._mocap_body, 3] = 0.0
        targets = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"target{i}")
            for i in range(n)
        ]
        self._target_sites = np.array([t for t in targets if t >= 0], dtype=int)

    def _env_setup(self) -> None:
        """One-time setup of gym's ``FetchEnv._env_setup`` (docs/method.md, "CONSTRUCTION scene")."""
        m, d = self.model, self.data
        for i, adr in enumerate(self._object_qpos):
            d.qpos[adr : adr + 7] = (1.25, 0.53, 0.4 + 0.06 * i, 1.0, 0.0, 0.0, 0.0)
        if self.backend == "fetch":
            for name, value in (
                ("robot0:slide0", 0.405),
                ("robot0:slide1", 0.48),
                ("robot0:slide2", 0.0),
            ):
                d.qpos[m.joint(name).qposadr[0]] = value
            mujoco.mj_forward(m, d)
            target = d.site_xpos[self._grip_site] + np.array(
                [-0.498, 0.005, -0.431 + GRIPPER_EXTRA_HEIGHT]
            )
            d.mocap_pos[self._mocap_id] = target
            d.mocap_quat[self._mocap_id] = (1.0, 0.0, 1.0, 0.0)
        else:  # the simple gripper starts (and its mocap stays) at the Fetch pose
            mujoco.mj_forward(m, d)
        for _ in range(10):
            mujoco.mj_step(m, d, nstep=self.n_substeps)
        mujoco.mj_forward(m, d)
        self.initial_gripper_pos = d.site_xpos[self._grip_site].copy()
        self.height_offset = float(d.site_xpos[self._object_sites[0], 2])
        self._initial_state = np.empty(mujoco.mj_stateSize(m, _STATE_SPEC))
        mujoco.mj_getState(m, d, self._initial_state, _STATE_SPEC)

    def _frame_overview_camera(self, targets: str) -> None:
        """Fit the overview camera to the set-up scene; keep :attr:`xml` in step."""
        m, d = self.model, self.data
        # The robot above the table: Fetch's arm from the shoulder pan link down
        # (the torso and head would shrink the blocks), or the simple gripper.
        root = m.body(
            "robot0:shoulder_pan_link" if self.backend == "fetch" else "robot0:gripper_link"
        ).id
        bodies = [b for b in range(m.nbody) if _in_subtree(m, b, root)]
        geoms = np.flatnonzero(np.isin(m.geom_bodyid, bodies) & (m.geom_rgba[:, 3] > 0))
        area = block_area_points(self.initial_gripper_pos[:2])
        if self.backend == "simple":  # no arm: keep the space up to Fetch's shoulder in view
            area = np.vstack([area, area * (1, 1, 0) + (0, 0, SHOULDER_POS[2])])
        points = [_geom_box_corners(m, d, geoms), area]
        radii = [np.zeros(len(points[0])), np.zeros(len(area))]
        if len(self._target_sites):  # the goal markers are drawn: keep where they go in view
            rng = np.random.default_rng(0)  # a throwaway generator: env._rng is untouched
            goals = np.concatenate([self.task_def.sample_goal(self, rng) for _ in range(16)])
            # A marker's bounding radius: a sphere's size is its radius, a pad's its half sides.
            radius = np.linalg.norm(m.site_size[self._target_sites], axis=1).max()
            points.append(goals)
            radii.append(np.full(len(goals), radius))
        pose = overview_camera(np.concatenate(points), np.concatenate(radii))
        self._set_camera_pose(OVERVIEW_CAMERA, pose)
        if self.backend == "fetch":
            self.xml = construction_scene_xml(
                self.num_objects, targets=targets, assets=fetch_assets(), overview=pose
            )
        else:
            self.xml = simple_scene_xml(self.num_objects, targets=targets, overview=pose)

    @property
    def num_blocks(self) -> int:
        """The number of blocks (the constructor's ``num_blocks``; also ``num_objects``)."""
        return self.num_objects

    @property
    def goal(self) -> np.ndarray | None:
        """The current goals ``[N, 3]`` (a copy), or ``None`` without a goal."""
        return None if self._goal is None else self._goal.copy()

    # ------------------------------------------------------------------ hooks
    def _reset_simulation(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_setState(m, d, self._initial_state, _STATE_SPEC)
        gripper_xy = self.initial_gripper_pos[:2]
        min_sep = self.task_def.block_spacing
        placed: list[np.ndarray] = []
        for adr in self._object_qpos:
            for _ in range(100_000):
                xy = gripper_xy + self._rng.uniform(-OBJ_RANGE, OBJ_RANGE, size=2)
                if np.linalg.norm(xy - gripper_xy) >= 0.1 and all(
                    np.linalg.norm(xy - p) >= min_sep for p in placed
                ):
                    break
            else:  # pragma: no cover - unreachable for N <= 8
                raise RuntimeError("could not place the blocks without overlap")
            placed.append(xy)
            d.qpos[adr : adr + 2] = xy
            d.qpos[adr + 2] = self.height_offset
        mujoco.mj_forward(m, d)
        self._sample_goal()
        if len(self._target_sites):
            m.site_pos[self._target_sites] = self._goal
            if self.task_def.goal_marker == "pad":  # flat on the table
                m.site_pos[self._target_sites, 2] = TABLE_HEIGHT + 5e-4
            mujoco.mj_kinematics(m, d)

    def _simulate(self, action: np.ndarray) -> None:
        m, d = self.model, self.data
        body = self._welded_body
        target = d.xpos[body] + action[:3] * ACTION_SCALE
        if self.backend == "simple":
            target = self._clip_to_reach(target)
        d.mocap_pos[self._mocap_id] = target
        d.mocap_quat[self._mocap_id] = d.xquat[body] + (1.0, 0.0, 1.0, 0.0)
        d.ctrl[:] = np.clip(
            d.qpos[self._actuator_qpos] + action[3], self._ctrl_low, self._ctrl_high
        )
        mujoco.mj_step(m, d, nstep=self.n_substeps)
        mujoco.mj_forward(m, d)

    @staticmethod
    def _clip_to_reach(target: np.ndarray) -> np.ndarray:
        """Keep a simple-backend mocap target inside Fetch's approximate workspace."""
        centre = np.asarray(SHOULDER_POS)
        offset = target - centre
        dist = float(np.linalg.norm(offset))
        if dist > SIMPLE_REACH_RADIUS:
            target = centre + offset * (SIMPLE_REACH_RADIUS / dist)
        target[2] = max(target[2], TABLE_HEIGHT)
        return target

    def _observation(self) -> dict[str, np.ndarray]:
        d = self.data
        dt = self.dt
        agent = np.empty(10)
        agent[0:3] = d.site_xpos[self._grip_site]
        agent[3:5] = d.qpos[self._finger_qpos]
        agent[5:8] = self._velocity(mujoco.mjtObj.mjOBJ_SITE, self._grip_site)[3:6] * dt
        agent[8:10] = d.qvel[self._finger_dof] * dt
        objects = np.empty((self.num_objects, 12))
        objects[:, 0:3] = d.site_xpos[self._object_sites]
        objects[:, 3:6] = mat2euler(d.site_xmat[self._object_sites].reshape(-1, 3, 3))
        for i, site in enumerate(self._object_sites):
            vel = self._velocity(mujoco.mjtObj.mjOBJ_SITE, site)
            objects[i, 6:9] = vel[3:6] * dt
            objects[i, 9:12] = vel[0:3] * dt
        out = {"agent": agent, "objects": objects}
        if self.goal_dim:
            out["goal"] = self._goal
        return out
