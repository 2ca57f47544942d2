"""What a task is, and the registry that envs, rewards, metrics and recipes read.

A task is a subclass of :class:`Task` in a file of its own. It declares
everything that defines it: the goal sampler, the reward (one pure torch
function, used by the real env at every step and by
:class:`~ceeus_torchrl.rewards.TaskReward` on imagined states), the success
at one step, how an episode is scored, its default object count and episode
length, and its planner settings (Tables S3/S4) under each profile.
:func:`register_task` adds it to the registry; :func:`get_task` finds it.

State layout (``ceeus_torchrl.keys``): ``agent`` ``[..., d_agent]``,
``objects`` ``[..., N, d_obj]`` and ``goal`` ``[..., N, d_goal]`` (``None``
for tasks without a goal). Reward and success broadcast over any leading
dims, so the same code scores a real step (``[N, d]``), a batch and an
imagined ensemble rollout (``[B, E, N, d]``); they return the leading shape.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np
import torch

if TYPE_CHECKING:  # the planners package imports the envs, which import the tasks

    from ceeus_torchrl.planners.config import ICEMConfig

__all__ = [
    "EpisodeScoring",
    "FreePlayTask",
    "Task",
    "get_task",
    "register_task",
    "task_names",
    "unregister_task",
]

EpisodeScoring = Literal["final", "sustained", "tower", "max"]
"""How an episode is scored (see :func:`ceeus_torchrl.metrics.episode_score`)."""
SCORINGS: tuple[str, ...] = ("final", "sustained", "tower", "max")

ENVS: tuple[str, ...] = ("playground", "construction", "robodesk")


class Task:
    """Base class of a task; subclass it, set the class attributes, override what differs.

    Attributes:
        name: the task's name, unique within its env (``"stack"``).
        env: ``"playground"``, ``"construction"`` or ``"robodesk"``.
        num_objects: the paper's object count for the task.
        episode_steps: the episode length (see :meth:`episode_length`).
        goal_dim: size of the per-object goal, 0 for none (free play).
        scoring: how :func:`~ceeus_torchrl.metrics.episode_score` scores an episode.
        eval_seed: seed of the zero-shot evaluation (the original's, where it set one).
        reward_forms: the accepted ``form`` values of :meth:`reward` (the
            built-in tasks with a goal accept ``"original"`` too: the original
            code's cost, identical to the paper's reward where it does not differ).
        success_forms: the accepted ``form`` values of :meth:`success`.
        planner: the planner settings that differ from :class:`ICEMConfig`'s
            defaults (Table S3) in the paper (Table S4).
        planner_original: where the original code's configs differ from ``planner``.
        goal_marker: CONSTRUCTION only: ``"sphere"``, ``"pad"`` or ``None``.
        block_spacing: CONSTRUCTION only: least distance of blocks at reset (m).

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> task = get_task("construction", "throw")
        >>> task.num_objects, task.episode_length(4), task.planner_config().noise_beta
        (4, 200, 2.0)
    """

    name: ClassVar[str]
    env: ClassVar[str]
    num_objects: ClassVar[int]
    episode_steps: ClassVar[int]
    goal_dim: ClassVar[int] = 0
    scoring: ClassVar[EpisodeScoring] = "final"
    eval_seed: ClassVar[int] = 0
    reward_forms: ClassVar[tuple[str, ...]] = ("paper",)
    success_forms: ClassVar[tuple[str, ...]] = ("paper",)
    planner: ClassVar[Mapping[str, Any]] = {}
    planner_original: ClassVar[Mapping[str, Any]] = {}
    goal_marker: ClassVar[str | None] = None
    block_spacing: ClassVar[float] = 0.06

    # ------------------------------------------------------------ settings
    def episode_length(self, num_objects: int) -> int:
        """Episode length for ``num_objects`` objects (the task's own rule)."""
        return self.episode_steps

    @property
    def published_reward_form(self) -> str:
        """The reward form behind the published numbers: the original code's, where the task has one."""
        return "original" if "original" in self.reward_forms else "paper"

    @property
    def published_success_form(self) -> str:
        """The success form behind the published numbers: the original code's, where the task has one."""
        return "original" if "original" in self.success_forms else "paper"

    def planner_config(self, profile: str = "original", **overrides: Any) -> ICEMConfig:
        """The task's planner settings under ``profile``, with ``overrides`` applied.

        Args:
            profile: ``"original"`` (the default: the original code's configs,
                behind the published numbers; also sets ``ICEMConfig.profile``)
                or ``"paper"`` (Tables S3/S4).
            **overrides: any :class:`ICEMConfig` field.

        Returns:
            The validated config.
        """
        from ceeus_torchrl.planners.config import ICEMConfig

        if profile not in ("paper", "original"):
            raise ValueError(f"unknown profile {profile!r}; valid: 'paper', 'original'")
        values = dict(self.planner)
        if profile == "original":
            values.update(self.planner_original)
        values["profile"] = profile
        values.update(overrides)
        return ICEMConfig(**values)

    def object_types(self, num_objects: int) -> list[str]:
        """PLAYGROUND: the object types of an episode with ``num_objects`` objects.

        The default cycles through cube, light cube, cylinder and pyramid (four
        objects: one of each, the free-play set).
        """
        types = ("cube", "cube_light", "cylinder", "pyramid")
        return [types[i % len(types)] for i in range(num_objects)]

    # ----------------------------------------------------------- the task
    def sample_goal(self, env: Any, rng: np.random.Generator) -> np.ndarray | None:
        """Draw the goals ``[N, goal_dim]`` of a new episode (``None``: no goal).

        Args:
            env: the real env right after its reset placed the objects (its
                set-up attributes, e.g. ``initial_gripper_pos``, are readable).
            rng: the env's own generator; draw only from it.
        """
        return None

    def constants(self, env: Any) -> dict[str, Any]:
        """Fixed inputs of :meth:`reward` taken from the real env's set-up (default none)."""
        return {}

    def state_context(
        self, agent: torch.Tensor, objects: torch.Tensor, goal: torch.Tensor | None
    ) -> dict[str, torch.Tensor]:
        """Inputs of :meth:`reward` taken from the current real state (default none).

        The real env recomputes it after every reset and step, for the next
        step's reward; a planner's reward module computes it once per
        planning call from the state it plans from.
        """
        return {}

    def reward(
        self,
        agent: torch.Tensor,
        objects: torch.Tensor,
        goal: torch.Tensor | None,
        *,
        form: str = "paper",
        **context: Any,
    ) -> torch.Tensor:
        """Reward of each state, shape ``objects.shape[:-2]`` (default 0: free play)."""
        return objects.new_zeros(objects.shape[:-2])

    def success(
        self,
        agent: torch.Tensor,
        objects: torch.Tensor,
        goal: torch.Tensor | None,
        *,
        form: str = "paper",
    ) -> torch.Tensor:
        """Solved fraction at one step, shape ``objects.shape[:-2]`` (default 0)."""
        return objects.new_zeros(objects.shape[:-2])

    @property
    def uses_state_context(self) -> bool:
        """Whether :meth:`reward` needs :meth:`state_context`."""
        return type(self).state_context is not Task.state_context

    def __repr__(self) -> str:
        return f"{type(self).__name__}(env={self.env!r}, name={self.name!r})"


class FreePlayTask(Task):
    """Base of the free-play tasks: no goal; the loop sizes of Table S1 (what a free play
    measures is in :mod:`ceeus_torchrl.metrics.free_play`).

    Attributes:
        episodes_per_iteration: episodes collected per free-play iteration.
        iterations: free-play iterations of a full run.
    """

    episodes_per_iteration: ClassVar[int]
    iterations: ClassVar[int]


_REGISTRY: dict[tuple[str, str], Task] = {}


def register_task(cls: type[Task]) -> type[Task]:
    """Class decorator: add a :class:`Task` subclass to the registry.

    Raises:
        ValueError: when the class lacks a required attribute, names an unknown
            env or a task of that env is already registered under its name.
    """
    required = ["name", "env", "num_objects", "episode_steps"]
    if issubclass(cls, FreePlayTask):
        required += ["episodes_per_iteration", "iterations"]
    for attr in required:
        if not hasattr(cls, attr):
            raise ValueError(f"register_task: {cls.__name__} must set {attr!r}")
    if cls.scoring not in SCORINGS:
        raise ValueError(
            f"register_task: {cls.__name__}.scoring must be one of {SCORINGS}, got {cls.scoring!r}"
        )
    if cls.env not in ENVS:
        raise ValueError(f"register_task: {cls.__name__}.env must be one of {ENVS}, got {cls.env!r}")
    key = (cls.env, cls.name)
    if key in _REGISTRY:
        raise ValueError(f"register_task: a {cls.env} task named {cls.name!r} already exists")
    task = cls()
    for profile in ("paper", "original"):  # fail now, not at the first episode
        task.planner_config(profile)
    _REGISTRY[key] = task
    return cls


def get_task(env: str, name: str) -> Task:
    """The registered task ``name`` of ``env``.

    Raises:
        ValueError: naming the known tasks of ``env``.

    Examples:
        >>> get_task("playground", "push").planner_config().planning_horizon
        40
    """
    task = _REGISTRY.get((env, name))
    if task is None:
        known = ", ".join(task_names(env)) or "none"
        raise ValueError(f"unknown {env} task {name!r}; known: {known}")
    return task


def unregister_task(env: str, name: str) -> None:
    """Remove a task from the registry (e.g. to redefine it in a notebook).

    Raises:
        ValueError: when no such task is registered.
    """
    get_task(env, name)
    del _REGISTRY[(env, name)]


def task_names(env: str | None = None) -> tuple[str, ...]:
    """Names of the registered tasks of ``env`` (all envs: ``"env/name"``)."""
    if env is None:
        return tuple(f"{e}/{n}" for e, n in _REGISTRY)
    return tuple(n for e, n in _REGISTRY if e == env)
