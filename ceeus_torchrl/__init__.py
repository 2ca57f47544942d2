"""CEE-US (Sancaktar, Blaes, Martius, NeurIPS 2022) as TorchRL components.

Sub-packages: :mod:`ceeus_torchrl.envs` (MuJoCo environments and the model-based
env), :mod:`ceeus_torchrl.models` (ensemble world models and their training),
:mod:`ceeus_torchrl.rewards` (intrinsic and task rewards),
:mod:`ceeus_torchrl.planners` (iCEM) and :mod:`ceeus_torchrl.metrics`.
"""

from __future__ import annotations

__version__ = "0.1.0"
