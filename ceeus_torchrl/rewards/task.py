"""The task reward as a TensorDict module over imagined (ensemble) states.

:class:`TaskReward` evaluates a task's pure reward function
(:mod:`ceeus_torchrl.tasks`, the same function the real env uses) on every
member's predicted next state and writes the member mean as ``"reward"``
``[*B, 1]``, or the per-member rewards ``[*B, E, 1]`` (``member_mean=False``),
which the planner reduces over time per member before averaging (paper §B).

Inputs carry the ensemble dim E right after the batch dims: agent
``[*B, E, d_agent]``, objects ``[*B, E, N, d_obj]`` and the goal
``[*B, E, N, d_goal]`` (or without E, which broadcasts). The task's set-up
constants (Flipping's initial gripper position, Throwing's resting height)
are fixed when the module is built; its state context (Stacking's "next
block") is taken by :meth:`TaskReward.reset_context` from the state a
planning call starts from (the model env calls it once per imagined rollout).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import NestedKey
from tensordict.nn import TensorDictModule
from torch import nn

from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_GOAL, OBJECTS_OBS
from ceeus_torchrl.tasks import Task, get_task

__all__ = ["TaskReward"]


class _TaskRewardNet(nn.Module):
    """The tensor module: ``(agent, objects, goal) -> reward``."""

    def __init__(
        self, task: Task, form: str, constants: Mapping[str, Any], members: bool, member_mean: bool
    ) -> None:
        super().__init__()
        self.task = task
        self.form = form
        # Tensor constants are buffers, so that ``.to(device)`` moves them.
        self.constants = {k: v for k, v in constants.items() if not torch.is_tensor(v)}
        self._tensor_constants = [k for k, v in constants.items() if torch.is_tensor(v)]
        for key in self._tensor_constants:
            self.register_buffer(f"constant_{key}", constants[key].clone(), persistent=False)
        self.members = members
        self.member_mean = member_mean
        self.context: dict[str, torch.Tensor] | None = None

    def forward(
        self, agent: torch.Tensor, objects: torch.Tensor, goal: torch.Tensor
    ) -> torch.Tensor:
        context = self.context
        if context is None:
            if self.task.uses_state_context:
                raise RuntimeError(
                    f"TaskReward({self.task.name}): call reset_context(state) with the current "
                    "(real) state before evaluating imagined states "
                    "(ObjectCentricModelEnv does this)"
                )
            context = {}
        constants = dict(self.constants)
        for key in self._tensor_constants:
            constants[key] = getattr(self, f"constant_{key}")
        reward = self.task.reward(agent, objects, goal, form=self.form, **constants, **context)
        if self.members and self.member_mean:
            return reward.mean(-1, keepdim=True)
        return reward.unsqueeze(-1)


class TaskReward(TensorDictModule):
    """A task's reward on imagined states, as a TensorDict module.

    Args:
        task: a :class:`~ceeus_torchrl.tasks.Task`, or its name together with ``env``.
        env: ``"playground"``, ``"construction"`` or ``"robodesk"`` when ``task`` is a name.
        form: one of ``task.reward_forms`` (``"original"``: the original code's
            cost, where it differs; docs/deviations.md D12 and D16); ``None``: the
            task's ``published_reward_form``, as the recipes plan.
        constants: the task's set-up constants (``task.constants(real_env)``);
            :meth:`from_env` fills them in.
        members: the inputs carry the ensemble dim E (imagination, default);
            ``False`` scores real states.
        member_mean: write the member mean ``[*B, 1]`` (default); ``False``
            writes per-member rewards ``[*B, E, 1]`` (the model env then reports
            their mean and keeps them as ``"reward_per_member"``).
        agent_key: agent state key.
        objects_key: object state key.
        goal_key: goal key.
        out_key: reward key.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> reward = TaskReward("pick_and_place", env="construction")
        >>> td = TensorDict({"agent": {"observation": torch.zeros(2, 5, 10)},
        ...                  "objects": {"observation": torch.zeros(2, 5, 4, 12),
        ...                              "goal": torch.zeros(2, 5, 4, 3)}}, batch_size=[2])
        >>> reward(td)["reward"]
        tensor([[-0.1000],
                [-0.1000]])
    """

    def __init__(
        self,
        task: Task | str,
        *,
        env: str | None = None,
        form: str | None = None,
        constants: Mapping[str, Any] | None = None,
        members: bool = True,
        member_mean: bool = True,
        agent_key: NestedKey = AGENT_OBS,
        objects_key: NestedKey = OBJECTS_OBS,
        goal_key: NestedKey = OBJECTS_GOAL,
        out_key: NestedKey = "reward",
    ) -> None:
        if isinstance(task, str):
            if env is None:
                raise ValueError(f"TaskReward: give env= with the task name {task!r}")
            task = get_task(env, task)
        if not task.goal_dim:
            raise ValueError(f"TaskReward: {task!r} has no goal, hence no task reward")
        form = task.published_reward_form if form is None else form
        if form not in task.reward_forms:
            raise ValueError(
                f"TaskReward: unknown form {form!r} for {task.name}; "
                f"valid: {', '.join(task.reward_forms)}"
            )
        net = _TaskRewardNet(task, form, constants or {}, bool(members), bool(member_mean))
        super().__init__(net, in_keys=[agent_key, objects_key, goal_key], out_keys=[out_key])

    @classmethod
    def from_env(cls, env: Any, **kwargs: Any) -> TaskReward:
        """The reward of a real env's task, with its reward form and set-up constants.

        Args:
            env: a :class:`~ceeus_torchrl.envs.PlaygroundEnv` or
                :class:`~ceeus_torchrl.envs.ConstructionEnv` (or a
                ``TransformedEnv`` around one).
            **kwargs: further arguments of :class:`TaskReward`.
        """
        base = getattr(env, "base_env", env)
        task = base.task_def
        kwargs.setdefault("form", base.reward_form)
        return cls(task, constants=task.constants(base), **kwargs)

    @property
    def task(self) -> Task:
        """The task whose reward this is."""
        return self.module.task

    @property
    def context(self) -> dict[str, torch.Tensor] | None:
        """The state context captured by :meth:`reset_context` (``None`` before one)."""
        return self.module.context

    def reset_context(self, state: Mapping[NestedKey, torch.Tensor]) -> None:
        """Capture the task's state context from the state a rollout starts from.

        Args:
            state: ``{key: tensor}`` with the agent, objects and goal keys
                (``[*B, E, ...]``; every member holds the same real state).
        """
        agent_key, objects_key, goal_key = self.in_keys
        missing = [k for k in self.in_keys if k not in state]
        if missing:
            raise KeyError(f"TaskReward.reset_context: state lacks {missing}")
        self.module.context = self.task.state_context(
            state[agent_key], state[objects_key], state[goal_key]
        )

    def reset(self) -> None:
        """Forget the captured state context."""
        self.module.context = None
