"""Shared machinery of the object-centric MuJoCo environments.

:class:`ObjectCentricMujocoEnv` holds what PLAYGROUND, CONSTRUCTION and ROBODESK
have in common: the object-centric ``Composite`` specs, action validation, fixed-length
episodes, seeding with the env's own generator and headless rendering. A
subclass builds its MuJoCo model and implements four small hooks.

:func:`framing_camera` computes the pose of a fixed camera that keeps given
world points in view; every env uses it for its ``"overview"`` camera, the
default camera of :meth:`ObjectCentricMujocoEnv.render`.
"""

from __future__ import annotations

import abc
import copy
import math
from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from ceeus_torchrl.keys import SIM_STATE, SUCCESS
from ceeus_torchrl.tasks import Task

OVERVIEW_CAMERA = "overview"
"""Name of each env's fixed camera that frames the scene (:func:`framing_camera`),
the default camera of :meth:`ObjectCentricMujocoEnv.render`."""

RENDER_SIZE: tuple[int, int] = (480, 640)
"""Default ``(height, width)`` of :meth:`ObjectCentricMujocoEnv.render`: MuJoCo's
default offscreen framebuffer (640 x 480), so no scene has to enlarge it."""


@dataclass(frozen=True)
class CameraPose:
    """Pose of a fixed MuJoCo camera in world coordinates.

    Attributes:
        pos: camera position ``[3]``.
        xyaxes: the camera's x (image right) and y (image up) axes ``[6]``, as
            MJCF's ``xyaxes``; the camera looks along the negative z axis.
        fovy: vertical field of view in degrees.
    """

    pos: np.ndarray
    xyaxes: np.ndarray
    fovy: float

    @property
    def forward(self) -> np.ndarray:
        """Unit viewing direction ``[3]``."""
        right, up = self.xyaxes[:3], self.xyaxes[3:]
        return np.cross(up, right)

    @property
    def quat(self) -> np.ndarray:
        """Orientation as a MuJoCo quaternion ``(w, x, y, z)``."""
        # The columns of the camera frame in world coordinates: x, y and z = -forward.
        mat = np.column_stack([self.xyaxes[:3], self.xyaxes[3:], -self.forward])
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, mat.reshape(-1))
        return quat

    def project(self, points: np.ndarray, aspect: float) -> np.ndarray:
        """Image coordinates ``[..., 2]`` of world points, in [-1, 1] inside the frame.

        ``(-1, -1)`` is the bottom-left corner and ``(1, 1)`` the top-right of an
        image whose width is ``aspect`` times its height (points behind the
        camera give meaningless values).
        """
        rel = np.asarray(points, dtype=np.float64) - self.pos
        depth = rel @ self.forward
        tan_y = math.tan(math.radians(self.fovy) / 2.0)
        u = (rel @ self.xyaxes[:3]) / (depth * tan_y * aspect)
        v = (rel @ self.xyaxes[3:]) / (depth * tan_y)
        return np.stack([u, v], axis=-1)

    def mjcf(self, name: str) -> str:
        """The ``<camera>`` element of this pose."""
        pos = " ".join(f"{v:.5f}" for v in self.pos)
        axes = " ".join(f"{v:.5f}" for v in self.xyaxes)
        return f'<camera name="{name}" pos="{pos}" xyaxes="{axes}" fovy="{self.fovy:g}"/>'


def framing_camera(
    points: np.ndarray,
    radii: np.ndarray | float = 0.0,
    *,
    azimuth: float,
    elevation: float,
    fovy: float = 45.0,
    aspect: float = RENDER_SIZE[1] / RENDER_SIZE[0],
    margin: float = 0.05,
) -> CameraPose:
    """The closest camera, looking from a given direction, that sees all ``points``.

    The viewing direction follows ``mujoco.MjvCamera``: ``azimuth`` (degrees,
    about +z from +x) and ``elevation`` (degrees, negative looks down). The
    camera is centred on the image of the points and moved as close as
    possible while every point, with a ball of its radius around it, stays
    inside the frame less ``margin`` of the half-frame on each side.

    Args:
        points: ``[K, 3]`` world points that must be in view.
        radii: ``[K]`` (or one) radius of the ball around each point that must be
            in view too (e.g. a geom's bounding sphere); 0: just the points.
        azimuth: heading of the viewing direction in degrees.
        elevation: pitch of the viewing direction in degrees, in (-90, 90).
        fovy: vertical field of view in degrees.
        aspect: width / height of the images the camera renders.
        margin: fraction of the half-frame kept free on each side.

    Returns:
        The camera pose.

    Examples:
        A 2 x 1 m rectangle seen from behind and above fills the frame's
        width less the margin, centred:

        >>> corners = np.array([[x, y, 0.0] for x in (-1, 1) for y in (-0.5, 0.5)])
        >>> pose = framing_camera(corners, azimuth=90.0, elevation=-60.0)
        >>> u, v = pose.project(corners, aspect=4 / 3).T
        >>> round(float(u.min()), 3), round(float(u.max()), 3)
        (-0.95, 0.95)
        >>> round(float(v.min() + v.max()), 3)  # centred vertically too
        0.0
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), points.shape[:1])
    if not -90.0 < elevation < 90.0:
        raise ValueError(f"elevation must be in (-90, 90) degrees, got {elevation}")
    az, el = math.radians(azimuth), math.radians(elevation)
    forward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    right = np.array([math.sin(az), -math.cos(az), 0.0])  # forward x world-up, normalised
    up = np.cross(right, forward)
    tan_y = math.tan(math.radians(fovy) / 2.0) * (1.0 - margin)
    tan_x = tan_y * aspect
    # A ball stays inside the plane x = tan * depth when its centre is ``r`` away
    # from it, i.e. when x + r * sqrt(1 + tan^2) <= tan * depth.
    reach_x = radii * math.sqrt(1.0 + tan_x**2)
    reach_y = radii * math.sqrt(1.0 + tan_y**2)

    def image_extent(target: np.ndarray, d: float) -> tuple[np.ndarray, ...]:
        rel = points - (target - d * forward)
        depth = rel @ forward
        x, y = rel @ right, rel @ up
        return ((x - reach_x) / (depth * tan_x), (x + reach_x) / (depth * tan_x),
                (y - reach_y) / (depth * tan_y), (y + reach_y) / (depth * tan_y))

    def distance(target: np.ndarray) -> float:
        # With the camera at target - d * forward a point at offset (x, y, z)
        # from the target has depth d + z; solve the in-view condition for d.
        rel = points - target
        x, y, z = rel @ right, rel @ up, rel @ forward
        need_x = (np.abs(x) + reach_x) / tan_x - z
        need_y = (np.abs(y) + reach_y) / tan_y - z
        return float(max(need_x.max(), need_y.max()))

    # Perspective makes the near side look larger: shift the target until the
    # image is centred (a few fixed-point steps are plenty).
    target = (points.min(axis=0) + points.max(axis=0)) / 2.0
    for _ in range(8):
        d = distance(target)
        u_lo, u_hi, v_lo, v_hi = image_extent(target, d)
        shift = (u_lo.min() + u_hi.max()) * tan_x * right + (v_lo.min() + v_hi.max()) * tan_y * up
        target = target + shift * d / 2.0
    d = distance(target)
    return CameraPose(pos=target - d * forward, xyaxes=np.concatenate([right, up]), fovy=float(fovy))


class ObjectCentricMujocoEnv(EnvBase, abc.ABC):
    """Base class of a MuJoCo env with object-centric TensorDict keys.

    The observation spec is ``("agent", "observation")`` of shape
    ``[agent_dim]`` and a sub-``Composite`` ``"objects"`` of shape ``[N]``
    holding ``"observation"`` ``[N, object_dim]``, and where present
    ``"static"`` ``[N, static_dim]`` and ``"goal"`` ``[N, goal_dim]``, plus
    ``"success"`` ``[1]``. Episodes have a fixed length and end with
    ``truncated=True``; no task terminates early.

    The task (a :class:`~ceeus_torchrl.tasks.Task` of the registry) supplies
    the goal sampler, the reward and the success; this class evaluates them
    at every step on the real state, with the task's set-up constants and the
    state context of the state before the step (e.g. Stacking's "next block").
    The success is the step's own; how long it must hold for an episode to
    count is the scoring's business (:func:`~ceeus_torchrl.metrics.episode_score`).

    Subclasses set ``agent_dim``, ``object_dim``, ``static_dim`` and
    ``action_dim``, build ``self.model`` / ``self.data`` before calling
    :meth:`_make_specs`, implement :meth:`_reset_simulation` (which calls
    :meth:`_sample_goal` once the objects are placed), :meth:`_simulate` and
    :meth:`_observation`.

    Args:
        num_objects: number of objects (nodes of the object graph).
        task: the task.
        max_episode_steps: steps after which ``truncated`` (and ``done``) is
            set; ``None`` takes the task's length for ``num_objects``.
        seed: seed of the env's own generator; ``None`` draws a random one.
        device: device of the returned tensors.
        reward_form: one of ``task.reward_forms``; ``None``: the task's
            ``published_reward_form`` (the original code's where the task has one),
            as the recipes use.
        success_form: one of ``task.success_forms``; ``None``: the task's
            ``published_success_form``.
        observe_sim_state: add the simulator's full state (``"sim_state"``,
            :data:`~ceeus_torchrl.keys.SIM_STATE`) to every observation, for
            planning with the simulator itself as the world model
            (:class:`~ceeus_torchrl.envs.GroundTruthModelEnv`).
    """

    SIM_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
    """What ``"sim_state"`` holds: everything ``mj_step`` reads (time, qpos, qvel,
    act, solver warm start, controls, mocap poses, ...), so that a step from a
    restored state equals the step of the env it was read from."""

    batch_locked = True
    agent_dim: int
    object_dim: int
    static_dim: int = 0
    action_dim: int

    def __init__(
        self,
        *,
        num_objects: int,
        task: Task,
        max_episode_steps: int | None = None,
        seed: int | None = None,
        device: torch.device | str | None = None,
        reward_form: str | None = None,
        success_form: str | None = None,
        observe_sim_state: bool = False,
    ) -> None:
        name = type(self).__name__
        # The forms behind the published numbers, as the recipes play them, unless given.
        reward_form = task.published_reward_form if reward_form is None else reward_form
        success_form = task.published_success_form if success_form is None else success_form
        if reward_form not in task.reward_forms:
            raise ValueError(
                f"{name}: unknown reward_form {reward_form!r} for {task.name}; "
                f"valid: {', '.join(task.reward_forms)}"
            )
        if success_form not in task.success_forms:
            raise ValueError(
                f"{name}: unknown success_form {success_form!r} for {task.name}; "
                f"valid: {', '.join(task.success_forms)}"
            )
        if max_episode_steps is None:
            max_episode_steps = task.episode_length(int(num_objects))
        if int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        super().__init__(device=device, batch_size=())
        self.task_def = task
        self.task = task.name
        self.goal_dim = task.goal_dim
        self.reward_form = reward_form
        self.success_form = success_form
        self.observe_sim_state = bool(observe_sim_state)
        self._task_constants: dict = {}
        self._task_context: dict = {}
        self._goal: np.ndarray | None = None
        self.num_objects = int(num_objects)
        self.max_episode_steps = int(max_episode_steps)
        self._rng = np.random.default_rng(seed)
        self.last_reset_rng_state: dict | None = None
        self._elapsed_steps = 0
        self._renderer: mujoco.Renderer | None = None
        self._velocity_buffer = np.zeros(6)
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ hooks
    @abc.abstractmethod
    def _reset_simulation(self) -> None:
        """Draw a new initial state (and goal) with ``self._rng``."""

    @abc.abstractmethod
    def _simulate(self, action: np.ndarray) -> None:
        """Apply a validated, clipped action and advance one env step."""

    @abc.abstractmethod
    def _observation(self) -> dict[str, np.ndarray]:
        """Return ``agent``, ``objects`` and optionally ``static`` / ``goal`` arrays."""

    # ------------------------------------------------------------------ task
    def _sample_goal(self) -> None:
        """Draw the episode's goals from the task (call once the objects are placed)."""
        goal = self.task_def.sample_goal(self, self._rng)
        self._goal = None if goal is None else np.asarray(goal, dtype=np.float64)


    def sync_task_state(self) -> None:
        """Recompute the task's bookkeeping from the current simulator state.

        Refreshes the task's set-up constants and its state context (the
        next step's, e.g. Stacking's "next block to stack"). Reset calls it; call
        it yourself after writing a state into ``env.data``.
        """
        self._task_constants = self.task_def.constants(self)
        obs = self._observation_tensors()
        self._task_context = self.task_def.state_context(
            obs["agent"], obs["objects"], obs.get("goal")
        )

    def _reward_and_success(self, obs: dict[str, torch.Tensor]) -> tuple[float, float]:
        """The task reward and the solved fraction at the new state."""
        task = self.task_def
        agent, objects, goal = obs["agent"], obs["objects"], obs.get("goal")
        reward = task.reward(
            agent, objects, goal, form=self.reward_form,
            **self._task_constants, **self._task_context,
        )
        success = float(task.success(agent, objects, goal, form=self.success_form))
        self._task_context = task.state_context(agent, objects, goal)
        return float(reward), success

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n = self.num_objects
        objects = {"observation": Unbounded((n, self.object_dim), dtype=torch.float32)}
        if self.static_dim:
            objects["static"] = Unbounded((n, self.static_dim), dtype=torch.float32)
        if self.goal_dim:
            objects["goal"] = Unbounded((n, self.goal_dim), dtype=torch.float32)
        self.observation_spec = Composite(
            agent=Composite(observation=Unbounded((self.agent_dim,), dtype=torch.float32)),
            objects=Composite(objects, shape=(n,)),
            success=Bounded(0.0, 1.0, (1,), dtype=torch.float32),
        )
        if self.observe_sim_state:
            self.observation_spec[SIM_STATE] = Unbounded(
                (self.sim_state_size,), dtype=torch.float64
            )
        self.action_spec = Bounded(-1.0, 1.0, (self.action_dim,), dtype=torch.float32)
        self.reward_spec = Unbounded((1,), dtype=torch.float32)
        self.done_spec = Composite(
            done=Bounded(0, 1, (1,), dtype=torch.bool),
            terminated=Bounded(0, 1, (1,), dtype=torch.bool),
            truncated=Bounded(0, 1, (1,), dtype=torch.bool),
        )

    # ------------------------------------------------------------- EnvBase API
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def rng_state(self) -> dict:
        """The state of the env's own generator (plain ints and strings)."""
        return copy.deepcopy(self._rng.bit_generator.state)

    def set_rng_state(self, state: dict) -> None:
        """Restore a state from :meth:`rng_state` or :attr:`last_reset_rng_state`."""
        self._rng.bit_generator.state = copy.deepcopy(state)

    def _observation_tensors(self) -> dict[str, torch.Tensor]:
        """:meth:`_observation` as float32 tensors on the env's device."""
        return {
            k: torch.as_tensor(np.asarray(v, dtype=np.float32), device=self.device)
            for k, v in self._observation().items()
        }

    def _observation_td(self) -> tuple[TensorDict, dict[str, torch.Tensor]]:
        tensors = self._observation_tensors()
        objects = {"observation": tensors["objects"]}
        for key in ("static", "goal"):
            if key in tensors:
                objects[key] = tensors[key]
        td = TensorDict(
            {
                "agent": TensorDict({"observation": tensors["agent"]}, []),
                "objects": TensorDict(objects, [self.num_objects]),
            },
            batch_size=[],
            device=self.device,
        )
        if self.observe_sim_state:
            td.set(SIM_STATE, torch.as_tensor(self.get_sim_state(), device=self.device))
        return td, tensors

    # ------------------------------------------------------- simulator state
    @property
    def sim_state_size(self) -> int:
        """Length of :meth:`get_sim_state`'s vector."""
        return int(mujoco.mj_stateSize(self.model, self.SIM_STATE_SPEC))

    def get_sim_state(self) -> np.ndarray:
        """The simulator's full state (:attr:`SIM_STATE_SPEC`), float64 ``[S]``."""
        state = np.empty(self.sim_state_size)
        mujoco.mj_getState(self.model, self.data, state, self.SIM_STATE_SPEC)
        return state

    def set_sim_state(self, state: np.ndarray) -> None:
        """Write a state of :meth:`get_sim_state` into the simulator.

        Recomputes the derived quantities (``mj_forward``: positions, velocities
        of sites and bodies), which the next step and observation read. Only the
        simulator changes: call :meth:`sync_task_state` for the task's bookkeeping.
        """
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.sim_state_size,):
            raise ValueError(
                f"{type(self).__name__}.set_sim_state: expected a state of shape "
                f"({self.sim_state_size},), got {state.shape}"
            )
        mujoco.mj_setState(self.model, self.data, state, self.SIM_STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)

    def physics_twin(self) -> ObjectCentricMujocoEnv:
        """A copy that shares this env's model and steps its own ``MjData``.

        Its :meth:`_simulate` and :meth:`_observation` are this env's code on
        its own data, so states written with :meth:`set_sim_state` advance
        exactly as this env would advance them, and this env is left alone.
        """
        twin = copy.copy(self)
        twin.data = mujoco.MjData(self.model)
        twin._velocity_buffer = np.zeros(6)
        twin._renderer = None
        return twin

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # Restoring this state and resetting again reproduces the latest reset
        # exactly: an exact resume needs it, since collectors reset eagerly.
        self.last_reset_rng_state = self.rng_state()
        self._reset_simulation()
        self.sync_task_state()
        self._elapsed_steps = 0
        td, tensors = self._observation_td()
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        success = torch.zeros(1, device=self.device)
        if self.goal_dim:
            # The initial state may already be (partly) solved.
            success = self.task_def.success(
                tensors["agent"], tensors["objects"], tensors["goal"], form=self.success_form
            ).reshape(1)
        td.set(SUCCESS, success)
        td.set("done", false.clone())
        td.set("terminated", false.clone())
        td.set("truncated", false.clone())
        return td

    def _validated_action(self, tensordict: TensorDictBase) -> np.ndarray:
        action = tensordict.get("action", None)
        if action is None:
            raise KeyError(f"{type(self).__name__}.step: the input has no 'action' entry")
        if tuple(action.shape) != (self.action_dim,):
            raise ValueError(
                f"{type(self).__name__}.step: action must have shape ({self.action_dim},), "
                f"got {tuple(action.shape)}"
            )
        action = action.detach().to("cpu", torch.float64).numpy()
        if not np.isfinite(action).all():
            raise ValueError(
                f"{type(self).__name__}.step: action contains NaN or inf: {action.tolist()}"
            )
        return np.clip(action, -1.0, 1.0)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._simulate(self._validated_action(tensordict))
        self._elapsed_steps += 1
        td, tensors = self._observation_td()
        reward, success = self._reward_and_success(tensors)
        truncated = self._elapsed_steps >= self.max_episode_steps
        td.set("reward", torch.tensor([reward], dtype=torch.float32, device=self.device))
        td.set(SUCCESS, torch.tensor([success], dtype=torch.float32, device=self.device))
        td.set("done", torch.tensor([truncated], device=self.device))
        td.set("terminated", torch.zeros(1, dtype=torch.bool, device=self.device))
        td.set("truncated", torch.tensor([truncated], device=self.device))
        return td

    def _velocity(self, objtype: mujoco.mjtObj, obj_id: int) -> np.ndarray:
        """(angular, linear) velocity ``[6]`` of a site or body, world coordinates.

        The returned buffer is reused by the next call: copy what you keep.
        """
        mujoco.mj_objectVelocity(
            self.model, self.data, objtype, int(obj_id), self._velocity_buffer, 0
        )
        return self._velocity_buffer

    # -------------------------------------------------------------- rendering
    render_camera: int | str = -1
    """Camera that :meth:`render` uses by default (name or id; ``-1``: MuJoCo's free camera)."""

    render_size: tuple[int, int] = RENDER_SIZE
    """Default ``(height, width)`` of :meth:`render`."""

    def render(
        self,
        height: int | None = None,
        width: int | None = None,
        camera: int | str | mujoco.MjvCamera | None = None,
    ) -> np.ndarray:
        """Render the current state offscreen with MuJoCo's own renderer.

        Works headless: set ``MUJOCO_GL=egl`` (Mesa's software EGL needs no
        GPU) or ``MUJOCO_GL=osmesa`` with Debian's ``libosmesa6``.

        Args:
            height: image height in pixels; ``None``: ``render_size[0]`` (480).
            width: image width in pixels; ``None``: ``render_size[1]`` (640).
                Both are capped by the model's offscreen framebuffer
                (``<visual><global offwidth offheight>``, 640 x 480 unless the
                scene sets more); MuJoCo raises ``ValueError`` beyond it.
            camera: camera name or id, or a ``mujoco.MjvCamera``; ``-1`` is
                MuJoCo's free camera; ``None``: :attr:`render_camera` (the
                env's ``"overview"`` camera, which frames the scene).

        Returns:
            A ``uint8`` array of shape ``[height, width, 3]``.
        """
        default_height, default_width = self.render_size
        height = default_height if height is None else int(height)
        width = default_width if width is None else int(width)
        camera = self.render_camera if camera is None else camera
        renderer = self._renderer
        if renderer is None or (renderer.height, renderer.width) != (height, width):
            if renderer is not None:
                renderer.close()
            renderer = self._renderer = mujoco.Renderer(self.model, height, width)
        # mj_step leaves the kinematics one substep stale; refresh them (this
        # touches no state that the next step reads).
        mujoco.mj_kinematics(self.model, self.data)
        renderer.update_scene(self.data, camera=camera)
        return renderer.render().copy()

    def _set_camera_pose(self, name: str, pose: CameraPose) -> None:
        """Move the world camera ``name`` of the compiled model to ``pose``."""
        cam = self.model.camera(name)
        cam.pos[:] = pose.pos
        cam.quat[:] = pose.quat
        cam.fovy[:] = pose.fovy

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)
