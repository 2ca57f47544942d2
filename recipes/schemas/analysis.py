"""The analysis recipes' schemas: ``analyse.py``, ``plots.py`` and ``heatmaps.py``."""


from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, ClassVar

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from ceeus_torchrl.metrics.prediction_error import ERRORS, PREDICTIONS
from ceeus_torchrl.sections import (
    at_least,
    check_choices,
    choices,
    require,
)
from schemas.common import BudgetedConfig

Prediction = choices("Prediction", PREDICTIONS, __name__)
ErrorKind = choices("ErrorKind", ERRORS, __name__)
Spread = choices("Spread", ("minmax", "std"), __name__)
Velocity = choices("Velocity", ("zero", "recorded"), __name__)
Reduction = choices("Reduction", ("mean", "max"), __name__)

ANALYSE_BUDGETS: dict[str, dict[str, int]] = {
    "paper": {"episodes": 50, "horizon": 50},  # supplementary §D: 50 rollouts, H = 50
    "smoke": {"episodes": 2, "horizon": 10, "episode_length": 20},
}
"""``analyse.py``'s held-out set and horizon per ``budget=`` option (where not given)."""


@dataclass
class AnalyseConfig(BudgetedConfig):
    """``analyse.py``: the multi-step prediction error of checkpoints (Fig. S6).

    ``checkpoints``: checkpoint files, free-play run directories (their
    ``checkpoints/model_latest.pt``) or ``pretrained:NAME``, all of one env;
    ``labels``: their names in the table and figure (default: the model
    class and the checkpoint). ``episodes`` held-out episodes of
    ``episode_length`` steps (``None``: the budget's; the env's held-out
    length) from the env's held-out generator with env seed ``seed`` (the
    free-play held-out seed 10), ``horizon`` open-loop steps from every
    ``stride`` steps (``None``: non-overlapping windows). ``prediction`` and
    ``error``: see ``multistep_prediction_error``. ``budget`` is the
    ``budget=`` option (``paper``: 50 episodes, horizon 50; ``smoke``: tiny).
    """

    checkpoints: list[str] = MISSING
    labels: list[str] | None = None
    episodes: int | None = None
    episode_length: int | None = None
    horizon: int | None = None
    stride: int | None = None
    seed: int = 10
    prediction: Prediction = "ensemble_mean"
    error: ErrorKind = "squared"
    device: str = "cpu"
    num_threads: int | None = 1
    output_dir: str = "runs/analyse/${now:%Y%m%d-%H%M%S}"
    BUDGETS: ClassVar[dict[str, dict[str, Any]]] = ANALYSE_BUDGETS

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choices(self)
        require(self, len(self.checkpoints) > 0, "checkpoints",
                 "a non-empty list of checkpoints, run directories or pretrained:NAME")
        if self.labels is not None:
            require(self, len(self.labels) == len(self.checkpoints), "labels",
                     f"a list of {len(self.checkpoints)} names, one per checkpoint")
        require(self, re.fullmatch(r"cpu|cuda(:\d+)?", self.device) is not None,
                 "device", "'cpu', 'cuda' or 'cuda:N'")
        at_least(self, 0, "seed")
        for name in ("episodes", "episode_length", "horizon", "stride", "num_threads"):
            if getattr(self, name) is not None:
                at_least(self, 1, name)
        length, horizon = self.resolved("episode_length"), self.resolved("horizon")
        if length is not None:
            require(self, length >= horizon, "episode_length", f">= horizon ({horizon})")


def register_analyse() -> None:
    """Store ``analyse.py``'s schema."""
    ConfigStore.instance().store(name="analyse_schema", node=OmegaConf.structured(AnalyseConfig))


@dataclass
class PlotsConfig:
    """``plots.py``: the free-play figure of finished or stopped runs.

    ``runs``: free-play run directories; runs of one method (same env,
    model, policy and intrinsic reward) are its seeds, drawn as their mean
    with ``spread`` shaded (``minmax``: the seeds' range; ``std``: ±1 std).
    """

    runs: list[str] = MISSING
    spread: Spread = "minmax"
    title: str | None = None
    output_dir: str = "runs/plots/${now:%Y%m%d-%H%M%S}"

    def __post_init__(self) -> None:
        require(self, len(self.runs) > 0, "runs", "a non-empty list of free-play run directories")
        check_choices(self)


def register_plots() -> None:
    """Store ``plots.py``'s schema."""
    ConfigStore.instance().store(name="plots_schema", node=OmegaConf.structured(PlotsConfig))


HEATMAP_BUDGETS: dict[str, dict[str, Any]] = {
    "paper": {"compile": True},
    "smoke": {"cells": 16, "num_actions": 2, "compile": False},  # a compile would take longer
}
"""``heatmaps.py``'s values per ``budget=`` option (where not given)."""


@dataclass
class HeatmapConfig(BudgetedConfig):
    """``heatmaps.py``: uncertainty heatmaps of world-model checkpoints (Figs. 3, S4, S5).

    ``checkpoints``: checkpoint files, free-play run directories (all their
    ``checkpoints/model_iter_*.pt``, or those of ``iterations``) or
    ``pretrained:NAME``, all of one env. ``seed``: the env seed of the
    recorded state (the env's reset state: objects where the env places
    them; also seeds CONSTRUCTION's random actions). ``num_objects``: its
    object count (``None``: the first run directory's own free-play objects,
    else the env's free-play default). ``bin_size`` (m), ``num_actions``,
    ``half_extent`` (m): ``None`` takes the library's defaults (PLAYGROUND:
    r/10 = 1 cm, 8 unit actions, the whole floor +-2 m; CONSTRUCTION: 2 cm,
    100 random actions, 80 cm square around the gripper). ``cells``: cells
    per side, overriding ``bin_size`` (``2 half_extent / cells``).
    ``velocity``: the placed agent at rest (``zero``) or with the recorded
    velocity. ``reduction``: ``mean`` or ``max`` over the actions.
    ``shared_scale``: one colour scale for the panel. ``compile``:
    ``torch.compile`` the evaluation of a chunk of cells (about 1.8x faster
    after a 10-30 s compile; ``None``: the budget's, on for ``paper``).
    ``budget``: ``smoke`` gives 16 x 16 cells, 2 actions and no compile where
    ``cells``, ``num_actions`` and ``compile`` are not given.
    """

    checkpoints: list[str] = MISSING
    iterations: list[int] | None = None
    seed: int = 0
    num_objects: int | None = None
    bin_size: float | None = None
    cells: int | None = None
    num_actions: int | None = None
    half_extent: float | None = None
    velocity: Velocity = "zero"
    reduction: Reduction = "mean"
    shared_scale: bool = True
    chunk_size: int = 2048
    compile: bool | None = None
    device: str = "cpu"
    num_threads: int | None = 1
    output_dir: str = "runs/heatmaps/${now:%Y%m%d-%H%M%S}"
    BUDGETS: ClassVar[dict[str, dict[str, Any]]] = HEATMAP_BUDGETS

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self, len(self.checkpoints) > 0, "checkpoints",
                 "a non-empty list of checkpoints, run directories or pretrained:NAME")
        at_least(self, 0, "seed")
        at_least(self, 1, "chunk_size")
        for name in ("num_objects", "cells", "num_actions", "num_threads"):
            if getattr(self, name) is not None:
                at_least(self, 1, name)
        for name in ("bin_size", "half_extent"):
            if getattr(self, name) is not None:
                require(self, getattr(self, name) > 0, name, "> 0 (metres)")
        check_choices(self)
        require(self, re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device) is not None,
                 "device", "'auto', 'cpu', 'cuda' or 'cuda:N'")


def register_heatmaps() -> None:
    """Store ``heatmaps.py``'s schema."""
    ConfigStore.instance().store(name="heatmaps_schema", node=OmegaConf.structured(HeatmapConfig))


# ------------------------------------------------------------- offline RL
