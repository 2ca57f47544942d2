"""ceeus_torchrl.planners."""

from __future__ import annotations

from ceeus_torchrl.planners.colored_noise import colored_noise, colored_noise_actions
from ceeus_torchrl.planners.icem import ICEMPlanner, icem_settings

__all__: list[str] = [
    "ICEMPlanner",
    "colored_noise",
    "colored_noise_actions",
    "icem_settings",
]
