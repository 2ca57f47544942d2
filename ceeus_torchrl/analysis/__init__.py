"""Analyses of free play: uncertainty heatmaps (Figs. 3, S4, S5) and readable figures.

:mod:`~ceeus_torchrl.analysis.heatmaps` maps a world model's disagreement over
hypothetical agent (gripper) positions, :mod:`~ceeus_torchrl.analysis.heatmap_figures`
draws those maps; :mod:`~ceeus_torchrl.analysis.plots`
draws free-play runs and the multi-step prediction error. The metrics they
read are in :mod:`ceeus_torchrl.metrics`.
"""

from __future__ import annotations

from ceeus_torchrl.analysis.heatmap_figures import (
    heatmap_for_free_play,
    plot_heatmap,
    plot_heatmap_panel,
)
from ceeus_torchrl.analysis.heatmaps import Heatmap, disagreement_heatmap
from ceeus_torchrl.analysis.plots import plot_free_play, plot_multistep_error

__all__ = [
    "Heatmap",
    "disagreement_heatmap",
    "heatmap_for_free_play",
    "plot_free_play",
    "plot_heatmap",
    "plot_heatmap_panel",
    "plot_multistep_error",
]
