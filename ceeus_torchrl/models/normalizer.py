"""Exact running input/target normalisers stored as module buffers."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["RunningNormalizer"]


class RunningNormalizer(nn.Module):
    """Per-feature mean/std over all data seen so far, merged exactly (Chan/Welford).

    Statistics are kept in float64 buffers (``count``, ``mean``, ``m2``), so
    they travel with the owning module's ``state_dict``; the float32 ``loc``
    and ``scale`` used by :meth:`normalize` are refreshed on every update.
    Features whose std is below ``min_std`` (constant dims, e.g. object
    colours of a single type) get scale 1. Before any data, loc 0 and scale 1.

    Running mode is :meth:`update` with each new chunk; the full-buffer mode
    of the original CONSTRUCTION configs is :meth:`reset` followed by one
    :meth:`update` on the whole buffer. Both give the same statistics.

    Args:
        dim: number of features (last dim of the data).
        count_init: phantom zero samples the statistics start with. The
            original PLAYGROUND normaliser starts its count at 1 (docs/deviations.md
            D20): ``count_init=1`` with ``ddof=0`` reproduces it.
        ddof: delta degrees of freedom of the std (0: population, 1: unbiased,
            as the original CONSTRUCTION full-buffer recompute).
        min_std: stds below this are replaced by 1.

    Examples:
        >>> norm = RunningNormalizer(2)
        >>> norm.update(torch.tensor([[0.0, 1.0], [2.0, 1.0]]))
        >>> norm.loc, norm.scale
        (tensor([1., 1.]), tensor([1., 1.]))
        >>> norm.normalize(torch.tensor([3.0, 1.0]))
        tensor([2., 0.])
    """

    def __init__(
        self, dim: int, *, count_init: int = 0, ddof: int = 0, min_std: float = 1e-6
    ) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        if count_init < 0 or ddof < 0:
            raise ValueError(
                f"count_init and ddof must be >= 0, got {count_init}, {ddof}"
            )
        self.dim = int(dim)
        self.count_init = int(count_init)
        self.ddof = int(ddof)
        self.min_std = float(min_std)
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("m2", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))
        self.reset()

    @torch.no_grad()
    def reset(self) -> None:
        """Forget all data (back to ``count_init`` phantom zeros)."""
        self.count.fill_(float(self.count_init))
        self.mean.zero_()
        self.m2.zero_()
        self._refresh()

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge a chunk ``x`` of shape ``[..., dim]`` into the statistics."""
        if x.shape[-1] != self.dim:
            raise ValueError(
                f"expected last dim {self.dim}, got shape {tuple(x.shape)}"
            )
        flat = x.detach().reshape(-1, self.dim).to(self.mean.device, torch.float64)
        n_b = flat.shape[0]
        if n_b == 0:
            return
        mean_b = flat.mean(0)
        m2_b = (flat - mean_b).square().sum(0)
        n_a = self.count.clone()
        n = n_a + n_b
        delta = mean_b - self.mean
        self.mean.add_(delta * (n_b / n))
        self.m2.add_(m2_b + delta.square() * (n_a * n_b / n))
        self.count.copy_(n)
        self._refresh()

    @property
    def std(self) -> torch.Tensor:
        """The float64 std (before the ``min_std`` guard); ones without enough data."""
        denom = self.count - self.ddof
        if float(denom) <= 0:
            return torch.ones_like(self.mean)
        return (self.m2 / denom).clamp_min(0.0).sqrt()

    def _refresh(self) -> None:
        std = self.std
        std = torch.where(std < self.min_std, torch.ones_like(std), std)
        self.loc.copy_(self.mean.to(self.loc.dtype))
        self.scale.copy_(std.to(self.scale.dtype))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - loc) / scale`` over the last dim."""
        return (x - self.loc) / self.scale

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """``x * scale + loc`` over the last dim."""
        return torch.addcmul(self.loc, x, self.scale)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, count_init={self.count_init}, ddof={self.ddof}"
