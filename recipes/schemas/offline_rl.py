"""``offline_rl.py``'s schema: :class:`OfflineRLConfig` and its HER section."""


from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, ClassVar

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from ceeus_torchrl.offline.data import HER_STRATEGIES
from ceeus_torchrl.sections import (
    WandbSection,
    at_least,
    check_choices,
    choices,
    require,
)
from ceeus_torchrl.tasks import get_task, task_names
from schemas.common import BudgetedConfig, LoggerName

OFFLINE_RL_BUDGETS: dict[str, dict[str, Any]] = {
    "paper": {"steps": 200_000, "eval_every": 5_000, "eval_episodes": 50, "test_episodes": 100},
    "smoke": {"steps": 40, "eval_every": 20, "eval_episodes": 2, "test_episodes": 2},
}
"""``offline_rl.py``'s loop sizes per ``budget=`` option (where not given)."""

OFFLINE_RL_ENVS = ("playground", "construction")
OfflineRLEnv = choices("OfflineRLEnv", OFFLINE_RL_ENVS, __name__)
HERStrategy = choices("HERStrategy", HER_STRATEGIES, __name__)
"""The envs of the offline-RL study (§C.5)."""

HER_DEFAULTS = {"playground": "future", "construction": "none"}
"""Each env's relabelling strategy: HER in PLAYGROUND (Table S8b), none in CONSTRUCTION."""


@dataclass
class HERSection:
    """Hindsight relabelling (TorchRL's ``HERReplayBuffer``).

    ``strategy``: ``future`` | ``final`` | ``episode`` | ``random`` | ``none``
    (``None``: the env's, :data:`HER_DEFAULTS`); ``replay_k``: relabelled
    transitions per original one, a share ``k / (k + 1)`` of every batch.
    """

    strategy: HERStrategy | None = None
    replay_k: int = 4

    def __post_init__(self) -> None:
        check_choices(self)
        at_least(self, 0, "replay_k")


@dataclass
class OfflineRLConfig(BudgetedConfig):
    """``offline_rl.py``: CQL on free-play data, per task and dataset (§C.5, Table S8).

    ``datasets``: finished (or stopped) free-play run directories of
    ``env``, all with the same objects; ``labels``: their names in the table
    (default: the free-play method, with the run's seed where two share
    one). ``transitions``: the first ``transitions`` of every dataset
    (``None``: as many as the smallest holds, so every dataset is the same
    size, as in the paper). ``tasks``: goal tasks of ``env``
    (``reach_agent``, ``move_object``; ``reach_ee``, ``move_block``).
    ``relative_positions``: add the objects' positions relative to the end
    effector to the flat state (``None``: in CONSTRUCTION, as the paper).
    Every ``eval_every`` gradient steps the policy plays ``eval_episodes``
    episodes (seeds ``eval_seed + e``); the best of these evaluations is the
    selected policy (early stopping, as the paper), and training stops
    after ``patience`` evaluations without improvement (``None``: never
    early). The selected policy and uniformly random actions then play
    ``test_episodes`` other episodes (seeds ``eval_seed + 1_000_000 + e``):
    the table's numbers. ``steps``, ``eval_every`` and the episode counts
    ``None``: the ``budget``'s.
    """

    env: OfflineRLEnv = MISSING
    tasks: list[str] = MISSING
    datasets: list[str] = MISSING
    labels: list[str] | None = None
    transitions: int | None = None
    relative_positions: bool | None = None
    her: HERSection = field(default_factory=HERSection)
    cql: Any = MISSING  # CQLSettings (register_offline_rl stores its node)
    steps: int | None = None
    eval_every: int | None = None
    eval_episodes: int | None = None
    test_episodes: int | None = None
    patience: int | None = 10
    eval_seed: int = 0
    seed: int = 0
    device: str = "auto"
    num_threads: int | None = 1
    logger: LoggerName = "csv"
    wandb: WandbSection = field(default_factory=WandbSection)
    output_dir: str = "runs/offline_rl/${env}_${now:%Y%m%d-%H%M%S}"
    BUDGETS: ClassVar[dict[str, dict[str, Any]]] = OFFLINE_RL_BUDGETS

    def __post_init__(self) -> None:
        from ceeus_torchrl.tasks.goals import GoalReachingTask

        super().__post_init__()
        check_choices(self)
        require(self, len(self.tasks) > 0, "tasks", "a non-empty list of goal tasks")
        goal_tasks = [n for n in task_names(self.env)
                      if isinstance(get_task(self.env, n), GoalReachingTask)]
        for name in self.tasks:
            require(self, name in goal_tasks, "tasks",
                     f"a list of {self.env} goal tasks out of {', '.join(goal_tasks)}")
        require(self, len(set(self.tasks)) == len(self.tasks), "tasks", "a list without repeats")
        require(self, len(self.datasets) > 0, "datasets",
                 "a non-empty list of free-play run directories")
        if self.labels is not None:
            require(self, len(self.labels) == len(self.datasets)
                     and len(set(self.labels)) == len(self.labels), "labels",
                     f"a list of distinct names, one per dataset ({len(self.datasets)})")
        for name in ("transitions", "steps", "eval_every", "eval_episodes", "test_episodes",
                     "patience", "num_threads"):
            if getattr(self, name) is not None:
                at_least(self, 1, name)
        at_least(self, 0, "seed", "eval_seed")
        require(self, re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device) is not None,
                 "device", "'auto', 'cpu', 'cuda' or 'cuda:N'")
        # PLAYGROUND's agent state is (x, y, vx, vy): no end effector to be relative to.
        require(self, not (self.relative_positions and self.env != "construction"),
                 "relative_positions", "null or false outside CONSTRUCTION (its blocks "
                 "relative to the end effector)")

    @property
    def her_strategy(self) -> str:
        """The relabelling strategy that runs (the env's default where not given)."""
        return HER_DEFAULTS[self.env] if self.her.strategy is None else self.her.strategy

    @property
    def with_relative_positions(self) -> bool:
        """Whether the flat state holds the objects' positions relative to the end effector."""
        return self.env == "construction" if self.relative_positions is None \
            else self.relative_positions


def register_offline_rl() -> None:
    """Store ``offline_rl.py``'s schema (its ``cql`` node: :class:`CQLSettings`, Table S8a)."""
    from ceeus_torchrl.offline import CQLSettings

    node = OmegaConf.structured(OfflineRLConfig)
    node.cql = OmegaConf.structured(CQLSettings)
    ConfigStore.instance().store(name="offline_rl_schema", node=node)


# ------------------------------------------------------- planner.profile
