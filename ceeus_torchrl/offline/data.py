"""Free-play transitions as goal-conditioned offline-RL data (paper §C.5).

The free-play data hold object-centric states and no goals. For offline RL
each state becomes the *flat* vector the paper feeds to CQL (the agent's
state and every object's state, one after the other; in CONSTRUCTION also
every block's position relative to the end effector, without which CQL did
not learn the object task), plus an *achieved goal* (the point the task
moves: the agent's, the end effector's or the first object's position) and
a *desired goal*. :class:`GoalObservation` computes them, both on the stored
transitions and as a transform of the real env, so training and evaluation
read the same inputs. :func:`goal_transitions` gives every free-play
episode a desired goal drawn from the task's own goal sampler and the
sparse reward of Eq. S9; :func:`make_goal_buffer` puts the result into a
TorchRL replay buffer, a :class:`~torchrl.data.HERReplayBuffer` where
hindsight relabelling is on (PLAYGROUND: strategy ``future``, ``replay_k``
4, Table S8b), which relabels a share ``k / (k + 1)`` of every batch with
goals achieved later in the same episode.

Keys: ``observation`` ``[*B, D]``, ``achieved_goal`` and ``desired_goal``
``[*B, g]``, each also under ``next``; ``("next", "reward")`` ``[*B, 1]``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import (
    HERReplayBuffer,
    LazyTensorStorage,
    RandomSampler,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs.transforms import Transform

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_GOAL, OBJECTS_OBS
from ceeus_torchrl.tasks.goals import GoalReachingTask, sparse_goal_reward

__all__ = [
    "ACHIEVED_GOAL",
    "DESIRED_GOAL",
    "HER_STRATEGIES",
    "OBSERVATION",
    "GoalObservation",
    "flat_state",
    "goal_transitions",
    "make_goal_buffer",
]

OBSERVATION = "observation"
ACHIEVED_GOAL = "achieved_goal"
DESIRED_GOAL = "desired_goal"
HER_STRATEGIES = ("future", "final", "episode", "random", "none")
"""``HERReplayBuffer``'s goal strategies, and ``none``: no relabelling."""


def flat_state(agent: torch.Tensor, objects: torch.Tensor, relative_positions: bool) -> torch.Tensor:
    """The flat state ``[..., d_agent + N d_obj (+ 3 N)]`` from the object-centric one.

    ``relative_positions`` appends each object's position minus the end
    effector's (the first three entries of both: CONSTRUCTION's layout).

    Examples:
        >>> flat_state(torch.zeros(10), torch.ones(2, 12), True).shape
        torch.Size([40])
    """
    parts = [agent, objects.flatten(-2)]
    if relative_positions:
        parts.append((objects[..., :3] - agent[..., None, :3]).flatten(-2))
    return torch.cat(parts, -1)


class GoalObservation(Transform):
    """Write ``observation``, ``achieved_goal`` and ``desired_goal`` from the env's keys.

    A TorchRL transform of the real env (for evaluation) and, through
    :meth:`forward`, of stored transitions. ``desired_goal`` is the goal
    entry's first row (the goal tasks store their one target in every row);
    a state without a goal entry gets no ``desired_goal``.

    Args:
        task: the goal task (it defines the achieved goal).
        relative_positions: append the objects' positions relative to the
            end effector to the flat state (CONSTRUCTION).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from ceeus_torchrl.envs import PlaygroundEnv
        >>> env = TransformedEnv(PlaygroundEnv(task="reach_agent", seed=0),
        ...                      GoalObservation(PlaygroundEnv(task="reach_agent").task_def, False))
        >>> td = env.reset()
        >>> td["observation"].shape, td["desired_goal"].shape
        (torch.Size([28]), torch.Size([2]))
    """

    def __init__(self, task: GoalReachingTask, relative_positions: bool) -> None:
        if not isinstance(task, GoalReachingTask):
            raise TypeError(f"GoalObservation: {task!r} is not a goal-reaching task (tasks.goals)")
        super().__init__(in_keys=[AGENT_OBS, OBJECTS_OBS, OBJECTS_GOAL],
                         out_keys=[OBSERVATION, ACHIEVED_GOAL, DESIRED_GOAL])
        self.task = task
        self.relative_positions = relative_positions

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        agent, objects = next_tensordict.get(AGENT_OBS), next_tensordict.get(OBJECTS_OBS)
        next_tensordict.set(OBSERVATION, flat_state(agent, objects, self.relative_positions))
        next_tensordict.set(ACHIEVED_GOAL, self.task.achieved_goal(agent, objects))
        goal = next_tensordict.get(OBJECTS_GOAL, None)
        if goal is not None:
            next_tensordict.set(DESIRED_GOAL, goal[..., 0, :])
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        agent = observation_spec[AGENT_OBS]
        objects = observation_spec[OBJECTS_OBS]
        n, d_obj = objects.shape[-2:]
        size = agent.shape[-1] + n * d_obj + (3 * n if self.relative_positions else 0)
        device = observation_spec.device
        observation_spec[OBSERVATION] = Unbounded((size,), dtype=torch.float32, device=device)
        observation_spec[ACHIEVED_GOAL] = Unbounded((self.task.goal_dim,), dtype=torch.float32,
                                                    device=device)
        observation_spec[DESIRED_GOAL] = Unbounded((self.task.goal_dim,), dtype=torch.float32,
                                                   device=device)
        return observation_spec


def episode_index(done: torch.Tensor) -> torch.Tensor:
    """Episode number ``[M]`` of each transition of an episode-contiguous stream.

    Examples:
        >>> episode_index(torch.tensor([False, True, False, False, True]))
        tensor([0, 0, 1, 1, 1])
    """
    done = done.reshape(-1).long()
    return torch.cumsum(done, 0) - done


def goal_transitions(transitions: TensorDictBase, task: GoalReachingTask, *, probe: Any,
                     relative_positions: bool, rng: np.random.Generator) -> TensorDict:
    """Free-play transitions ``[M]`` as goal-conditioned transitions with Eq. S9 rewards.

    Each episode (delimited by ``("next", "done")``) gets one desired goal
    drawn by ``task.sample_goal(probe, rng)`` (``probe``: an env of the
    task, for the sampler's set-up constants such as the gripper's start).

    Args:
        transitions: episode-contiguous transitions with the object-centric
            keys, ``action`` and ``("next", "done")``.
        task: the goal task.
        probe: an env built for ``task`` with the run's objects.
        relative_positions: see :class:`GoalObservation`.
        rng: the generator of the goals.

    Returns:
        ``observation``, ``achieved_goal``, ``desired_goal``, ``action`` and
        under ``next`` the same plus ``reward``, ``done``, ``terminated``
        (always false: reaching a goal ends no episode) and ``truncated``.
    """
    done = transitions.get(("next", "done")).reshape(-1, 1).bool()
    episode = episode_index(done)
    episodes = int(episode[-1]) + 1 if len(episode) else 0
    goals = np.stack([task.sample_goal(probe, rng)[0] for _ in range(episodes)]) if episodes \
        else np.zeros((0, task.goal_dim))
    desired = torch.as_tensor(goals, dtype=torch.float32)[episode]
    encode = GoalObservation(task, relative_positions)
    now = encode(transitions.select(AGENT_OBS, OBJECTS_OBS).clone())
    after = encode(transitions.get("next").select(AGENT_OBS, OBJECTS_OBS).clone())
    reward = sparse_goal_reward(after[ACHIEVED_GOAL], desired, task.threshold).unsqueeze(-1)
    return TensorDict({
        OBSERVATION: now[OBSERVATION], ACHIEVED_GOAL: now[ACHIEVED_GOAL], DESIRED_GOAL: desired,
        ACTION: transitions.get(ACTION).float(),
        "next": TensorDict({
            OBSERVATION: after[OBSERVATION], ACHIEVED_GOAL: after[ACHIEVED_GOAL],
            DESIRED_GOAL: desired.clone(), "reward": reward, "done": done,
            "terminated": torch.zeros_like(done), "truncated": done.clone(),
        }, batch_size=transitions.batch_size),
    }, batch_size=transitions.batch_size)


def relabelled_reward(task: GoalReachingTask) -> Callable[[TensorDictBase], torch.Tensor]:
    """Eq. S9 on a relabelled transition: the next achieved goal against the new desired one."""
    def reward(td: TensorDictBase) -> torch.Tensor:
        return sparse_goal_reward(td.get(("next", ACHIEVED_GOAL)), td.get(DESIRED_GOAL),
                                  task.threshold).unsqueeze(-1)
    return reward


def make_goal_buffer(data: TensorDictBase, task: GoalReachingTask, *, strategy: str,
                     replay_k: int, batch_size: int) -> TensorDictReplayBuffer:
    """A replay buffer over ``data`` (:func:`goal_transitions`) sampling ``batch_size``.

    ``strategy`` other than ``"none"``: TorchRL's :class:`HERReplayBuffer`,
    relabelling ``replay_k / (replay_k + 1)`` of every batch with the
    achieved goal of a transition ``strategy`` picks (``future``: a later
    step of the same episode, its next state's achieved goal) and Eq. S9's
    reward for it. Sampling draws from torch's global generator.

    Examples:
        >>> from ceeus_torchrl.tasks import get_task
        >>> task = get_task("playground", "reach_agent")
        >>> td = TensorDict({"observation": torch.zeros(4, 3), "achieved_goal": torch.zeros(4, 2),
        ...     "desired_goal": torch.zeros(4, 2), "action": torch.zeros(4, 2),
        ...     "next": {"observation": torch.zeros(4, 3), "achieved_goal": torch.zeros(4, 2),
        ...              "desired_goal": torch.zeros(4, 2), "reward": torch.zeros(4, 1),
        ...              "done": torch.tensor([[False], [True], [False], [True]]),
        ...              "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
        >>> make_goal_buffer(td, task, strategy="future", replay_k=4, batch_size=8).sample().shape
        torch.Size([8])
    """
    if strategy not in HER_STRATEGIES:
        raise ValueError(f"make_goal_buffer: unknown strategy {strategy!r}; valid: {HER_STRATEGIES}")
    if replay_k < 0:
        raise ValueError(f"make_goal_buffer: replay_k must be >= 0, got {replay_k}")
    storage = LazyTensorStorage(max(len(data), 1))
    if strategy == "none":
        buffer = TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(),
                                        batch_size=batch_size)
    else:
        buffer = HERReplayBuffer(
            relabelled_reward(task), her_ratio=replay_k / (replay_k + 1), strategy=strategy,
            goal_key=DESIRED_GOAL, achieved_goal_key=("next", ACHIEVED_GOAL),
            storage=storage, sampler=RandomSampler(), batch_size=batch_size)
    buffer.extend(data)
    return buffer
