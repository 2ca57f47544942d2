"""The collectors' planning policy, what it records per call, and an iteration's collection metrics."""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Transform

if TYPE_CHECKING:
    from ceeus_torchrl.models import EnsembleWorldModel
    from ceeus_torchrl.planners import ICEMPlanner


PLANNING_KEY = "planning"
"""Root key of what :class:`PlanningPolicy` records per step (never stored in the replay buffer)."""


def reward_scales(reward: torch.nn.Module | None) -> list[torch.Tensor]:
    """The scales a ``space="normalized"`` disagreement reward divides by now (none otherwise)."""
    module = getattr(reward, "module", None)
    scales = (getattr(module, name, None) for name in ("agent_scale", "object_scale"))
    scales = (getattr(s, "scale", s) for s in scales)  # a normaliser's current scale
    return [scale for scale in scales if isinstance(scale, torch.Tensor)]


def weights_fingerprint(model: torch.nn.Module, reward: torch.nn.Module | None = None) -> int:
    """A 52-bit hash of every parameter and buffer of ``model`` and ``reward``, and of
    ``reward``'s scales.

    Normalisers are buffers, so they count; so do the scale tensors a
    ``space="normalized"`` disagreement reward divides by (plain attributes)
    and an RND reward's networks and running statistics.
    Equal weights give equal fingerprints on any machine; 52 bits so that the
    value survives a float64 metric exactly.

    Examples:
        >>> import torch
        >>> net = torch.nn.Linear(2, 2)
        >>> before = weights_fingerprint(net)
        >>> with torch.no_grad():
        ...     _ = net.bias.add_(1.0)
        >>> before == weights_fingerprint(net), before < 2**52
        (False, True)
    """
    digest = hashlib.blake2b(digest_size=8)
    tensors = sorted(model.state_dict().items())
    tensors += [(f"reward.{i}", scale) for i, scale in enumerate(reward_scales(reward))]
    if reward is not None:  # an RND module's networks and statistics
        tensors += sorted((f"reward.{k}", v) for k, v in reward.state_dict().items())
    for name, tensor in tensors:
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return int.from_bytes(digest.digest(), "little") % 2**52


class PlanningPolicy(TensorDictModuleBase):
    """The collectors' policy: the iCEM planner, and what each call planned with.

    Next to the action it writes, under ``"planning"`` (batch of the input):
    ``fingerprint`` (:func:`weights_fingerprint` of the world model and reward
    the call used), ``time`` (the call's seconds, split evenly over the envs
    of the batch), ``best_cost`` (each env's lowest cost of the last CEM
    iteration) and ``nan_costs`` (the call's NaN candidate costs, split
    likewise). The world model and the reward are its registered
    submodules, so ``TensorDict.from_module(policy)`` is exactly their
    parameters and buffers (normalisers and an RND module's statistics
    included; the disagreement reward has none): the weights a collector
    sends to its workers.

    Args:
        planner: the :class:`~ceeus_torchrl.planners.ICEMPlanner` over ``model``.
        model: the world model the planner imagines with.
        reward: the planner's intrinsic reward (for ``space="normalized"`` it
            reads ``model``'s normalisers, :func:`make_intrinsic_reward`).
    """

    def __init__(self, planner: ICEMPlanner, model: EnsembleWorldModel,
                 reward: torch.nn.Module) -> None:
        super().__init__()
        self.model = model
        self.reward = reward
        # Not a submodule: the planner's world model and reward ARE these two.
        self.__dict__["planner"] = planner
        self.in_keys = list(planner.in_keys)
        self.out_keys = [*planner.out_keys, *((PLANNING_KEY, k) for k in
                                             ("fingerprint", "time", "best_cost", "nan_costs"))]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Every call: a weight sync writes through ``.data``, which no version
        # counter sees, so a cached hash could miss it.
        fingerprint = weights_fingerprint(self.model, self.reward)
        start = time.perf_counter()
        tensordict = self.planner(tensordict)
        seconds = time.perf_counter() - start
        batch, device = tensordict.batch_size, tensordict.device
        share = 1.0 / max(1, batch.numel())
        best = self.planner.last_plan.get("best_costs")
        best = (best[-1].reshape(*batch, 1).float() if best is not None
                else torch.full((*batch, 1), math.nan, device=device))
        tensordict.set(PLANNING_KEY, TensorDict({
            "fingerprint": torch.full((*batch, 1), fingerprint, dtype=torch.int64, device=device),
            "time": torch.full((*batch, 1), seconds * share, device=device),
            "best_cost": best,
            "nan_costs": torch.full((*batch, 1), self.planner.last_nan_cost_count * share,
                                    device=device),
        }, batch_size=batch, device=device))
        return tensordict


def planning_metrics(data: TensorDictBase, parallel: int, fingerprint: int | None) -> dict[str, float]:
    """Planner metrics of one iteration's collected ``data`` (any batch shape).

    ``time/planning`` is the summed planning time divided by ``parallel``
    (the workers that planned side by side), so it compares with the
    collection's wall time. ``collector/stale_weight_steps`` counts the steps
    planned with weights other than ``fingerprint`` (the trainer's, pushed
    before the collection): 0 unless a weight sync failed.
    """
    if PLANNING_KEY not in data.keys():  # policy=random
        return {"time/planning": 0.0, "planner/nan_costs": 0.0}
    info = data.get(PLANNING_KEY)
    out = {"time/planning": info.get("time").sum().item() / parallel,
           "planner/nan_costs": info.get("nan_costs").sum().round().item(),
           "planner/best_trajectory_cost": info.get("best_cost").mean().item()}
    if fingerprint is not None:
        out["collector/stale_weight_steps"] = float(
            (info.get("fingerprint") != fingerprint).sum().item())
    return out


class CollectionStats:
    """The collection metrics of one iteration, summed over its batches of episodes.

    An iteration is collected in rounds (one episode per env); a stopped run
    saves the rounds collected so far with :meth:`state_dict`, so the resumed
    iteration logs the metrics of all its episodes.
    """

    SUMMED = ("seconds", "time/planning", "planner/nan_costs", "collector/stale_weight_steps")

    def __init__(self, state: Mapping[str, float] | None = None) -> None:
        self.values: dict[str, float] = dict(state or {})

    def add(self, data: TensorDictBase, seconds: float, parallel: int,
            fingerprint: int | None) -> None:
        """Add one round: its collected ``data`` and wall ``seconds`` (:func:`planning_metrics`)."""
        metrics = {"seconds": seconds, **planning_metrics(data, parallel, fingerprint)}
        self.values["rounds"] = self.values.get("rounds", 0) + 1
        for key, value in metrics.items():
            self.values[key] = self.values.get(key, 0.0) + value

    def metrics(self) -> dict[str, float]:
        """The iteration's metrics: sums, the mean best cost, and the simulation time."""
        out = {k: v for k, v in self.values.items() if k in self.SUMMED}
        if "planner/best_trajectory_cost" in self.values:  # rounds are of equal size
            out["planner/best_trajectory_cost"] = (self.values["planner/best_trajectory_cost"]
                                                   / self.values["rounds"])
        out["time/simulation"] = out.pop("seconds", 0.0) - out.get("time/planning", 0.0)
        return out

    def state_dict(self) -> dict[str, float]:
        return dict(self.values)


class StepHook(Transform):
    """A transform that calls ``callback(number of envs stepped)`` after every env step.

    Appended to the in-process collection env, it moves the progress bar and
    raises :class:`~stopping.StopRequested` after the step during which a
    stop was asked for (its ``callback`` does both).
    """

    def __init__(self, callback: Callable[[int], None]) -> None:
        super().__init__()
        self.callback = callback

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.callback(max(1, next_tensordict.batch_size.numel()))
        return next_tensordict
