"""``zero_shot.py``'s schema: :class:`ZeroShotConfig` and one ``task`` option per registered task."""


from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from ceeus_torchrl.envs.factory import object_range
from ceeus_torchrl.evaluation.episodes import TaskSpec
from ceeus_torchrl.sections import (
    ENV_SECTIONS,
    Counting,
    at_least,
    check_choices,
    choices,
    one_of,
    require,
)
from ceeus_torchrl.tasks import Task, get_task, task_names
from schemas.common import RecipeConfig, node_of, schema


@dataclass
class TaskSection:
    """A zero-shot task; the ``task`` options come from the registry."""

    name: str = MISSING
    env: str = MISSING
    # each task option's own where it does not depend on the object count; None: the
    # task's rule for num_objects (push: 700 steps above five objects)
    episode_length: int | None = None
    # paper | original; each task option defaults to the form behind the published
    # numbers (Task.published_reward_form: the original code's where the task has one)
    reward_form: str = "paper"
    # paper | original (push: the original's box check behind the published rates)
    success_form: str = "paper"
    # total (a success counts on more than 5 steps in all: the original's evaluation) |
    # consecutive (in a row); pick & place and stacking only
    counting: Counting = "total"

    def __post_init__(self) -> None:
        check_choices(self)
        self._definition = get_task(self.env, self.name)  # the one lookup of the run's task
        one_of(self, "reward_form", self.definition.reward_forms)
        one_of(self, "success_form", self.definition.success_forms)
        if self.episode_length is not None:
            at_least(self, 1, "episode_length")

    @property
    def definition(self) -> Task:
        """The registry's :class:`~ceeus_torchrl.tasks.Task` of this section."""
        return self._definition


ZeroShotModel = choices("ZeroShotModel", ("learned", "ground_truth"), __name__)


@dataclass
class ZeroShotConfig(RecipeConfig):
    """``zero_shot.py``: the task group sets the task, its planner, object count and seed."""

    # learned: the world model of checkpoint; ground_truth: the env's own simulator
    model: ZeroShotModel = "learned"
    checkpoint: str | None = None  # a free-play run directory or a checkpoint file
    env: str = "${task.env}"  # must be the task's env
    task: TaskSection = MISSING
    num_objects: int = MISSING  # blocks in CONSTRUCTION, objects in PLAYGROUND
    episodes: int = 100
    video_steps: int = 200
    output_dir: str = "runs/zero_shot/${task.name}_${now:%Y%m%d-%H%M%S}"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choices(self)
        require(self, self.env == self.task.env, "env",
                 f"{self.task.env!r}, the env of task={self.task.name}")
        low, high = object_range(self.env)
        require(self, low <= self.num_objects <= high, "num_objects",
                 f"in {low}..{high}" if low < high else f"{low} in {self.env}")
        at_least(self, 1, "episodes")
        if self.model == "learned":
            require(self, self.checkpoint is not None, "checkpoint",
                     "given (checkpoint=RUN_DIR, a checkpoint file or pretrained:NAME) "
                     "or model=ground_truth")
        else:
            require(self, self.checkpoint is None, "checkpoint",
                     "unset with model=ground_truth (the simulator is the model)")
            require(self.planner_options, self.planner_options.matmul_dtype == "float32",
                     "matmul_dtype",
                     "float32 with model=ground_truth (the simulator has no GEMMs)")

    def task_spec(self) -> TaskSpec:
        """The task, object count and forms to play."""
        return TaskSpec(self.env, self.task.name, self.num_objects,
                        self.task.reward_form, self.task.success_form, self.task.counting)


def register_zero_shot() -> None:
    """Store ``zero_shot.py``'s schema and one ``task`` option per registered task."""
    cs = ConfigStore.instance()
    cs.store(name="zero_shot_schema", node=schema(ZeroShotConfig))
    for env in ENV_SECTIONS:
        for name in task_names(env):
            if name == "free_play":
                continue
            task = get_task(env, name)
            # A length that does not depend on the object count is shown (--cfg job);
            # push's (700 above five objects) is left to the count the run plays.
            low, high = object_range(env)
            lengths = {task.episode_length(n) for n in range(low, high + 1)}
            cs.store(group="task", name=name, package="_global_", node={
                "task": node_of(TaskSection, name=name, env=env,
                              episode_length=lengths.pop() if len(lengths) == 1 else None,
                              reward_form=task.published_reward_form,
                              success_form=task.published_success_form),
                "planner": dataclasses.asdict(task.planner_config()),
                "num_objects": task.num_objects,
                "seed": task.eval_seed,  # the paper's evaluation seed of the task
            })
