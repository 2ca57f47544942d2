"""The iCEM planner: settings (:class:`ICEMConfig`), the pure loop, the TorchRL module, colored noise."""

from __future__ import annotations

from ceeus_torchrl.planners.colored_noise import colored_noise, colored_noise_actions
from ceeus_torchrl.planners.config import ICEMConfig
from ceeus_torchrl.planners.icem import ICEMPlanner
from ceeus_torchrl.planners.icem_loop import ICEMResult, icem_optimize
from ceeus_torchrl.planners.imagination import ImaginationEnv, implements_imagination

__all__: list[str] = [
    "ICEMConfig",
    "ICEMPlanner",
    "ICEMResult",
    "ImaginationEnv",
    "colored_noise",
    "colored_noise_actions",
    "icem_optimize",
    "implements_imagination",
]
