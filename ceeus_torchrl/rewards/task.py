"""Task rewards as TensorDict modules over imagined (ensemble) states.

Each module wraps one pure reward function of :mod:`ceeus_torchrl.rewards.playground`
(Push, Eq. S2) or :mod:`ceeus_torchrl.rewards.construction` (Stacking Eq. S3,
Pick & Place S4, Throwing S5-S7, Flipping S8). It reads the predicted next
state with the ensemble dim, agent ``[*B, E, d_agent]``, objects
``[*B, E, N, d_obj]`` and the goal ``("objects", "goal")`` ``[*B, E, N, d_goal]``
(or without E, which broadcasts), evaluates the reward on every member's
prediction and writes the member mean as ``"reward"`` ``[*B, 1]`` (paper §B:
costs are averaged over the ensemble).

Per-episode context (``CONTRACT``): :class:`StackReward` needs the number of
blocks solved at the current real state, and :class:`FlipReward` the gripper
position after reset; the model env's ``imagine`` calls
:meth:`TaskReward.reset_context` with the initial expanded state once per
rollout.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_GOAL, OBJECTS_OBS
from ceeus_torchrl.rewards.construction import (
    FLIP_SHAPING,
    FLIP_THRESHOLD,
    PICK_AND_PLACE_THRESHOLD,
    STACK_SHAPING,
    STACK_THRESHOLD,
    THROW_DENSE_SCALE,
    THROW_THRESHOLD,
    flip_reward,
    num_solved_blocks,
    pick_and_place_reward,
    stack_reward,
    throw_reward,
)
from ceeus_torchrl.rewards.playground import PUSH_REWARD_THRESHOLD, push_reward


class _TaskNet(nn.Module):
    """Inner tensor module; ``members`` says whether inputs carry the E dim,
    ``member_mean`` whether the output is reduced over it."""

    members: bool = True
    member_mean: bool = True

    def _out(self, reward: torch.Tensor) -> torch.Tensor:
        """``[*B, E]`` -> ``[*B, 1]`` (member mean) or ``[*B, E, 1]``; ``[*B]`` -> ``[*B, 1]``."""
        if self.members and self.member_mean:
            return reward.mean(-1, keepdim=True)
        return reward.unsqueeze(-1)


class _PushNet(_TaskNet):
    def __init__(self, form: str, threshold: float) -> None:
        super().__init__()
        self.form = form
        self.threshold = threshold

    def forward(self, objects: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        reward = push_reward(
            objects[..., :2], goal[..., :2], form=self.form, threshold=self.threshold
        )
        return self._out(reward)


class _PickAndPlaceNet(_TaskNet):
    def __init__(self, threshold: float) -> None:
        super().__init__()
        self.threshold = threshold

    def forward(self, objects: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        reward = pick_and_place_reward(objects, goal, threshold=self.threshold)
        return self._out(reward)


class _ThrowNet(_TaskNet):
    def __init__(
        self, threshold: float, dense_scale: float, form: str, height_threshold: float
    ) -> None:
        super().__init__()
        self.threshold = threshold
        self.dense_scale = dense_scale
        self.form = form
        self.height_threshold = height_threshold

    def forward(self, objects: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        reward = throw_reward(
            objects,
            goal,
            threshold=self.threshold,
            dense_scale=self.dense_scale,
            form=self.form,
            height_threshold=self.height_threshold,
        )
        return self._out(reward)


class _StackNet(_TaskNet):
    def __init__(
        self,
        threshold: float,
        shaping: float,
        resting_position: tuple[float, float, float],
        mask_shaping: bool,
    ) -> None:
        super().__init__()
        self.threshold = threshold
        self.shaping = shaping
        self.resting_position = tuple(float(v) for v in resting_position)
        self.mask_shaping = mask_shaping
        self.next_block: torch.Tensor | None = None  # [*B] counts at the real state

    def forward(
        self, agent: torch.Tensor, objects: torch.Tensor, goal: torch.Tensor
    ) -> torch.Tensor:
        if self.next_block is None:
            raise RuntimeError(
                "StackReward: call reset_context(state) with the current (real) state before "
                "evaluating imagined states (ObjectCentricModelEnv.imagine does this)"
            )
        has_members = self.members
        k = self.next_block
        if has_members:
            k = k.unsqueeze(-1)  # broadcast over the member dim
        reward = stack_reward(
            agent,
            objects,
            goal,
            k,
            threshold=self.threshold,
            shaping=self.shaping,
            resting_position=self.resting_position,
            mask_shaping=self.mask_shaping,
        )
        return self._out(reward)


class _FlipNet(_TaskNet):
    def __init__(
        self, initial_gripper_pos: torch.Tensor | None, threshold: float, shaping: float
    ) -> None:
        super().__init__()
        self.initial_gripper_pos = initial_gripper_pos
        self.fixed = initial_gripper_pos is not None
        self.threshold = threshold
        self.shaping = shaping

    def forward(
        self, agent: torch.Tensor, objects: torch.Tensor, goal: torch.Tensor
    ) -> torch.Tensor:
        if self.initial_gripper_pos is None:
            raise RuntimeError(
                "FlipReward: pass initial_gripper_pos, or call reset_context(state) with the "
                "first state of the episode"
            )
        reward = flip_reward(
            agent,
            objects,
            goal,
            self.initial_gripper_pos,
            threshold=self.threshold,
            shaping=self.shaping,
        )
        return self._out(reward)


class TaskReward(TensorDictModule):
    """Base of the task-reward modules: member-mean reward ``[*B, 1]``.

    Subclasses fix the inner tensor module; its ``forward`` takes the tensors
    of ``in_keys`` in order (``CONTRACT`` fast path).

    Examples:
        >>> import torch
        >>> reward = task_reward("pick_and_place")
        >>> isinstance(reward, TaskReward), reward.in_keys
        (True, [('objects', 'observation'), ('objects', 'goal')])
        >>> reward.module(torch.zeros(8, 5, 4, 12), torch.zeros(8, 5, 4, 3)).shape
        torch.Size([8, 1])
    """

    task: str = ""

    def __init__(
        self,
        module: _TaskNet,
        *,
        in_keys: list,
        out_keys: list,
        members: bool = True,
        member_mean: bool = True,
    ) -> None:
        super().__init__(module, in_keys=in_keys, out_keys=out_keys)
        module.members = bool(members)
        module.member_mean = bool(member_mean)

    def reset_context(self, state: dict[Any, torch.Tensor]) -> None:
        """Capture per-rollout context from the initial expanded state (no-op here).

        Args:
            state: the model env's expanded state, each key to ``[*B, E, ...]``.
        """

    def reset(self) -> None:
        """Forget any per-episode context (no-op here)."""


class PushReward(TaskReward):
    """PLAYGROUND-Pushing reward, Eq. S2: ``sum_i -max(||s_i - g||, 0.23)``.

    Args:
        form: ``"paper"`` (Eq. S2) or ``"original"`` (the code's
            ``-||max(|s - g|, 0.23)||_2`` over all coordinates, ``method.md`` D12).
        threshold: the dead zone δ (0.23).
        objects_key: object state key (x, y are its first two entries).
        goal_key: goal key (x, y).
        out_key: reward key.
        members: the inputs carry the ensemble dim E right after the batch
            dims (imagination, default); ``False`` scores real states.
        member_mean: write the member mean ``[*B, 1]`` (CONTRACT, default);
            ``False`` writes per-member rewards ``[*B, E, 1]`` (the model env
            then reports their mean and keeps them as ``"reward_per_member"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"objects": {"observation": torch.zeros(2, 5, 4, 6),
        ...                              "goal": torch.ones(2, 5, 4, 2)}}, batch_size=[2])
        >>> PushReward()(td)["reward"].shape
        torch.Size([2, 1])
    """

    task = "push"

    def __init__(
        self,
        form: str = "paper",
        threshold: float = PUSH_REWARD_THRESHOLD,
        *,
        objects_key=OBJECTS_OBS,
        goal_key=OBJECTS_GOAL,
        out_key="reward",
        members: bool = True,
        member_mean: bool = True,
    ) -> None:
        if form not in ("paper", "original"):
            raise ValueError(
                f"PushReward: form must be 'paper' or 'original', got {form!r}"
            )
        super().__init__(
            _PushNet(form, float(threshold)),
            in_keys=[objects_key, goal_key],
            out_keys=[out_key],
            members=members,
            member_mean=member_mean,
        )


class PickAndPlaceReward(TaskReward):
    """CONSTRUCTION Pick & Place reward, Eq. S4: ``sum_i -max(d_i, 0.025)``.

    Args:
        threshold: the buffer δ (0.025; success is scored at 0.05).
        objects_key: object state key.
        goal_key: goal key.
        out_key: reward key.
        members: the inputs carry the ensemble dim E right after the batch
            dims (imagination, default); ``False`` scores real states.
        member_mean: write the member mean ``[*B, 1]`` (CONTRACT, default);
            ``False`` writes per-member rewards ``[*B, E, 1]`` (the model env
            then reports their mean and keeps them as ``"reward_per_member"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"objects": {"observation": torch.zeros(5, 4, 12),
        ...                              "goal": torch.zeros(5, 4, 3)}}, batch_size=[])
        >>> PickAndPlaceReward()(td)["reward"]
        tensor([-0.1000])
    """

    task = "pick_and_place"

    def __init__(
        self,
        threshold: float = PICK_AND_PLACE_THRESHOLD,
        *,
        objects_key=OBJECTS_OBS,
        goal_key=OBJECTS_GOAL,
        out_key="reward",
        members: bool = True,
        member_mean: bool = True,
    ) -> None:
        super().__init__(
            _PickAndPlaceNet(float(threshold)),
            in_keys=[objects_key, goal_key],
            out_keys=[out_key],
            members=members,
            member_mean=member_mean,
        )


class ThrowReward(TaskReward):
    """CONSTRUCTION Throwing reward, Eqs. S5-S7 (sparse goal-site term + η·dense kernel).

    Args:
        threshold: half-size of the goal site δ (0.1).
        dense_scale: η (0.001).
        form: ``"paper"`` or ``"original"`` (``method.md`` D16).
        height_threshold: the original form's z tolerance.
        objects_key: object state key.
        goal_key: goal key.
        out_key: reward key.
        members: the inputs carry the ensemble dim E right after the batch
            dims (imagination, default); ``False`` scores real states.
        member_mean: write the member mean ``[*B, 1]`` (CONTRACT, default);
            ``False`` writes per-member rewards ``[*B, E, 1]`` (the model env
            then reports their mean and keeps them as ``"reward_per_member"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"objects": {"observation": torch.zeros(5, 2, 12),
        ...                              "goal": torch.zeros(5, 2, 3)}}, batch_size=[])
        >>> ThrowReward()(td)["reward"]
        tensor([0.])
    """

    task = "throw"

    def __init__(
        self,
        threshold: float = THROW_THRESHOLD,
        dense_scale: float = THROW_DENSE_SCALE,
        form: str = "paper",
        height_threshold: float = 0.4245,
        *,
        objects_key=OBJECTS_OBS,
        goal_key=OBJECTS_GOAL,
        out_key="reward",
        members: bool = True,
        member_mean: bool = True,
    ) -> None:
        if form not in ("paper", "original"):
            raise ValueError(
                f"ThrowReward: form must be 'paper' or 'original', got {form!r}"
            )
        net = _ThrowNet(
            float(threshold), float(dense_scale), form, float(height_threshold)
        )
        super().__init__(
            net,
            in_keys=[objects_key, goal_key],
            out_keys=[out_key],
            members=members,
            member_mean=member_mean,
        )


class StackReward(TaskReward):
    """CONSTRUCTION Stacking reward, Eq. S3 (single tower and multi-tower).

    ``R = sum_i (-1 + [d_i < 0.02]) - 0.01·||grip - s_next||``, where
    ``s_next`` is the block numbered by the count of blocks solved at the
    current real state (bottom-up), or the resting position (0, 0, 0) once the
    tower is complete. That count is captured by :meth:`reset_context`, which
    the model env's ``imagine`` calls once per rollout with the initial state.
    With ``mask_shaping`` (the original's rule, ``method.md`` D17) the shaping
    is dropped at predicted states where more blocks are solved than at the
    real state.

    Args:
        threshold: δ (0.02).
        shaping: η (0.01).
        resting_position: the gripper's target once all blocks are solved.
        mask_shaping: apply the original's shaping mask (True).
        agent_key: agent state key.
        objects_key: object state key.
        goal_key: goal key.
        out_key: reward key.
        members: the inputs carry the ensemble dim E right after the batch
            dims (imagination, default); ``False`` scores real states.
        member_mean: write the member mean ``[*B, 1]`` (CONTRACT, default);
            ``False`` writes per-member rewards ``[*B, E, 1]`` (the model env
            then reports their mean and keeps them as ``"reward_per_member"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> reward = StackReward()
        >>> state = {("agent", "observation"): torch.zeros(5, 10),
        ...          ("objects", "observation"): torch.zeros(5, 2, 12),
        ...          ("objects", "goal"): torch.zeros(5, 2, 3)}
        >>> reward.reset_context(state)
        >>> int(reward.next_block)
        2
        >>> td = TensorDict({"agent": {"observation": state[("agent", "observation")]},
        ...                  "objects": {"observation": state[("objects", "observation")],
        ...                              "goal": state[("objects", "goal")]}}, batch_size=[])
        >>> reward(td)["reward"]
        tensor([0.])
    """

    task = "stack"

    def __init__(
        self,
        threshold: float = STACK_THRESHOLD,
        shaping: float = STACK_SHAPING,
        resting_position: tuple[float, float, float] = (0.0, 0.0, 0.0),
        mask_shaping: bool = True,
        *,
        agent_key=AGENT_OBS,
        objects_key=OBJECTS_OBS,
        goal_key=OBJECTS_GOAL,
        out_key="reward",
        members: bool = True,
        member_mean: bool = True,
    ) -> None:
        net = _StackNet(
            float(threshold), float(shaping), resting_position, bool(mask_shaping)
        )
        super().__init__(
            net,
            in_keys=[agent_key, objects_key, goal_key],
            out_keys=[out_key],
            members=members,
            member_mean=member_mean,
        )

    @property
    def next_block(self) -> torch.Tensor | None:
        """Blocks solved at the captured real state, ``[*B]`` (``None`` before a context)."""
        return self.module.next_block

    def reset_context(self, state: dict[Any, torch.Tensor]) -> None:
        """Count the blocks solved at the current real state.

        Args:
            state: expanded state; ``state[objects_key]`` ``[*B, E, N, d_obj]``
                and ``state[goal_key]`` ``[*B, E, N, 3]`` (or without E). All
                members hold the same real state, so member 0 is used.
        """
        objects_key, goal_key = self.in_keys[1], self.in_keys[2]
        if objects_key not in state or goal_key not in state:
            raise KeyError(
                f"StackReward.reset_context: state must hold {objects_key!r} and {goal_key!r}"
            )
        objects, goal = state[objects_key], state[goal_key]
        count = num_solved_blocks(objects, goal, self.module.threshold)
        if self.module.members:
            count = count[..., 0]
        self.module.next_block = count

    def reset(self) -> None:
        """Forget the captured count."""
        self.module.next_block = None


class FlipReward(TaskReward):
    """CONSTRUCTION Flipping reward, Eq. S8 (sparse +90° roll term − η·||grip − s_init||).

    Args:
        initial_gripper_pos: the gripper position ``[3]`` after reset
            (CONSTRUCTION resets the robot deterministically, so this is a
            constant of the env). ``None``: taken from the first state passed
            to :meth:`reset_context` and kept until :meth:`reset`.
        threshold: δ (5° in rad).
        shaping: η (0.001).
        agent_key: agent state key.
        objects_key: object state key.
        goal_key: goal key (Euler angles).
        out_key: reward key.
        members: the inputs carry the ensemble dim E right after the batch
            dims (imagination, default); ``False`` scores real states.
        member_mean: write the member mean ``[*B, 1]`` (CONTRACT, default);
            ``False`` writes per-member rewards ``[*B, E, 1]`` (the model env
            then reports their mean and keeps them as ``"reward_per_member"``).

    Examples:
        >>> import math, torch
        >>> from tensordict import TensorDict
        >>> objects = torch.zeros(5, 2, 12); objects[..., 3] = math.pi / 2
        >>> goal = torch.zeros(5, 2, 3); goal[..., 0] = math.pi / 2
        >>> td = TensorDict({"agent": {"observation": torch.zeros(5, 10)},
        ...                  "objects": {"observation": objects, "goal": goal}}, batch_size=[])
        >>> FlipReward(initial_gripper_pos=torch.zeros(3))(td)["reward"]
        tensor([0.])
    """

    task = "flip"

    def __init__(
        self,
        initial_gripper_pos: torch.Tensor | tuple[float, float, float] | None = None,
        threshold: float = FLIP_THRESHOLD,
        shaping: float = FLIP_SHAPING,
        *,
        agent_key=AGENT_OBS,
        objects_key=OBJECTS_OBS,
        goal_key=OBJECTS_GOAL,
        out_key="reward",
        members: bool = True,
        member_mean: bool = True,
    ) -> None:
        init = (
            None
            if initial_gripper_pos is None
            else torch.as_tensor(initial_gripper_pos, dtype=torch.float32)
        )
        if init is not None and init.shape[-1] != 3:
            raise ValueError(
                f"FlipReward: initial_gripper_pos must end in 3, got {tuple(init.shape)}"
            )
        net = _FlipNet(init, float(threshold), float(shaping))
        super().__init__(
            net,
            in_keys=[agent_key, objects_key, goal_key],
            out_keys=[out_key],
            members=members,
            member_mean=member_mean,
        )

    def reset_context(self, state: dict[Any, torch.Tensor]) -> None:
        """Capture the gripper position from the first state seen (if not given).

        Args:
            state: expanded state with ``state[agent_key]`` ``[*B, E, d_agent]``.
        """
        if self.module.fixed or self.module.initial_gripper_pos is not None:
            return
        agent_key = self.in_keys[0]
        if agent_key not in state:
            raise KeyError(f"FlipReward.reset_context: state must hold {agent_key!r}")
        agent = state[agent_key]
        pos = agent[..., :3]
        self.module.initial_gripper_pos = pos.reshape(-1, 3)[0].clone()

    def reset(self) -> None:
        """Forget a captured gripper position (a given one is kept)."""
        if not self.module.fixed:
            self.module.initial_gripper_pos = None


_TASKS: dict[str, type[TaskReward]] = {
    "push": PushReward,
    "stack": StackReward,
    "multitower": StackReward,
    "pick_and_place": PickAndPlaceReward,
    "throw": ThrowReward,
    "flip": FlipReward,
}


def task_reward(task: str, **kwargs: Any) -> TaskReward:
    """Build the reward module of a task by name.

    Args:
        task: ``"push"``, ``"stack"``, ``"multitower"``, ``"pick_and_place"``,
            ``"throw"`` or ``"flip"``.
        **kwargs: passed to the module's constructor.

    Returns:
        The reward module.

    Raises:
        ValueError: on an unknown task.

    Examples:
        >>> type(task_reward("multitower")).__name__
        'StackReward'
    """
    if task not in _TASKS:
        raise ValueError(f"task_reward: unknown task {task!r}; known: {sorted(_TASKS)}")
    return _TASKS[task](**kwargs)


__all__ = [
    "FlipReward",
    "PickAndPlaceReward",
    "PushReward",
    "StackReward",
    "TaskReward",
    "ThrowReward",
    "task_reward",
]
