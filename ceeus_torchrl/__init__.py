"""CEE-US (Sancaktar, Blaes, Martius, NeurIPS 2022) as TorchRL components.

Sub-packages: :mod:`ceeus_torchrl.envs` (MuJoCo environments and the model-based
env), :mod:`ceeus_torchrl.models` (ensemble world models and their training),
:mod:`ceeus_torchrl.rewards` (intrinsic and task rewards),
:mod:`ceeus_torchrl.planners` (iCEM) and :mod:`ceeus_torchrl.metrics`.
"""

from __future__ import annotations

import ctypes.util
import os

# Headless MuJoCo rendering (videos only): EGL where the library exists, unless the
# user chose a backend. mujoco reads the variable once, when it is first imported,
# and fails on a backend that is missing, so never name one that is not there.
os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "disable")

__version__ = "0.1.0"
