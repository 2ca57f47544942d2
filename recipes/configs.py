"""The recipes' Hydra configs: dataclasses checked by Hydra, defaults from the library.

Each recipe's config is a dataclass (:class:`FreePlayConfig`,
:class:`ZeroShotConfig`) stored in Hydra's ``ConfigStore``, so Hydra and
OmegaConf reject unknown keys and values of the wrong type themselves.
:func:`load`, at start-up, turns the composed config into the dataclasses,
whose ``__post_init__`` checks the ranges, and refuses the keys that
Hydra's ``+key=`` forces into a typed node. The group options that
the library fully determines are generated here from its registries, not
written as YAML: ``env`` (free play: the env's ``free_play`` task),
``model`` and ``model_preset`` (the architecture defaults and
``training_preset``), ``task`` (zero shot: one option per task). The YAML
files in ``config/`` hold only what differs from these defaults.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

from ceeus_torchrl.envs.factory import object_kwargs, object_range
from ceeus_torchrl.evaluation.episodes import TaskSpec
from ceeus_torchrl.models import training_preset
from ceeus_torchrl.planners import ICEMConfig
from ceeus_torchrl.planners.icem import MATMUL_DTYPES
from ceeus_torchrl.rewards import RNDReward, RNDTrainer
from ceeus_torchrl.runs.methods import method_name
from ceeus_torchrl.sections import (
    COLLECTORS,
    ENV_SECTIONS,
    INTRINSIC_REWARDS,
    MODELS,
    CollectorSection,
    DisagreementSection,
    PlannerSection,
    RaySection,
    RNDSection,
    WandbSection,
    at_least,
    one_of,
    require,
)
from ceeus_torchrl.tasks import Task, get_task, task_names
from ceeus_torchrl.tasks.base import ENVS, FreePlayTask


@dataclass
class RecipeConfig:
    """What both recipes share.

    ``num_threads``: torch's CPU threads in the recipe's process. The default
    1 is deliberate: torch's own default (every core) measured up to 28x
    slower planning when another process loads the cores
    (``benchmarks/bench_planner.py --threads-study``), and one thread is
    never much slower; ``null`` keeps torch's default.
    """

    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    num_threads: int | None = 1  # torch CPU threads (null: torch's default, every core)
    video: bool = False
    video_steps: int = 100  # frames: the reset state and video_steps - 1 steps
    planner: PlannerSection = field(default_factory=PlannerSection)
    output_dir: str = MISSING

    def __post_init__(self) -> None:
        require(self, re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device) is not None,
                 "device", "'auto', 'cpu', 'cuda' or 'cuda:N'")
        at_least(self, 0, "seed")
        at_least(self, 1, "video_steps")
        if self.num_threads is not None:
            at_least(self, 1, "num_threads")


@dataclass
class FreePlayConfig(RecipeConfig):
    """``cee_us.py``: env and model come from their groups."""

    env: Any = MISSING
    model: Any = MISSING
    # icem (CEE-US) | random (a baseline for the interaction metrics) | scripted (the env's
    # noisy scripted explorer, ceeus_torchrl.explorers: data rich in object interactions)
    policy: str = "icem"
    # auto: continue the run in output_dir if it holds one; true: require one; false: refuse
    # one; latest: continue the newest run of this env and model next to output_dir
    resume: bool | str = "auto"
    logger: str = "csv"  # csv | tensorboard | wandb
    wandb: WandbSection = field(default_factory=WandbSection)
    checkpoint_every: int = 25  # iterations (one is always written at the end)
    plot_every: int = 25  # iterations (one plot is always made at the end)
    # Uncertainty heatmaps (ceeus_torchrl.analysis.heatmaps) of the model every N iterations
    # into heatmaps/ (0: none); heatmap_bin_size in metres (None: the paper's, r/10 or 2 cm).
    heatmap_every: int = 0
    heatmap_bin_size: float | None = None
    # PLAYGROUND wall metric: position | original (also tests velocities, docs/deviations.md D18)
    wall_check: str = "original"
    heldout_episodes: int = 50  # held-out model-test episodes, collected once (the original: 50)
    heldout_seed: int = 10  # env seed of the held-out set (the original's)
    intrinsic_reward: Any = MISSING  # the intrinsic_reward group: disagreement | rnd
    collector: CollectorSection = field(default_factory=CollectorSection)
    ray: RaySection = field(default_factory=RaySection)
    output_dir: str = "runs/cee_us/${env.name}_${model.name}_${now:%Y%m%d-%H%M%S}"

    def __post_init__(self) -> None:
        super().__post_init__()
        one_of(self, "policy", ("icem", "random", "scripted"))
        if self.policy == "scripted":
            from ceeus_torchrl.explorers import SCRIPTED_EXPLORERS

            require(self, self.env.name in SCRIPTED_EXPLORERS, "policy",
                     f"icem or random with env={self.env.name}: only "
                     f"{', '.join(SCRIPTED_EXPLORERS)} have a scripted explorer")
        one_of(self, "resume", ("auto", True, False, "latest"))
        one_of(self, "logger", ("csv", "tensorboard", "wandb"))
        one_of(self, "wall_check", ("position", "original"))
        at_least(self, 1, "checkpoint_every", "plot_every")
        at_least(self, 0, "heldout_episodes", "heldout_seed", "heatmap_every")
        if self.heatmap_bin_size is not None:
            require(self, self.heatmap_bin_size > 0, "heatmap_bin_size", "> 0 (metres) or null")
        if self.heatmap_every:
            # Imported here: the heatmap module loads matplotlib, which start-up need not.
            from ceeus_torchrl.analysis.heatmaps import HEATMAP_ENVS

            if self.env.name not in HEATMAP_ENVS:
                raise ValueError(
                    f"FreePlayConfig.heatmap_every: heatmaps exist for "
                    f"{' and '.join(HEATMAP_ENVS)} only (a grid of agent positions), "
                    f"not env={self.env.name}; leave heatmap_every=0")
        if self.heatmap_every and self.model.ensemble_size < 2:
            raise ValueError(
                f"FreePlayConfig.heatmap_every needs an ensemble (the heatmaps show its "
                f"disagreement): model.ensemble_size >= 2, got {self.model.ensemble_size}")
        if self.intrinsic_reward.name == "disagreement" and self.model.ensemble_size < 2:
            raise ValueError(
                f"FreePlayConfig.model.ensemble_size must be >= 2 with "
                f"intrinsic_reward=disagreement (a spread needs two members), "
                f"got {self.model.ensemble_size}")
        # Every worker collects the same whole number of batches of num_envs episodes.
        batches = self.env.episodes_per_iteration // self.env.num_envs
        if batches % self.collector.workers:
            raise ValueError(
                f"FreePlayConfig.collector.workers must divide env.episodes_per_iteration / "
                f"env.num_envs ({self.env.episodes_per_iteration} / {self.env.num_envs} = "
                f"{batches}), got {self.collector.workers}"
            )

    @property
    def method(self) -> str:
        """The paper's name of this free-play method (:func:`method_name`)."""
        return method_name(self.policy, self.model.name, self.intrinsic_reward.name)

    @property
    def envs_per_iteration(self) -> int:
        """All envs that collect at once: ``collector.workers * env.num_envs``."""
        return self.collector.workers * self.env.num_envs


@dataclass
class TaskSection:
    """A zero-shot task; the ``task`` options come from the registry."""

    name: str = MISSING
    env: str = MISSING
    episode_length: int | None = None  # None: the task's own (push: 700 above five objects)
    # paper | original; each task option defaults to the form behind the published
    # numbers (Task.published_reward_form: the original code's where the task has one)
    reward_form: str = "paper"
    # paper | original (push: the original's box check behind the published rates)
    success_form: str = "paper"

    def __post_init__(self) -> None:
        task = get_task(self.env, self.name)
        one_of(self, "reward_form", task.reward_forms)
        one_of(self, "success_form", task.success_forms)
        if self.episode_length is not None:
            at_least(self, 1, "episode_length")


@dataclass
class ZeroShotConfig(RecipeConfig):
    """``zero_shot.py``: the task group sets the task, its planner, object count and seed."""

    # learned: the world model of checkpoint; ground_truth: the env's own simulator
    model: str = "learned"
    checkpoint: str | None = None  # a free-play run directory or a checkpoint file
    env: str = "${task.env}"  # must be the task's env
    task: TaskSection = MISSING
    num_objects: int = MISSING  # blocks in CONSTRUCTION, objects in PLAYGROUND
    episodes: int = 100
    video_steps: int = 200
    output_dir: str = "runs/zero_shot/${task.name}_${now:%Y%m%d-%H%M%S}"

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self, self.env == self.task.env, "env",
                 f"{self.task.env!r}, the env of task={self.task.name}")
        low, high = object_range(self.env)
        require(self, low <= self.num_objects <= high, "num_objects",
                 f"in {low}..{high}" if low < high else f"{low} in {self.env}")
        at_least(self, 1, "episodes")
        one_of(self, "model", ("learned", "ground_truth"))
        if self.model == "learned":
            require(self, self.checkpoint is not None, "checkpoint",
                     "given (checkpoint=RUN_DIR, a checkpoint file or pretrained:NAME) "
                     "or model=ground_truth")
        else:
            require(self, self.checkpoint is None, "checkpoint",
                     "unset with model=ground_truth (the simulator is the model)")
            require(self.planner, self.planner.matmul_dtype == "float32", "matmul_dtype",
                     "float32 with model=ground_truth (the simulator has no GEMMs)")

    def task_spec(self) -> TaskSpec:
        """The task, object count and forms to play."""
        return TaskSpec(self.env, self.task.name, self.num_objects,
                        self.task.reward_form, self.task.success_form)


def _optional_fields(config: type) -> list[tuple[str, Any, Any]]:
    """``config``'s fields as optional ones defaulting to ``None`` (for override sections)."""
    hints = typing.get_type_hints(config)
    return [(f.name, typing.Optional[hints[f.name]], field(default=None))  # noqa: UP045
            for f in dataclasses.fields(config)]


EvalPlannerSection = dataclasses.make_dataclass(
    "EvalPlannerSection",
    [*_optional_fields(ICEMConfig),
     ("compile", bool, field(default=True)), ("matmul_dtype", str, field(default="float32"))],
    namespace={"__doc__": (
        "``evaluate.py``'s planner: each task's own values (the original configs, Table S4 "
        "with ``profile=paper``); a field set here overrides it in every task.")},
)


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
    ``workers``: parallel episode players; 1 (the default) plays in this
    process, more run as Ray actors on ``ray.address`` (a local cluster by
    default), each with ``worker_threads`` torch threads. Not the default
    because Ray's own servers listen on every network interface.
    """

    runs: list[str] = MISSING
    tasks: list[str] = MISSING
    env: str | None = None  # the runs' env; needed when runs hold only ground_truth, do_nothing
    iterations: list[int] | None = None
    episodes: int = 100
    episode_length: int | None = None  # None: each task's own (push: 500; 700 above 5 objects)
    seed: int | None = None
    forms: str = "published"
    planner: Any = field(default_factory=EvalPlannerSection)
    workers: int = 1
    worker_threads: int = 1
    device: str = "cpu"
    ray: RaySection = field(default_factory=RaySection)
    output_dir: str = "runs/evaluate/${now:%Y%m%d-%H%M%S}"

    def __post_init__(self) -> None:
        require(self, len(self.runs) > 0, "runs", "a non-empty list of free-play runs")
        require(self, len(self.tasks) > 0, "tasks", "a non-empty list such as [push, push:6]")
        at_least(self, 1, "episodes", "worker_threads")
        one_of(self, "forms", ("published", "paper"))
        require(self, re.fullmatch(r"cpu|cuda(:\d+)?", self.device) is not None,
                 "device", "'cpu', 'cuda' or 'cuda:N'")
        if self.seed is not None:
            at_least(self, 0, "seed")
        if self.episode_length is not None:
            at_least(self, 1, "episode_length")
        at_least(self, 1, "workers")
        one_of(self.planner, "matmul_dtype", tuple(MATMUL_DTYPES))
        if self.env is not None:
            one_of(self, "env", ENVS)

    @property
    def planner_settings(self) -> dict[str, Any]:
        """The :class:`ICEMConfig` fields set on the command line (``profile`` included)."""
        return {f.name: getattr(self.planner, f.name) for f in dataclasses.fields(ICEMConfig)
                if getattr(self.planner, f.name) is not None}


@dataclass
class BudgetedConfig:
    """An analysis recipe's config whose ``budget`` (``paper`` | ``smoke``) fills in the
    settings left at ``None`` (:meth:`resolved`) from the class's ``BUDGETS``.

    A plain key, not the free-play ``budget`` group: the analysis recipes' configs
    (``config/analysis/``) have no group of that name, so ``budget=smoke`` sets it.
    """

    BUDGETS: ClassVar[dict[str, dict[str, Any]]] = {}
    budget: str = "paper"

    def __post_init__(self) -> None:
        one_of(self, "budget", tuple(self.BUDGETS))

    def resolved(self, name: str) -> Any:
        """``name``'s value: as given, else the budget's (``None`` where it has none)."""
        value = getattr(self, name)
        return self.BUDGETS[self.budget].get(name) if value is None else value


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
    prediction: str = "ensemble_mean"
    error: str = "squared"
    device: str = "cpu"
    num_threads: int | None = 1
    output_dir: str = "runs/analyse/${now:%Y%m%d-%H%M%S}"
    BUDGETS: ClassVar[dict[str, dict[str, Any]]] = ANALYSE_BUDGETS

    def __post_init__(self) -> None:
        from ceeus_torchrl.metrics.prediction_error import ERRORS, PREDICTIONS

        super().__post_init__()
        require(self, len(self.checkpoints) > 0, "checkpoints",
                 "a non-empty list of checkpoints, run directories or pretrained:NAME")
        if self.labels is not None:
            require(self, len(self.labels) == len(self.checkpoints), "labels",
                     f"a list of {len(self.checkpoints)} names, one per checkpoint")
        one_of(self, "prediction", PREDICTIONS)
        one_of(self, "error", ERRORS)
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
    spread: str = "minmax"
    title: str | None = None
    output_dir: str = "runs/plots/${now:%Y%m%d-%H%M%S}"

    def __post_init__(self) -> None:
        require(self, len(self.runs) > 0, "runs", "a non-empty list of free-play run directories")
        one_of(self, "spread", ("minmax", "std"))


def register_plots() -> None:
    """Store ``plots.py``'s schema."""
    ConfigStore.instance().store(name="plots_schema", node=OmegaConf.structured(PlotsConfig))


def register_evaluate() -> None:
    """Store ``evaluate.py``'s schema."""
    ConfigStore.instance().store(name="evaluate_schema", node=OmegaConf.structured(EvaluateConfig))


# ------------------------------------------------------------- heatmaps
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
    velocity: str = "zero"
    reduction: str = "mean"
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
        one_of(self, "velocity", ("zero", "recorded"))
        one_of(self, "reduction", ("mean", "max"))
        require(self, re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device) is not None,
                 "device", "'auto', 'cpu', 'cuda' or 'cuda:N'")


def register_heatmaps() -> None:
    """Store ``heatmaps.py``'s schema."""
    ConfigStore.instance().store(name="heatmaps_schema", node=OmegaConf.structured(HeatmapConfig))


# ------------------------------------------------------------- offline RL
OFFLINE_RL_BUDGETS: dict[str, dict[str, Any]] = {
    "paper": {"steps": 200_000, "eval_every": 5_000, "eval_episodes": 50, "test_episodes": 100},
    "smoke": {"steps": 40, "eval_every": 20, "eval_episodes": 2, "test_episodes": 2},
}
"""``offline_rl.py``'s loop sizes per ``budget=`` option (where not given)."""

OFFLINE_RL_ENVS = ("playground", "construction")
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

    strategy: str | None = None
    replay_k: int = 4

    def __post_init__(self) -> None:
        from ceeus_torchrl.offline.data import HER_STRATEGIES

        if self.strategy is not None:
            one_of(self, "strategy", HER_STRATEGIES)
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

    env: str = MISSING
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
    logger: str = "csv"  # csv | tensorboard | wandb
    wandb: WandbSection = field(default_factory=WandbSection)
    output_dir: str = "runs/offline_rl/${env}_${now:%Y%m%d-%H%M%S}"
    BUDGETS: ClassVar[dict[str, dict[str, Any]]] = OFFLINE_RL_BUDGETS

    def __post_init__(self) -> None:
        from ceeus_torchrl.tasks.goals import GoalReachingTask

        super().__post_init__()
        one_of(self, "env", OFFLINE_RL_ENVS)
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
        one_of(self, "logger", ("csv", "tensorboard", "wandb"))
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
def named_keys(overrides: Iterable[str]) -> set[str]:
    """The keys that command-line overrides (Hydra's ``overrides.task``) name.

    ``planner.init_std`` for ``planner.init_std=0.5``, ``++planner.init_std=0.5`` or
    ``~planner.init_std``; ``env`` for the group option ``env=playground``.
    """
    return {o.lstrip("+~").split("=")[0] for o in overrides}


def resolve_planner(cfg: RecipeConfig, task: Task, overrides: Iterable[str]) -> RecipeConfig:
    """``cfg`` with the planner settings for ``task`` after ``planner.profile``.

    The config holds the task's values under the default profile
    (``original``, the original code's configs behind the published numbers).
    With ``profile=paper`` the task's paper values (Tables S3/S4) replace them
    (``docs/deviations.md`` D4, D5, D23), except where the user set a value:
    the planner keys the command line's ``overrides`` name (even to the
    default value) and the fields set to anything but the default value (by
    ``budget=smoke``) keep the value set. A new run resolves its planner once,
    at start-up, so that ``config.yaml``, the hparams and the resume state hold
    the values that run; a resumed run keeps its saved planner.
    """
    default = task.planner_config()
    if cfg.planner.profile == default.profile:
        return cfg
    named = named_keys(overrides)
    chosen = task.planner_config(cfg.planner.profile)
    planner = cfg.planner.replace(**{
        f.name: getattr(chosen, f.name) for f in dataclasses.fields(ICEMConfig)
        if f"planner.{f.name}" not in named
        and getattr(cfg.planner, f.name) == getattr(default, f.name)
    })
    return dataclasses.replace(cfg, planner=planner)


# ----------------------------------------------------------- ConfigStore
def schema(config: type[RecipeConfig], **sections: type) -> DictConfig:
    """The typed node of ``config`` (``sections``: the types of its ``Any`` fields).

    The planner node is made writable: :class:`ICEMConfig` is frozen, which
    would make it read-only and refuse every override. Types and unknown keys
    are still checked.
    """
    node = OmegaConf.structured(config)
    for key, section in sections.items():
        node[key] = OmegaConf.structured(section)
    OmegaConf.set_readonly(node.planner, False)
    return node


def free_play_node(saved: Mapping[str, Any]) -> DictConfig:
    """A saved free-play config (a resumed run's) as a typed node again."""
    saved = saved_free_play_config(saved)
    node = schema(FreePlayConfig, env=ENV_SECTIONS[saved["env"]["name"]],
                  model=MODELS[saved["model"]["name"]][0],
                  intrinsic_reward=INTRINSIC_REWARDS[saved["intrinsic_reward"]["name"]])
    return OmegaConf.merge(node, saved)


def saved_free_play_config(saved: Mapping[str, Any]) -> dict[str, Any]:
    """A saved free-play config in this version's layout (older runs name no intrinsic reward)."""
    saved = dict(saved)
    saved["intrinsic_reward"] = {"name": "disagreement", **saved.get("intrinsic_reward", {})}
    return saved


def _node(section: type, **values: Any) -> DictConfig:
    """A typed node of ``section`` holding ``values`` (checked at :func:`load`, not here)."""
    return OmegaConf.merge(OmegaConf.structured(section), values)


def _defaults(cls: type) -> dict[str, Any]:
    """The constructor defaults of a library class (its paper architecture)."""
    return {name: p.default for name, p in inspect.signature(cls).parameters.items()
            if p.default is not inspect.Parameter.empty}


def register_free_play() -> None:
    """Store ``cee_us.py``'s schema and its ``env``, ``model``, ``model_preset``,
    ``intrinsic_reward`` and ``collector`` options."""
    cs = ConfigStore.instance()
    cs.store(name="cee_us_schema", node=schema(FreePlayConfig))
    for name in COLLECTORS:  # scaled-out collectors start with two workers
        cs.store(group="collector", name=name,
                 node=_node(CollectorSection, name=name, workers=1 if name == "single" else 2))
    for env, section in ENV_SECTIONS.items():
        task: FreePlayTask = get_task(env, "free_play")
        n = task.num_objects
        objects = object_kwargs(env, "free_play", n)
        cs.store(group="env", name=env, package="_global_", node={
            "env": _node(section, name=env, episode_length=task.episode_length(n),
                         episodes_per_iteration=task.episodes_per_iteration,
                         iterations=task.iterations, **objects),
            "planner": dataclasses.asdict(task.planner_config()),
        })
    cs.store(group="intrinsic_reward", name="disagreement", node=_node(DisagreementSection))
    rnd = {**_defaults(RNDReward), **_defaults(RNDTrainer)}
    names = {f.name for f in dataclasses.fields(RNDSection)} - {"name"}
    cs.store(group="intrinsic_reward", name="rnd", package="_global_", node={
        "intrinsic_reward": _node(RNDSection, **{k: rnd[k] for k in names}),
        "model": {"ensemble_size": 1},  # the original's RND baselines plan with one model
    })
    for kind, (section, model_class) in MODELS.items():
        defaults = _defaults(model_class)
        names = {f.name for f in dataclasses.fields(section)} - {"name", "hidden", "train"}
        cs.store(group="model", name=kind,
                 node=_node(section, name=kind, **{k: defaults[k] for k in names}))
        for env in ENV_SECTIONS:
            preset = training_preset(env, kind)
            cs.store(group="model_preset", name=f"{env}_{kind}", package="model",
                     node={"hidden": preset.hidden, "train": preset.trainer_kwargs()})


def register_zero_shot() -> None:
    """Store ``zero_shot.py``'s schema and one ``task`` option per registered task."""
    cs = ConfigStore.instance()
    cs.store(name="zero_shot_schema", node=schema(ZeroShotConfig))
    for env in ENV_SECTIONS:
        for name in task_names(env):
            if name == "free_play":
                continue
            task = get_task(env, name)
            cs.store(group="task", name=name, package="_global_", node={
                "task": _node(TaskSection, name=name, env=env,
                              reward_form=task.published_reward_form,
                              success_form=task.published_success_form),
                "planner": dataclasses.asdict(task.planner_config()),
                "num_objects": task.num_objects,
                "seed": task.eval_seed,  # the paper's evaluation seed of the task
            })


# -------------------------------------------------------------- start-up
def load(cfg: DictConfig) -> Any:
    """The composed config as dataclasses, every key and range checked.

    Exits with one line naming the key when a key is unknown (Hydra's
    ``+key=`` adds keys even to typed nodes), a value out of range or missing.
    """
    for path, node in _sections(cfg):
        known = {f.name for f in dataclasses.fields(OmegaConf.get_type(node))}
        for key in node:
            if key not in known:
                raise SystemExit(f"config error: {path}{key} is not a key of the config "
                                 "(--cfg job lists them)")
    try:
        return OmegaConf.to_object(cfg)
    except (ValueError, OmegaConfBaseException) as err:
        raise SystemExit(f"config error: {_describe(cfg, err)}") from None


def _sections(node: DictConfig, path: str = "") -> list[tuple[str, DictConfig]]:
    """Every dataclass node under ``node`` with its key path, parents first."""
    out = [(path, node)]
    for key in node:
        child = None if OmegaConf.is_missing(node, key) else node[key]
        if isinstance(child, DictConfig) and dataclasses.is_dataclass(OmegaConf.get_type(child)):
            out += _sections(child, f"{path}{key}.")
    return out


def _describe(cfg: DictConfig, err: Exception) -> str:
    """``key: message``, the key found in the innermost section that rejects its values."""
    message = str(err).splitlines()[0]
    if isinstance(err, MissingMandatoryValue):
        return f"{err.full_key} has no value: give {err.full_key}=... on the command line"
    if isinstance(err, OmegaConfBaseException) and getattr(err, "full_key", None):
        return f"{err.full_key}: {message}"
    for path, node in reversed(_sections(cfg)):  # children before their parents
        try:
            OmegaConf.to_object(node)
        except ValueError:
            # The field is the key path the message names after the section's class
            # (``FreePlayConfig.collector.workers``), else the first of its keys it names.
            prefix = f"{OmegaConf.get_type(node).__name__}."
            named = [w.removeprefix(prefix) for w in re.findall(r"[\w.]+", message)
                     if w.startswith(prefix)
                     and OmegaConf.select(node, w.removeprefix(prefix), default=None) is not None]
            named += [w for w in re.findall(r"\w+", message) if w in node]
            key = path + named[0] if named else path.rstrip(".")
            return f"{key}: {message}" if key else message
    return message
