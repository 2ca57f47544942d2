"""Goal-conditioned policies played in the real env: the success of each episode.

Episode ``e`` of an evaluation with seed ``s`` resets the env with seed
``s + e``, so every policy (every evaluation of a run, every dataset) plays
the same start states and targets. An episode's score is the task's
success at its last step (the goal tasks score ``final``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ceeus_torchrl.keys import ACTION, SUCCESS
from ceeus_torchrl.metrics import episode_score

__all__ = ["episode_seeds", "evaluate_policy", "uniform_actions"]


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The env seeds of an evaluation's episodes."""
    return [seed + e for e in range(episodes)]


@torch.no_grad()
def evaluate_policy(env: EnvBase, policy: TensorDictModuleBase | None, seeds: Sequence[int],
                    steps: int, scoring: str = "final") -> list[float]:
    """Play one episode per seed; the score of each.

    Args:
        env: the real env of the task, transformed to the policy's inputs
            (:class:`~ceeus_torchrl.offline.data.GoalObservation`).
        policy: the actor, played in its deterministic mode; ``None``:
            uniformly random actions (:func:`uniform_actions`, seeded by the
            episode's seed).
        seeds: one env seed per episode.
        steps: the episode length.
        scoring: how :func:`~ceeus_torchrl.metrics.episode_score` scores an episode.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from ceeus_torchrl.envs import PlaygroundEnv
        >>> from ceeus_torchrl.offline.data import GoalObservation
        >>> base = PlaygroundEnv(task="reach_agent")
        >>> env = TransformedEnv(base, GoalObservation(base.task_def, False))
        >>> len(evaluate_policy(env, None, [0, 1], steps=3))
        2
    """
    scores = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for seed in seeds:
            env.set_seed(seed)
            actor = uniform_actions(env, seed) if policy is None else policy
            rollout = env.rollout(steps, policy=actor, break_when_any_done=False)
            scores.append(float(episode_score(rollout.get(("next", SUCCESS)), scoring)))
    return scores


def uniform_actions(env: EnvBase, seed: int) -> Callable[[TensorDictBase], TensorDictBase]:
    """A policy of uniform random actions in the env's bounds, from its own generator
    seeded with ``seed``: the random baseline plays the same actions in every run."""
    spec = env.action_spec
    low, high = spec.space.low, spec.space.high
    generator = torch.Generator(device=low.device).manual_seed(seed)

    def act(tensordict: TensorDictBase) -> TensorDictBase:
        u = torch.rand(spec.shape, generator=generator, device=low.device, dtype=low.dtype)
        return tensordict.set(ACTION, low + (high - low) * u)
    return act

