"""CONSTRUCTION: the Fetch robot and 1 to 8 blocks on a table (CEE-US).

The scene follows ``environments.md`` §2 (CEE-US ``fpp_construction``): the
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

import math

import mujoco
import numpy as np
import torch

from ceeus_torchrl.envs._mujoco_base import ObjectCentricMujocoEnv
from ceeus_torchrl.envs.fetch_assets import (
    TABLE_HEIGHT,
    apply_mujoco2_semantics,
    construction_scene_xml,
    fetch_assets,
    simple_scene_xml,
)
from ceeus_torchrl.rewards.construction import (
    FLIP_EVAL_THRESHOLD,
    FLIP_SHAPING,
    FLIP_THRESHOLD,
    PICK_AND_PLACE_EVAL_THRESHOLD,
    PICK_AND_PLACE_THRESHOLD,
    STACK_SHAPING,
    STACK_THRESHOLD,
    THROW_DENSE_SCALE,
    THROW_THRESHOLD,
    flip_reward,
    flip_success,
    num_solved_blocks,
    pick_and_place_reward,
    pick_and_place_success,
    stack_reward,
    stack_success,
    throw_reward,
    throw_success,
)

__all__ = [
    "DEFAULT_EPISODE_STEPS",
    "MAX_BLOCKS",
    "TASKS",
    "ConstructionEnv",
    "mat2euler",
]

TASKS: tuple[str, ...] = (
    "free_play",
    "stack",
    "multitower",
    "pick_and_place",
    "throw",
    "flip",
)
DEFAULT_EPISODE_STEPS: dict[str, int] = {
    "free_play": 100,
    "stack": 600,
    "multitower": 600,
    "pick_and_place": 400,
    "throw": 200,
    "flip": 500,
}
MAX_BLOCKS = 8
REWARD_FORMS: tuple[str, ...] = ("paper", "original")
BACKENDS: tuple[str, ...] = ("fetch", "simple")

N_SUBSTEPS = 20
ACTION_SCALE = 0.05
OBJ_RANGE = 0.15
TARGET_RANGE = 0.15
GRIPPER_EXTRA_HEIGHT = 0.2
ROBOT_BASE_XY = (0.69189994, 0.74409998)
MANIPULABILITY_RADIUS = 0.8531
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


class ConstructionEnv(ObjectCentricMujocoEnv):
    """The CEE-US CONSTRUCTION environment (Fetch + blocks) as a TorchRL env.

    Tasks (goal sampling as ``environments.md`` §2.7, all with the env's own
    seeded generator):

    * ``"free_play"``: no goal, reward 0, success 0 (100 steps);
    * ``"stack"``: one tower (600 steps);
    * ``"multitower"``: 1 tower for N < 3, 2 for 3 <= N <= 5, else 3; N = 4 gives
      the paper's "2+2" (600 steps);
    * ``"pick_and_place"``: the last block's goal is in the air with
      probability 0.5 (400 steps);
    * ``"throw"``: goal sites 0.16-0.20 m beyond the manipulability radius (200 steps);
    * ``"flip"``: +90 deg about x for every block (500 steps).

    The reward is the task reward of Eqs. S3-S8
    (:mod:`ceeus_torchrl.rewards.construction`, the same functions a planner
    uses on imagined states) evaluated at the new state. For stacking, the
    "next block to stack" is the number of blocks solved at the state *before*
    the step (the planner's current real state). ``("next", "success")`` is the
    solved fraction at the new state with the evaluation thresholds
    (Pick & Place 0.05 m, Throwing the 0.2 x 0.2 site, Flipping 0.087 rad). For
    ``stack`` / ``multitower`` it is binary: 1.0 once all blocks have been
    within 0.02 m of their goals on more than ``stable_steps`` consecutive steps
    (the count includes the current step; ``stable_steps=0`` gives the
    instantaneous check), else 0.0. The count is :attr:`stable_count`.

    Args:
        num_blocks: number of blocks, 1 to 8.
        task: one of :data:`TASKS`.
        seed: seed of the env's own generator (``None``: random).
        max_episode_steps: episode length; ``None`` takes the task's default.
        reward_form: ``"paper"`` (Eqs. S3-S8) or ``"original"`` (the original
            planning costs, negated; only Throwing differs, method.md D16).
        stable_steps: stacking success needs all blocks in place on more than
            this many consecutive steps (the original's ``stable_T`` = 5).
        disable_base_contacts: remove the meaningless robot-base/table contacts.
        backend: ``"fetch"`` (the gymnasium-robotics Fetch robot) or
            ``"simple"`` (a dependency-free mocap gripper with Fetch's finger
            parameters and the same names, environments.md §4.1; no arm, so
            the mocap target is clipped to a sphere of
            :data:`SIMPLE_REACH_RADIUS` around Fetch's shoulder and to z >= 0.4;
            no arm-link collisions; a box palm). Same observation and action.
        device: device of the returned tensors.

    Attributes:
        initial_gripper_pos: grip-site position after the one-time setup (the
            original's ``initial_gripper_xpos``; the reset gripper position).
        height_offset: z of a block resting on the table (block 0 after the
            setup, about 0.4246).
        stable_count: consecutive steps with all blocks in place (stacking).
        xml: the generated scene MJCF.

    Examples:
        >>> env = ConstructionEnv(num_blocks=2, task="stack", seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "objects", "observation"].shape
        torch.Size([3, 2, 12])
        >>> td["next", "objects", "goal"].shape
        torch.Size([3, 2, 3])
    """

    agent_dim = 10
    object_dim = 12
    static_dim = 0
    goal_dim = 3  # 0 on free-play instances (no goal key)
    action_dim = 4

    def __init__(
        self,
        num_blocks: int = 4,
        task: str = "free_play",
        *,
        seed: int | None = None,
        max_episode_steps: int | None = None,
        reward_form: str = "paper",
        stable_steps: int = 5,
        disable_base_contacts: bool = True,
        backend: str = "fetch",
        device: torch.device | str | None = None,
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
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
        if reward_form not in REWARD_FORMS:
            raise ValueError(
                f"unknown reward_form {reward_form!r}; valid: {', '.join(REWARD_FORMS)}"
            )
        if backend not in BACKENDS:
            raise ValueError(
                f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}"
            )
        if int(stable_steps) < 0:
            raise ValueError(f"stable_steps must be >= 0, got {stable_steps}")
        if max_episode_steps is None:
            max_episode_steps = DEFAULT_EPISODE_STEPS[task]
        super().__init__(
            num_objects=int(num_blocks),
            max_episode_steps=max_episode_steps,
            seed=seed,
            device=device,
        )
        self.task = task
        self.backend = backend
        self.reward_form = reward_form
        self.stable_steps = int(stable_steps)
        self.goal_dim = 0 if task == "free_play" else 3
        self.n_substeps = N_SUBSTEPS
        targets = {"throw": "pad", "flip": "none", "free_play": "none"}.get(
            task, "sphere"
        )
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
        self._goal = np.zeros((self.num_objects, 3))
        self._num_solved = 0
        self.stable_count = 0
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
        self._vel6 = np.zeros(6)

    def _env_setup(self) -> None:
        """One-time setup of gym's ``FetchEnv._env_setup`` (environments.md §2.3)."""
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

    # --------------------------------------------------------------- sampling
    @property
    def goal(self) -> np.ndarray | None:
        """The current goals ``[N, 3]`` (a copy), or ``None`` in free play."""
        return None if self.task == "free_play" else self._goal.copy()

    def _uniform(self, size: int) -> np.ndarray:
        return self._rng.uniform(-TARGET_RANGE, TARGET_RANGE, size=size)

    def _sample_goal(self) -> np.ndarray:
        n = self.num_objects
        g0 = self.initial_gripper_pos
        h = self.height_offset
        goals = np.zeros((n, 3))
        if self.task == "stack":
            base = g0 + self._uniform(3) + np.array([-0.05, 0.0, 0.0])
            goals[:, :2] = base[:2]
            goals[:, 2] = h + 0.05 * np.arange(n)
        elif self.task == "multitower":
            towers = 1 if n < 3 else (2 if n <= 5 else 3)
            bases: list[np.ndarray] = []
            for _ in range(towers):
                xy = g0[:2] + self._uniform(2)
                while not all(np.linalg.norm(xy - b) >= 0.06 for b in bases):
                    xy = g0[:2] + self._uniform(2)
                bases.append(xy)
            heights = [h] * towers
            for i in range(n):
                t = i % towers
                goals[i, :2] = bases[t]
                goals[i, 2] = heights[t]
                heights[t] += 0.05
        elif self.task == "pick_and_place":
            first = g0 + self._uniform(3) + np.array([-0.05, 0.0, 0.0])
            first[2] = h
            if self._rng.uniform() < 0.5:
                first[2] += self._rng.uniform(0.1, 0.45)
            goals[0] = first
            for i in range(1, n):
                xy = g0[:2] + self._uniform(2)
                while not all(
                    np.linalg.norm(xy - goals[j, :2]) > 0.071 for j in range(i)
                ):
                    xy = g0[:2] + self._uniform(2)
                goals[i] = (xy[0], xy[1], h)
            goals[[0, -1]] = goals[[-1, 0]]
        elif self.task == "throw":
            phi = np.linspace(math.radians(50.0), math.radians(130.0), n)
            self._rng.shuffle(phi)
            radius = MANIPULABILITY_RADIUS + self._rng.uniform(0.16, 0.20, size=n)
            goals[:, 0] = ROBOT_BASE_XY[0] + radius * np.sin(phi)
            goals[:, 1] = ROBOT_BASE_XY[1] + radius * np.cos(phi)
            goals[:, 2] = h
        elif self.task == "flip":
            goals[:, 0] = math.pi / 2
        return goals

    # ------------------------------------------------------------------ hooks
    def _reset_simulation(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_setState(m, d, self._initial_state, _STATE_SPEC)
        gripper_xy = self.initial_gripper_pos[:2]
        min_sep = 0.08 if self.task == "throw" else 0.06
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
        self._goal = self._sample_goal()
        if len(self._target_sites):
            m.site_pos[self._target_sites] = self._goal
            if self.task == "throw":
                m.site_pos[self._target_sites, 2] = 0.4 + 5e-4
            mujoco.mj_kinematics(m, d)
        self.sync_task_state()

    def sync_task_state(self) -> None:
        """Recompute the stacking bookkeeping from the current simulator state.

        Sets the number of blocks solved (the next step's "next block to stack")
        and zeroes :attr:`stable_count`. Reset calls it; call it yourself after
        writing a state into ``env.data``.
        """
        self.stable_count = 0
        self._num_solved = 0
        if self.task in ("stack", "multitower"):
            obs = self._observation()
            self._num_solved = int(
                num_solved_blocks(
                    torch.as_tensor(obs["objects"]),
                    torch.as_tensor(obs["goal"]),
                    STACK_THRESHOLD,
                )
            )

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

    def _site_velocity(self, site: int) -> np.ndarray:
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, int(site), self._vel6, 0
        )
        return self._vel6

    def _observation(self) -> dict[str, np.ndarray]:
        d = self.data
        dt = self.dt
        agent = np.empty(10)
        agent[0:3] = d.site_xpos[self._grip_site]
        agent[3:5] = d.qpos[self._finger_qpos]
        agent[5:8] = self._site_velocity(self._grip_site)[3:6] * dt
        agent[8:10] = d.qvel[self._finger_dof] * dt
        objects = np.empty((self.num_objects, 12))
        objects[:, 0:3] = d.site_xpos[self._object_sites]
        objects[:, 3:6] = mat2euler(d.site_xmat[self._object_sites].reshape(-1, 3, 3))
        for i, site in enumerate(self._object_sites):
            vel = self._site_velocity(site)
            objects[i, 6:9] = vel[3:6] * dt
            objects[i, 9:12] = vel[0:3] * dt
        out = {"agent": agent, "objects": objects}
        if self.goal_dim:
            out["goal"] = self._goal
        return out

    def _reward_and_success(self, obs: dict[str, torch.Tensor]) -> tuple[float, float]:
        task = self.task
        if task == "free_play":
            return 0.0, 0.0
        agent, objects, goal = obs["agent"], obs["objects"], obs["goal"]
        if task in ("stack", "multitower"):
            reward = stack_reward(
                agent,
                objects,
                goal,
                self._num_solved,
                threshold=STACK_THRESHOLD,
                shaping=STACK_SHAPING,
            )
            self._num_solved = int(num_solved_blocks(objects, goal, STACK_THRESHOLD))
            all_in_place = bool(stack_success(objects, goal, STACK_THRESHOLD))
            self.stable_count = self.stable_count + 1 if all_in_place else 0
            success = 1.0 if self.stable_count > self.stable_steps else 0.0
            return float(reward), success
        if task == "pick_and_place":
            reward = pick_and_place_reward(
                objects, goal, threshold=PICK_AND_PLACE_THRESHOLD
            )
            success = pick_and_place_success(
                objects, goal, PICK_AND_PLACE_EVAL_THRESHOLD
            )
        elif task == "throw":
            reward = throw_reward(
                objects,
                goal,
                threshold=THROW_THRESHOLD,
                dense_scale=THROW_DENSE_SCALE,
                form=self.reward_form,
                height_threshold=self.height_offset,
            )
            success = throw_success(objects, goal, THROW_THRESHOLD)
        else:  # flip
            reward = flip_reward(
                agent,
                objects,
                goal,
                torch.as_tensor(self.initial_gripper_pos, dtype=agent.dtype),
                threshold=FLIP_THRESHOLD,
                shaping=FLIP_SHAPING,
            )
            success = flip_success(objects, goal, FLIP_EVAL_THRESHOLD)
        return float(reward), float(success)
