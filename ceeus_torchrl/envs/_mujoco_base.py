"""Shared machinery of the object-centric MuJoCo environments.

:class:`ObjectCentricMujocoEnv` holds what PLAYGROUND and CONSTRUCTION have in
common: the object-centric ``Composite`` specs, action validation, fixed-length
episodes, seeding with the env's own generator and headless rendering. A
subclass builds its MuJoCo model and implements four small hooks.
"""

from __future__ import annotations

import abc
import copy

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from ceeus_torchrl.keys import SUCCESS
from ceeus_torchrl.tasks import Task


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
    state context of the state before the step (e.g. Stacking's "next block"),
    and, for tasks with ``sustained_success``, reports success only once it
    has held on more than ``stable_steps`` consecutive steps.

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
        reward_form: one of ``task.reward_forms``.
        success_form: one of ``task.success_forms``.
        stable_steps: for sustained-success tasks, the consecutive steps
            success must have held for (the original's ``stable_T`` = 5).
    """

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
        reward_form: str = "paper",
        success_form: str = "paper",
        stable_steps: int = 5,
    ) -> None:
        name = type(self).__name__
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
        if int(stable_steps) < 0:
            raise ValueError(f"{name}: stable_steps must be >= 0, got {stable_steps}")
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
        self.stable_steps = int(stable_steps)
        self.stable_count = 0
        self._task_constants: dict = {}
        self._task_context: dict = {}
        self._goal: np.ndarray | None = None
        self.num_objects = int(num_objects)
        self.max_episode_steps = int(max_episode_steps)
        self._rng = np.random.default_rng(seed)
        self.last_reset_rng_state: dict | None = None
        self._elapsed_steps = 0
        self._renderer: mujoco.Renderer | None = None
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
        next step's, e.g. Stacking's "next block to stack") and zeroes
        :attr:`stable_count`. Reset calls it; call it yourself after writing a
        state into ``env.data``.
        """
        self.stable_count = 0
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
        if task.sustained_success:
            self.stable_count = self.stable_count + 1 if success >= 1.0 else 0
            success = 1.0 if self.stable_count > self.stable_steps else 0.0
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
        return td, tensors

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
        if self.goal_dim and not self.task_def.sustained_success:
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

    # -------------------------------------------------------------- rendering
    def render(
        self, height: int = 240, width: int = 320, camera: int | str = -1
    ) -> np.ndarray:
        """Render the current state offscreen with MuJoCo's own renderer.

        Works headless: set ``MUJOCO_GL=egl`` (Mesa's software EGL needs no
        GPU) or ``MUJOCO_GL=osmesa`` with Debian's ``libosmesa6``.

        Args:
            height: image height in pixels.
            width: image width in pixels.
            camera: camera name or id; ``-1`` is the free camera.

        Returns:
            A ``uint8`` array of shape ``[height, width, 3]``.
        """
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

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)
