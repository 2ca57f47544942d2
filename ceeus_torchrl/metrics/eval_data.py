"""Evaluation data for world models: PLAYGROUND episodes of a directed random policy.

The policy picks a random object, drives towards it with a random offset of
+-0.15, pushes it for 10-50 steps and gives up after a patience of 40 approach
steps (docs/method.md, "Held-out model-test data"), so that objects move far more often than
under uniform random actions.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import step_mdp

from ceeus_torchrl.envs.playground import PlaygroundEnv
from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC


class DirectedRandomPolicy:
    """Drives to a random object (random offset +-0.15), then pushes it for 10-50 steps.

    Args:
        rng: numpy generator.
        gain: proportional gain from position error to action.
        contact: agent-object distance at which pushing starts.
        patience: approach steps before switching to another object.
        noise: std of the Gaussian action noise.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        gain: float = 4.0,
        contact: float = 0.3,
        patience: int = 40,
        noise: float = 0.2,
    ) -> None:
        self.rng, self.gain, self.contact, self.patience, self.noise = (
            rng,
            gain,
            contact,
            patience,
            noise,
        )
        self.target = -1

    def reset(self, num_objects: int) -> None:
        self.num_objects = num_objects
        self._new_target()

    def _new_target(self) -> None:
        self.target = int(self.rng.integers(self.num_objects))
        self.offset = self.rng.uniform(-0.15, 0.15, size=2)
        self.phase, self.count = "approach", 0

    def __call__(self, agent: np.ndarray, objects: np.ndarray) -> np.ndarray:
        pos, obj = agent[:2], objects[self.target, :2]
        if self.phase == "approach":
            self.count += 1
            if np.linalg.norm(obj - pos) < self.contact:
                self.phase, self.count = "push", int(self.rng.integers(10, 51))
            elif self.count > self.patience:
                self._new_target()
                obj = objects[self.target, :2]
        if self.phase == "approach":
            direction = obj + self.offset - pos
        else:
            direction = obj - pos
            direction = direction / max(np.linalg.norm(direction), 1e-6) * 0.5
            self.count -= 1
            if self.count <= 0:
                self._new_target()
        action = self.gain * direction + self.noise * self.rng.standard_normal(2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def directed_random_episodes(episodes: int, seed: int, **env_kwargs) -> TensorDict:
    """Episodes of :class:`DirectedRandomPolicy` in free-play PLAYGROUND.

    The original's model-test set is 50 such episodes of 200 steps with env
    seed 10 (docs/method.md, "Held-out model-test data").

    Args:
        episodes: number of episodes.
        seed: seed of the env and of the policy.
        **env_kwargs: passed to :class:`~ceeus_torchrl.envs.PlaygroundEnv`.

    Returns:
        Transitions in the collector layout, batch ``[episodes, steps]``.

    Examples:
        >>> data = directed_random_episodes(1, seed=10, max_episode_steps=5)
        >>> data.batch_size
        torch.Size([1, 5])
    """
    env = PlaygroundEnv(seed=seed, **env_kwargs)
    policy = DirectedRandomPolicy(np.random.default_rng(seed))
    out = []
    for _ in range(episodes):
        td = env.reset()
        policy.reset(env.num_objects)
        steps = []
        for _ in range(env.max_episode_steps):
            a = policy(td[AGENT_OBS].numpy(), td[OBJECTS_OBS].numpy())
            td.set(ACTION, torch.from_numpy(a))
            td = env.step(td)
            steps.append(
                td.select(
                    AGENT_OBS,
                    OBJECTS_OBS,
                    OBJECTS_STATIC,
                    ACTION,
                    ("next", *AGENT_OBS),
                    ("next", *OBJECTS_OBS),
                )
            )
            td = step_mdp(td)
        out.append(torch.stack(steps))
    env.close()
    return torch.stack(out)




def uniform_random_episodes(env: Any, episodes: int, seed: int) -> TensorDictBase:
    """Full episodes of ``env`` under uniform random actions (a held-out model-test set).

    The actions come from a torch generator seeded with ``seed``, so a fresh env
    with the same seed gives the same set on every call.

    Args:
        env: a real env with a bounded ``action_spec``.
        episodes: number of episodes, each ``env.max_episode_steps`` long.
        seed: seed of the actions' generator.

    Returns:
        The transitions, batch ``[episodes, T]``.

    Examples:
        >>> env = PlaygroundEnv(seed=0, max_episode_steps=3)
        >>> uniform_random_episodes(env, 2, seed=0)["action"].shape
        torch.Size([2, 3, 2])
    """
    generator = torch.Generator().manual_seed(seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high

    def policy(td: TensorDictBase) -> TensorDictBase:
        a = torch.rand(env.action_spec.shape, generator=generator)
        return td.set("action", low + (high - low) * a)

    return torch.stack(
        [
            env.rollout(env.max_episode_steps, policy, break_when_any_done=False)
            for _ in range(episodes)
        ]
    )


__all__ = ["DirectedRandomPolicy", "directed_random_episodes", "uniform_random_episodes"]
