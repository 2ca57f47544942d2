"""The interface of the planner's tensor fast path.

An env that implements :class:`ImaginationEnv` (the
:class:`~ceeus_torchrl.envs.ObjectCentricModelEnv` does) is planned on plain
tensors with static shapes; :class:`~ceeus_torchrl.planners.ICEMPlanner`
plans any other env through ``env.rollout``.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from typing import Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs import EnvBase

__all__ = ["ImaginationEnv", "State", "StepFn", "implements_imagination"]

State = dict[NestedKey, torch.Tensor]
StepFn = Callable[[State, torch.Tensor], tuple[State, torch.Tensor]]


@runtime_checkable
class ImaginationEnv(Protocol):
    """What a planner's tensor fast path needs from a model env.

    ``ensemble_size`` is E. :meth:`expand_state` turns a real TensorDict of
    batch ``[*B]`` into the tensors ``{key: [*B, E, ...]}`` the models read;
    :meth:`imagine_step` advances them one step under a shared action
    ``[*B, A]`` and returns the reward ``[*B]`` (member mean) or ``[*B, E]``
    (per member); :meth:`imagine` runs the horizon (optionally with a
    replacement for :meth:`imagine_step`, e.g. its compiled form) and resets
    the reward's per-rollout context first; :meth:`prepared` lets the models
    precompute inference weights for a block of calls.
    """

    ensemble_size: int

    def expand_state(self, tensordict: TensorDictBase) -> State: ...

    def imagine_step(self, state: State, action: torch.Tensor) -> tuple[State, torch.Tensor]: ...

    def imagine(
        self, state: Mapping[NestedKey, torch.Tensor], actions: torch.Tensor, *,
        step: StepFn | None = None,
    ) -> torch.Tensor: ...

    def prepared(self, matmul_dtype: torch.dtype | None = None) -> AbstractContextManager: ...


def implements_imagination(env: EnvBase) -> bool:
    """Whether ``env`` itself implements :class:`ImaginationEnv`.

    Looked up statically (as Python 3.12's protocol check does), so that a
    ``TransformedEnv``, which forwards attributes to its base env, plans
    through ``env.rollout`` and its transforms on every Python version.
    :class:`~ceeus_torchrl.planners.ICEMPlanner` takes its fast path exactly
    when this holds.
    """
    names = ("ensemble_size", "expand_state", "imagine_step", "imagine", "prepared")
    return all(inspect.getattr_static(env, name, None) is not None for name in names)
