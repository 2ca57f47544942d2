"""What iCEM keeps between calls for every env of a batch: the warm-started mean, the
kept elites, and one seeded generator per env."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Bounded, TensorSpec

RESET_KEYS: tuple[NestedKey, ...] = ("is_init", "_reset", "reset", "done")
"""Input entries whose True value starts an env's plan afresh (TorchRL's ``InitTracker`` writes ``is_init``)."""


def action_bounds(spec: TensorSpec) -> dict[str, torch.Tensor]:
    """``low``, ``high``, their midpoint ``mid`` and half range ``half``, flat ``[A]``
    (an unbounded spec: infinite bounds, mid 0, half range 1)."""
    device = spec.device if spec.device is not None else torch.device("cpu")
    dtype = spec.dtype if spec.dtype.is_floating_point else torch.get_default_dtype()
    numel = int(math.prod(spec.shape)) if tuple(spec.shape) else 1
    if isinstance(spec, Bounded):
        low = spec.space.low.to(device, dtype).reshape(-1)
        high = spec.space.high.to(device, dtype).reshape(-1)
        return {"low": low, "high": high, "mid": (low + high) / 2, "half": (high - low) / 2}
    low = torch.full((numel,), -math.inf, device=device, dtype=dtype)
    return {"low": low, "high": -low, "mid": torch.zeros_like(low), "half": torch.ones_like(low)}


class PlanState:
    """The planning state of a batch of envs.

    Env ``i`` of a batch draws from a generator seeded ``seed + i``, so a
    batch plans as each env alone with seed ``seed + i`` would.

    Args:
        seed: the base seed of the generators.
        horizon: the planning horizon H.
        num_reused: how many elites are kept for the next call.
        initial_mean: ``(batch) -> [batch, H, A]``, the mean a fresh plan starts from.
    """

    def __init__(self, seed: int, horizon: int, num_reused: int, initial_mean) -> None:
        self.horizon, self.num_reused, self.initial_mean = horizon, num_reused, initial_mean
        self.seed = int(seed)
        self.generators: list[torch.Generator] = []
        self.forget()

    def forget(self, mask: torch.Tensor | None = None) -> None:
        """Forget the warm start of the envs where ``mask`` is True (``None``: of all)."""
        if mask is None or self.mean is None:
            self.mean: torch.Tensor | None = None
            self.elites: torch.Tensor | None = None
            self.has_elites: torch.Tensor | None = None
            self.batch_shape: torch.Size | None = None
            return
        mask = mask.reshape(-1).to(self.mean.device, torch.bool)
        self.mean = torch.where(mask[:, None, None], self.initial_mean(1), self.mean)
        self.has_elites = self.has_elites & ~mask

    def reseed(self, seed: int) -> None:
        """Restart the generators from ``seed`` (env ``i`` of a batch: ``seed + i``)."""
        self.seed = int(seed)
        self.generators = []

    def generator(self, index: int, device: torch.device) -> torch.Generator:
        """Env ``index``'s generator on ``device`` (a move to another device restarts the streams)."""
        if self.generators and self.generators[0].device != device:
            self.generators = []
        while len(self.generators) <= index:
            gen = torch.Generator(device=device)
            gen.manual_seed(self.seed + len(self.generators))
            self.generators.append(gen)
        return self.generators[index]

    def prepare(self, tensordict: TensorDictBase, batch: int, action_numel: int,
                device: torch.device, dtype: torch.dtype) -> torch.Tensor | None:
        """Start fresh on a new batch shape or device (``None``); else the bool mask of
        the envs whose episode just began (the caller forgets their plans), or ``None``."""
        if self.mean is None or self.batch_shape != tensordict.batch_size or self.mean.device != device:
            self.mean = self.initial_mean(batch)
            self.elites = torch.zeros(batch, self.num_reused, self.horizon, action_numel,
                                      device=device, dtype=dtype)
            self.has_elites = torch.zeros(batch, dtype=torch.bool, device=device)
            self.batch_shape = tensordict.batch_size
            return None
        flags = [flag.reshape(batch, -1).any(-1)
                 for flag in (tensordict.get(key, None) for key in RESET_KEYS) if flag is not None]
        return torch.stack(flags, 0).any(0) if flags else None

    def state_dict(self) -> dict[str, Any]:
        """Generator states and the warm start: tensors, numbers and ``None`` only
        (``torch.load(weights_only=True)`` reads it)."""
        return {
            "seed": self.seed,
            "generators": [g.get_state() for g in self.generators],
            "mean": self.mean,
            "elites": self.elites,
            "has_elites": self.has_elites,
            "batch_shape": None if self.batch_shape is None else list(self.batch_shape),
        }

    def load_state_dict(self, state: Mapping[str, Any], device: torch.device) -> None:
        """Restore :meth:`state_dict`'s state, its tensors on ``device``."""
        self.reseed(state["seed"])
        for index, gen_state in enumerate(state["generators"]):
            self.generator(index, device).set_state(gen_state)
        self.mean, self.elites, self.has_elites = (
            None if state[key] is None else state[key].to(device)
            for key in ("mean", "elites", "has_elites"))
        shape = state["batch_shape"]
        self.batch_shape = None if shape is None else torch.Size(shape)
