"""``evaluate.py``'s schema: :class:`EvaluateConfig` (runs x checkpoints x tasks)."""


from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from ceeus_torchrl.planners import ICEMConfig
from ceeus_torchrl.sections import (
    Counting,
    PlannerOptions,
    RaySection,
    at_least,
    check_choices,
    choices,
    require,
)
from ceeus_torchrl.tasks.base import ENVS
from schemas.common import optional_fields

PlannerOverrides = dataclasses.make_dataclass(
    "PlannerOverrides", optional_fields(ICEMConfig),
    namespace={"__doc__": (
        "``evaluate.py``'s planner: :class:`ICEMConfig`'s fields, each ``None`` (the task's "
        "own value: the original configs, Table S4 with ``profile=paper``) unless set, "
        "which overrides it in every task.")},
)
Forms = choices("Forms", ("published", "paper"), __name__)
EnvName = choices("EnvName", ENVS, __name__)


@dataclass
class EvaluateConfig:
    """``evaluate.py``: free-play runs x checkpoints x tasks, to Tables S5/S6 and Fig. S10.

    ``runs``: free-play run directories (or checkpoint files, ``pretrained:NAME``);
    runs of one method (same policy and model) with different seeds are
    its seeds. ``tasks``: task names of the runs' env, each optionally with
    an object count (``push:6``; default: the task's own). ``iterations``:
    the free-play iterations whose checkpoints are evaluated (``None``: all
    of them). ``seed``: episode ``e`` uses seed ``seed + e`` (``None``: each
    task's evaluation seed). ``forms``: ``published`` (the reward and
    success forms behind the paper's numbers) or ``paper`` (its text).
    ``counting``: how often a success must occur for pick & place and stacking
    episodes to count it: ``total`` (on more than 5 steps in all, the original's
    evaluation) or ``consecutive`` (in a row). ``workers``: parallel episode players; 1 (the default) plays in this
    process, more run as Ray actors on ``ray.address`` (a local cluster by
    default), each with ``worker_threads`` torch threads. Not the default
    because Ray's own servers listen on every network interface.
    """

    runs: list[str] = MISSING
    tasks: list[str] = MISSING
    env: EnvName | None = None  # the runs' env; needed when runs hold only ground_truth, do_nothing
    iterations: list[int] | None = None
    episodes: int = 100
    episode_length: int | None = None  # None: each task's own (push: 500; 700 above 5 objects)
    seed: int | None = None
    forms: Forms = "published"
    counting: Counting = "total"
    planner: Any = field(default_factory=PlannerOverrides)
    planner_options: PlannerOptions = field(default_factory=PlannerOptions)
    workers: int = 1
    worker_threads: int = 1
    device: str = "cpu"
    ray: RaySection = field(default_factory=RaySection)
    output_dir: str = "runs/evaluate/${now:%Y%m%d-%H%M%S}"

    def __post_init__(self) -> None:
        check_choices(self)
        require(self, len(self.runs) > 0, "runs", "a non-empty list of free-play runs")
        require(self, len(self.tasks) > 0, "tasks", "a non-empty list such as [push, push:6]")
        at_least(self, 1, "episodes", "worker_threads")
        require(self, re.fullmatch(r"cpu|cuda(:\d+)?", self.device) is not None,
                 "device", "'cpu', 'cuda' or 'cuda:N'")
        if self.seed is not None:
            at_least(self, 0, "seed")
        if self.episode_length is not None:
            at_least(self, 1, "episode_length")
        at_least(self, 1, "workers")

    @property
    def planner_settings(self) -> dict[str, Any]:
        """The :class:`ICEMConfig` fields set on the command line (``profile`` included)."""
        return {f.name: getattr(self.planner, f.name) for f in dataclasses.fields(ICEMConfig)
                if getattr(self.planner, f.name) is not None}


def register_evaluate() -> None:
    """Store ``evaluate.py``'s schema."""
    ConfigStore.instance().store(name="evaluate_schema", node=OmegaConf.structured(EvaluateConfig))


# ------------------------------------------------------------- heatmaps
