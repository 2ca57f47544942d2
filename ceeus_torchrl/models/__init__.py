"""ceeus_torchrl.models."""

from __future__ import annotations

__all__: list[str] = []
