"""The free-play collection envs: a batch of envs that step together, their seeds, their data."""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, InitTracker, SerialEnv, TransformedEnv

from ceeus_torchrl.collection.policy import PLANNING_KEY
from ceeus_torchrl.envs.factory import make_env


def make_collection_env(env: str, *, device: torch.device | str, seed: int, num_envs: int,
                        max_episode_steps: int, **env_kwargs) -> TransformedEnv:
    """``num_envs`` free-play envs of ``env`` that step together, with ``InitTracker``.

    One env is :func:`make_env`'s (batch ``[]``); more are a TorchRL
    ``SerialEnv`` (batch ``[num_envs]``) seeded the TorchRL way,
    ``SerialEnv.set_seed(seed)``: env 0 gets ``seed``, each next env the seed
    its predecessor's ``set_seed`` returns (:func:`env_seeds`), so the envs
    are distinct, independent and deterministic, and env 0 is the one-env run's.
    """
    from torchrl.envs import SerialEnv, TransformedEnv

    if num_envs == 1:
        return make_env(env, "free_play", device=device, seed=seed,
                        max_episode_steps=max_episode_steps, **env_kwargs)
    factory = functools.partial(_free_play_env, env, torch.device(device), max_episode_steps,
                                env_kwargs)
    batched = SerialEnv(num_envs, factory)
    batched.set_seed(seed)
    return TransformedEnv(batched, InitTracker())


def _free_play_env(env: str, device: torch.device, max_episode_steps: int,
                   env_kwargs: Mapping) -> EnvBase:
    # Unseeded: SerialEnv.set_seed seeds it (a picklable factory, not a lambda).
    return make_env(env, "free_play", device=device, seed=None,
                    max_episode_steps=max_episode_steps, **env_kwargs).base_env


def env_seeds(env: EnvBase, seed: int, count: int) -> list[int]:
    """The seeds of ``count`` envs seeded together from ``seed``, as ``SerialEnv.set_seed`` gives them.

    ``seed``, then for each next env what ``EnvBase.set_seed`` of its
    predecessor's seed returns (TorchRL's chain). Computed with ``env``
    (a free-play env), whose generator is left as it was.
    """
    base = base_envs(env)[0]
    state = base.rng_state()
    seeds = [int(seed)]
    for _ in range(count - 1):
        seeds.append(int(base.set_seed(seeds[-1])))
    base.set_rng_state(state)
    return seeds


def stream_seed(seed: int, start_iteration: int, rounds: int = 0) -> int:
    """The seed of the env and planner streams of a run segment that starts at ``start_iteration``.

    ``seed`` for a new run. A resumed run whose streams were not saved (a
    scaled-out collector's live in its workers) starts new streams from
    ``(seed, start_iteration)``, or ``(seed, start_iteration, rounds)`` when
    it resumes after ``rounds`` rounds of episodes of that iteration, rather
    than replaying episodes already collected.

    Examples:
        >>> stream_seed(3, 0), stream_seed(3, 5) == stream_seed(3, 5) != stream_seed(3, 6)
        (3, True)
        >>> stream_seed(3, 5) != stream_seed(3, 5, rounds=1)
        True
    """
    if start_iteration == 0 and rounds == 0:
        return int(seed)
    entropy = [int(seed), int(start_iteration), *([int(rounds)] if rounds else [])]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def base_envs(env: EnvBase) -> list:
    """The MuJoCo envs inside a collection env (one, or a ``SerialEnv``'s, in order)."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    if isinstance(base, SerialEnv):
        if base.is_closed:
            base.start()
        return list(base._envs)
    return [base]


def flat_transitions(data: TensorDictBase) -> TensorDictBase:
    """A batch of collected transitions as the replay buffer stores them: ``[N]``, episode-contiguous.

    Collectors return ``[T]`` (one env), ``[K, T]`` (a batched env) or
    ``[W, K, T]`` (workers stacked); flattening in that order keeps each
    env's stream, and so each full-length episode, contiguous. The
    collector's bookkeeping and the planner's records are dropped.
    """
    data = data.exclude("collector", PLANNING_KEY)
    data.names = None  # collectors name the time dim; the buffer does not
    return data.reshape(-1)
