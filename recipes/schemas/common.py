"""What every recipe schema shares: the base configs, the checked start-up (:func:`load`),
the typed ConfigStore nodes, and the planner profile resolved once per run."""


from __future__ import annotations

import dataclasses
import inspect
import re
import typing
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

from ceeus_torchrl import runs
from ceeus_torchrl.planners import ICEMConfig
from ceeus_torchrl.sections import (
    PlannerOptions,
    at_least,
    choices,
    one_of,
    require,
)
from ceeus_torchrl.tasks import Task

LoggerName = choices("LoggerName", ("csv", "tensorboard", "wandb"), __name__)
"""A recipe's TorchRL logger."""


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
    planner: ICEMConfig = field(default_factory=ICEMConfig)
    planner_options: PlannerOptions = field(default_factory=PlannerOptions)
    output_dir: str = MISSING

    def __post_init__(self) -> None:
        require(self, re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device) is not None,
                 "device", "'auto', 'cpu', 'cuda' or 'cuda:N'")
        at_least(self, 0, "seed")
        at_least(self, 1, "video_steps")
        if self.num_threads is not None:
            at_least(self, 1, "num_threads")


def optional_fields(config: type) -> list[tuple[str, Any, Any]]:
    """``config``'s fields as optional ones defaulting to ``None`` (for override sections)."""
    hints = typing.get_type_hints(config)
    return [(f.name, typing.Optional[hints[f.name]], field(default=None))  # noqa: UP045
            for f in dataclasses.fields(config)]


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


def node_of(section: type, **values: Any) -> DictConfig:
    """A typed node of ``section`` holding ``values`` (checked at :func:`load`, not here)."""
    return OmegaConf.merge(OmegaConf.structured(section), values)


def constructor_defaults(cls: type) -> dict[str, Any]:
    """The constructor defaults of a library class (its paper architecture)."""
    return {name: p.default for name, p in inspect.signature(cls).parameters.items()
            if p.default is not inspect.Parameter.empty}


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
                hint = runs.did_you_mean(key, known, prefix=path)
                raise SystemExit(f"config error: {path}{key} is not a key of the config"
                                 f"{hint or ' (--cfg job lists them)'}")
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
