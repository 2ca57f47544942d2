"""ceeus_torchrl.rewards."""

from __future__ import annotations

__all__: list[str] = []
