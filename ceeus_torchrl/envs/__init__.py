"""Object-centric MuJoCo environments (TorchRL ``EnvBase``) and the model-based env."""

from __future__ import annotations

__all__: list[str] = []
