"""How a planner rolls candidates out: the tensor fast path of an :class:`ImaginationEnv`,
its compiled step and GEMM precision, and ``env.rollout`` for any other env.

An env that implements :class:`ImaginationEnv` (the
:class:`~ceeus_torchrl.envs.ObjectCentricModelEnv` does) is planned on plain
tensors with static shapes, its step optionally ``torch.compile``'d
(:func:`imagined_step`); :class:`~ceeus_torchrl.planners.ICEMPlanner` plans
any other env through ``env.rollout`` (:func:`rollout_rewards`).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from typing import Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs import EnvBase

from ceeus_torchrl.compile import compile_or_none, warn_compile_fallback
from ceeus_torchrl.keys import REWARD_PER_MEMBER

__all__ = ["MATMUL_DTYPES", "ImaginationEnv", "State", "StepFn", "checked_matmul_dtype",
           "imagined_step", "implements_imagination", "rollout_rewards", "trajectory_costs"]

MATMUL_DTYPES = {"float32": None, "bfloat16": torch.bfloat16}
"""``matmul_dtype`` names and the GEMM dtype each selects (``None``: the model's own)."""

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


def imagined_step(env: EnvBase, compile: bool | Mapping | None, device: torch.device, *,
                  owner: str = "ICEMPlanner") -> StepFn | None:
    """The compiled ``env.imagine_step`` a planner rolls candidates with, or ``None`` (eager).

    ``compile=None`` compiles on CUDA only. Where compiling cannot apply (an
    env without the fast path, or one that steps a simulator outside torch:
    ``env.compilable`` False), ``compile=True`` warns once
    (:class:`~ceeus_torchrl.compile.CompileFallbackWarning`) and gives ``None``.
    A dict is passed to ``torch.compile`` (:func:`~ceeus_torchrl.compile.compile_or_none`).
    """
    fast, compilable = implements_imagination(env), getattr(env, "compilable", True)
    if compile is None:
        compile = device.type == "cuda" and fast and compilable
    elif compile and not fast:
        warn_compile_fallback(
            owner, f"{type(env).__name__} does not implement ImaginationEnv (e.g. "
            "ObjectCentricModelEnv), so candidates are rolled out with env.rollout, which has "
            "no step to compile", stacklevel=3)
        return None
    elif compile and not compilable:
        warn_compile_fallback(
            owner, f"{type(env).__name__} steps a simulator outside torch, so there is nothing "
            "to compile", stacklevel=3)
        return None
    return compile_or_none(env.imagine_step, compile, device, owner=owner) if compile else None


def checked_matmul_dtype(env: EnvBase, value: str | torch.dtype | None,
                         owner: str = "ICEMPlanner") -> torch.dtype | None:
    """The GEMM dtype ``value`` names (``None``: float32, the model's own), checked on ``env``.

    Raises ``ValueError`` for an unknown name, or for bfloat16 on an env whose
    models cannot prepare it (only an :class:`ImaginationEnv` can).
    """
    name = "float32" if value is None else str(value).removeprefix("torch.")
    if name not in MATMUL_DTYPES:
        raise ValueError(f"{owner}: matmul_dtype must be one of {sorted(MATMUL_DTYPES)}, "
                         f"got {value!r}")
    dtype = MATMUL_DTYPES[name]
    if dtype is not None:
        if not implements_imagination(env):
            raise ValueError(f"{owner}: matmul_dtype={value!r} needs an ImaginationEnv with "
                             "prepared(matmul_dtype=...) (ObjectCentricModelEnv)")
        with env.prepared(matmul_dtype=dtype):  # fails early if unsupported
            pass
    return dtype


class _ActionSequence:
    """``env.rollout`` policy that writes step ``t`` of precomputed actions."""

    def __init__(self, actions: torch.Tensor, action_key: NestedKey) -> None:
        self.actions, self.action_key, self.step = actions, action_key, 0

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.action_key, self.actions[:, :, self.step])
        self.step += 1
        return tensordict


def rollout_rewards(env: EnvBase, tensordict: TensorDictBase, batch: int, *,
                    action_key: NestedKey, action_shape: tuple[int, ...],
                    reward_key: NestedKey) -> Callable[[torch.Tensor], torch.Tensor]:
    """``actions [batch, n, H, A] -> rewards [batch, n, H, E or 1]`` through ``env.rollout``.

    Every candidate starts from the state of ``tensordict`` (batch ``[batch]``);
    rewards after the first ``done`` of a candidate do not count. Per-member
    rewards (``("next", REWARD_PER_MEMBER)``) keep their member dim.
    """
    base = tensordict.exclude("next", action_key)
    done_keys = [("next", *((k,) if isinstance(k, str) else k)) for k in env.done_keys
                 if (k if isinstance(k, str) else k[-1]) == "done"]
    per_member_key = ("next", REWARD_PER_MEMBER)

    def rewards(actions: torch.Tensor) -> torch.Tensor:
        num, horizon = actions.shape[1], actions.shape[2]
        start = base.unsqueeze(1).expand(batch, num).to_tensordict()
        rollout = env.rollout(
            max_steps=horizon, auto_reset=False, tensordict=start, break_when_any_done=False,
            policy=_ActionSequence(actions.reshape(batch, num, horizon, *action_shape), action_key))
        if rollout.batch_size[2] != horizon:
            raise ValueError("ICEMPlanner: env.rollout stopped before the planning horizon")
        per_member = per_member_key in rollout.keys(True)
        reward = rollout.get(per_member_key if per_member else reward_key)
        reward = reward.reshape(batch, num, horizon, -1)
        if done_keys:  # rewards after the first done do not count
            done = torch.stack([rollout.get(k).reshape(batch, num, horizon, -1).any(-1)
                                for k in done_keys], 0).any(0).long()
            reward = reward.masked_fill((done.cumsum(2) > done).unsqueeze(-1), 0.0)
        return reward if per_member else reward.sum(-1, keepdim=True)

    return rewards


def trajectory_costs(rewards: torch.Tensor, config) -> torch.Tensor:
    """Candidates' costs ``[Bf, n]`` from per-step rewards ``[Bf, n, H]`` or per member
    ``[Bf, n, H, E]``: each member's rewards reduced over the horizon (``sum``, or the best
    step, ``config.cost_along_trajectory``), then negated and averaged (paper §B)."""
    per_member = rewards if rewards.dim() == 4 else rewards.unsqueeze(-1)
    if config.cost_along_trajectory == "sum":
        trajectory = per_member.sum(2)
    else:
        start = 1 if config.best_skip_first else 0
        trajectory = per_member[:, :, start:].amax(2)
    return -trajectory.mean(-1)
