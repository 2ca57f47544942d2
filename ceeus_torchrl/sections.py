"""The settings sections that the recipes share: env, world model, training, intrinsic
reward, planner, collector and Ray.

Each section is a dataclass that checks itself when built (one ``ValueError``
naming the field, in :class:`~ceeus_torchrl.planners.ICEMConfig`'s format);
the recipes' schemas (``recipes/schemas/``) compose them into their configs,
and :mod:`ceeus_torchrl.builders` turns them into the library's objects.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import typing
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from omegaconf import MISSING

from ceeus_torchrl.envs.construction import MAX_BLOCKS
from ceeus_torchrl.envs.playground import MAX_OBJECTS, VALID_OBJECT_TYPES
from ceeus_torchrl.metrics.success import COUNTINGS
from ceeus_torchrl.models import GNNEnsemble, MLPEnsemble
from ceeus_torchrl.models.layers import INIT_MODES
from ceeus_torchrl.models.presets import NORMALIZER_MODES
from ceeus_torchrl.planners.imagination import MATMUL_DTYPES
from ceeus_torchrl.rewards.disagreement import DISAGREEMENT_KINDS, DISAGREEMENT_SPACES


class Choice(str, enum.Enum):
    """A setting with fixed choices, as an ``Enum`` type that Hydra checks by itself.

    A field typed with a :func:`choices` Enum is checked by OmegaConf on the
    command line (``Invalid value 'x', expected one of [...]``) and by
    :func:`check_choices` where a section is built in Python, which then stores
    the plain string: configs, checkpoints and logs hold strings (a checkpoint
    loads with ``weights_only=True``), and code compares them with strings.
    """

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, spec: str) -> str:
        return format(str(self.value), spec)


def choices(name: str, values: Iterable[str], module: str) -> type[Choice]:
    """The :class:`Choice` Enum ``name`` of ``values`` (``module``: where it is defined)."""
    return Choice(name, [(v, v) for v in values], module=module)  # type: ignore[return-value]


@functools.cache
def _choice_fields(cls: type) -> tuple[tuple[str, type[Choice]], ...]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        kinds = [t for t in (hints[f.name], *typing.get_args(hints[f.name]))
                 if isinstance(t, type) and issubclass(t, Choice)]
        out += [(f.name, kinds[0])] if kinds else []
    return tuple(out)


def check_choices(section: object) -> None:
    """Check every :class:`Choice`-typed field of the dataclass ``section`` and store
    its plain string (``None`` stays where the field allows it)."""
    for name, kind in _choice_fields(type(section)):
        value = getattr(section, name)
        if value is None:
            continue
        if value not in kind._value2member_map_:
            choices_ = ", ".join(repr(v) for v in kind._value2member_map_)
            raise ValueError(f"{type(section).__name__}.{name} must be one of {choices_}, "
                             f"got {value!r}")
        object.__setattr__(section, name, str(kind(value).value))


def require(section: object, ok: bool, name: str, expected: str) -> None:
    """Raise ``ValueError`` naming the field, in :class:`ICEMConfig`'s format."""
    if not ok:
        value = getattr(section, name)
        raise ValueError(f"{type(section).__name__}.{name} must be {expected}, got {value!r}")


def at_least(section: object, minimum: int, *names: str) -> None:
    for name in names:
        require(section, getattr(section, name) >= minimum, name, f">= {minimum}")


def one_of(section: object, name: str, choices: tuple[Any, ...]) -> None:
    require(section, getattr(section, name) in choices, name,
             "one of " + ", ".join(repr(c) for c in choices))


# ------------------------------------------------------------------ sections
MatmulDtype = choices("MatmulDtype", MATMUL_DTYPES, __name__)
"""``planner_options.matmul_dtype``: ``float32`` (the paper's) or ``bfloat16``."""


@dataclass
class PlannerOptions:
    """How :class:`ICEMPlanner` runs (the ``planner_options`` section, beside the
    ``planner``'s :class:`ICEMConfig`): neither changes the algorithm."""

    compile: bool = True
    """torch.compile the imagined step (CPU: ~2x faster after a 20-30 s compile)."""
    matmul_dtype: MatmulDtype = "float32"
    """``bfloat16``: the world model's hidden GEMMs in bf16 while planning (not the paper's)."""

    def __post_init__(self) -> None:
        check_choices(self)


@dataclass
class EnvSection:
    """The free-play env and loop sizes (Table S1); the options come from the registry.

    ``num_envs`` (K) envs step side by side in one batched TorchRL env
    (``SerialEnv``) and the planner plans for all K in ONE batched iCEM call
    per step; each env has its own seed and its own planner generator, and
    every episode is full length, so the data are those of K sequential
    episodes. The default 1 is the paper's protocol (one episode at a time).
    ``episodes_per_iteration`` must be a multiple of K.
    """

    name: str = MISSING
    episode_length: int = MISSING
    episodes_per_iteration: int = MISSING
    iterations: int = MISSING
    num_envs: int = 1

    def __post_init__(self) -> None:
        at_least(self, 1, "episode_length", "episodes_per_iteration", "iterations", "num_envs")
        require(self, self.episodes_per_iteration % self.num_envs == 0, "num_envs",
                 f"a divisor of episodes_per_iteration ({self.episodes_per_iteration})")

    def env_kwargs(self) -> dict[str, Any]:
        """The env constructor's object arguments."""
        raise NotImplementedError


@dataclass
class PlaygroundSection(EnvSection):
    objects: list[str] = MISSING

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self, 1 <= len(self.objects) <= MAX_OBJECTS
                 and all(o in VALID_OBJECT_TYPES for o in self.objects), "objects",
                 f"1 to {MAX_OBJECTS} object types out of "
                 + ", ".join(repr(o) for o in VALID_OBJECT_TYPES))

    def env_kwargs(self) -> dict[str, Any]:
        return {"objects": list(self.objects)}


@dataclass
class ConstructionSection(EnvSection):
    num_blocks: int = MISSING

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self, 1 <= self.num_blocks <= MAX_BLOCKS, "num_blocks", f"in 1..{MAX_BLOCKS}")

    def env_kwargs(self) -> dict[str, Any]:
        return {"num_blocks": self.num_blocks}


@dataclass
class RoboDeskSection(EnvSection):
    """ROBODESK has one fixed scene (eight entities): no object arguments."""

    def env_kwargs(self) -> dict[str, Any]:
        return {}


ENV_SECTIONS: dict[str, type[EnvSection]] = {
    "playground": PlaygroundSection, "construction": ConstructionSection,
    "robodesk": RoboDeskSection,
}


Counting = choices("Counting", COUNTINGS, __name__)
"""How pick & place and stacking episodes are counted (``zero_shot.py``'s ``task.counting``,
``evaluate.py``'s ``counting``; :func:`~ceeus_torchrl.metrics.episode_score`)."""
NormalizerMode = choices("NormalizerMode", NORMALIZER_MODES, __name__)
InitMode = choices("InitMode", INIT_MODES, __name__)
DisagreementKind = choices("DisagreementKind", DISAGREEMENT_KINDS, __name__)
DisagreementSpace = choices("DisagreementSpace", DISAGREEMENT_SPACES, __name__)
WandbMode = choices("WandbMode", ("online", "offline", "disabled"), __name__)


@dataclass
class TrainSection:
    """:class:`~ceeus_torchrl.models.EnsembleTrainer` settings (``training_preset``)."""

    lr: float = MISSING
    weight_decay: float = MISSING
    batch_size: int = MISSING
    epochs: int = MISSING
    normalizer_mode: NormalizerMode = MISSING
    adam_eps: float = MISSING
    compile: bool = True
    """torch.compile the training step (same losses; ~1.5-2x faster on a CPU after a
    5-60 s compile in the first training call, CUDA graphs on a GPU)."""
    num_threads: int | None = None
    """torch threads while training; ``None``: the recipe's ``num_threads``. The
    collectors' workers wait while the model trains, so with W workers on W free
    cores ``W`` threads use them (``bench_training.py``: 1.4-1.85x at 2 threads)."""

    def __post_init__(self) -> None:
        check_choices(self)
        at_least(self, 1, "batch_size", "epochs")
        require(self, self.lr > 0, "lr", "> 0")
        require(self, self.weight_decay >= 0, "weight_decay", ">= 0")
        require(self, self.adam_eps > 0, "adam_eps", "> 0")
        if self.num_threads is not None:
            at_least(self, 1, "num_threads")


@dataclass
class ModelSection:
    """The world-model ensemble (Tables S2, S7)."""

    name: str = MISSING
    hidden: int = MISSING
    num_layers: int = MISSING
    ensemble_size: int = MISSING
    init: InitMode = MISSING
    train: TrainSection = MISSING

    def __post_init__(self) -> None:
        check_choices(self)
        at_least(self, 1, "hidden", "num_layers")
        # intrinsic_reward=disagreement needs two (FreePlayConfig checks it).
        at_least(self, 1, "ensemble_size")


@dataclass
class GNNSection(ModelSection):
    message_passing_rounds: int = MISSING

    def __post_init__(self) -> None:
        super().__post_init__()
        one_of(self, "name", ("gnn",))
        at_least(self, 1, "message_passing_rounds")


@dataclass
class MLPSection(ModelSection):
    def __post_init__(self) -> None:
        super().__post_init__()
        one_of(self, "name", ("mlp",))


MODELS: dict[str, tuple[type[ModelSection], type]] = {
    "gnn": (GNNSection, GNNEnsemble), "mlp": (MLPSection, MLPEnsemble),
}


@dataclass
class IntrinsicRewardSection:
    """The planner's free-play reward (``intrinsic_reward=disagreement|rnd``)."""

    name: str = MISSING


@dataclass
class DisagreementSection(IntrinsicRewardSection):
    """CEE-US: the ensemble's disagreement (:class:`EnsembleDisagreementReward`)."""

    name: str = "disagreement"
    disagreement: DisagreementKind = "std"  # std (the original) | var
    space: DisagreementSpace = "raw"  # raw (the original) | normalized

    def __post_init__(self) -> None:
        one_of(self, "name", ("disagreement",))
        check_choices(self)


@dataclass
class RNDSection(IntrinsicRewardSection):
    """The GNN + RND / MLP + RND baselines: a separate RND module's bonus
    (:class:`RNDReward`, trained by :class:`RNDTrainer` after the world model in
    every iteration). The option also sets ``model.ensemble_size=1``: the
    original plans with a single model, not an ensemble, in these baselines."""

    name: str = "rnd"
    hidden: int = MISSING
    num_hidden_layers: int = MISSING
    rep_dim: int = MISSING
    obs_clip: float = MISSING
    lr: float = MISSING
    batch_size: int = MISSING
    epochs: int = MISSING

    def __post_init__(self) -> None:
        one_of(self, "name", ("rnd",))
        at_least(self, 1, "hidden", "num_hidden_layers", "rep_dim", "batch_size", "epochs")
        require(self, self.obs_clip > 0, "obs_clip", "> 0")
        require(self, self.lr > 0, "lr", "> 0")

    def reward_kwargs(self) -> dict[str, Any]:
        """The :class:`RNDReward` network settings."""
        return {k: getattr(self, k) for k in ("hidden", "num_hidden_layers", "rep_dim", "obs_clip")}

    def trainer_kwargs(self) -> dict[str, Any]:
        """The :class:`RNDTrainer` settings."""
        return {k: getattr(self, k) for k in ("lr", "batch_size", "epochs")}


INTRINSIC_REWARDS: dict[str, type[IntrinsicRewardSection]] = {
    "disagreement": DisagreementSection, "rnd": RNDSection,
}


@dataclass
class WandbSection:
    project: str = "ceeus_torchrl"
    mode: WandbMode = "online"

    def __post_init__(self) -> None:
        check_choices(self)


COLLECTORS = ("single", "multisync", "ray")
"""The ``collector`` options: this process, local worker processes, Ray actors."""
CollectorName = choices("CollectorName", COLLECTORS, __name__)


@dataclass
class CollectorSection:
    """Who collects the free-play episodes (``collector=single|multisync|ray``).

    ``single``: TorchRL's ``Collector`` in the recipe's process (the default;
    exact resume). ``multisync``: TorchRL's ``MultiSyncCollector``,
    ``workers`` local processes. ``ray``: TorchRL's ``RayCollector``,
    ``workers`` Ray actors (``ray`` section; ``pip install -e ".[distributed]"``).
    Every worker plans a batch of ``env.num_envs`` envs with its own env and
    planner seeds and receives the ensemble's weights and normalisers after
    every training phase. Each worker runs ``worker_threads`` torch threads
    (default 1: workers share the cores, one thread each is never slower
    under load than more).
    """

    name: CollectorName = "single"
    workers: int = 1
    worker_threads: int = 1

    def __post_init__(self) -> None:
        check_choices(self)
        at_least(self, 1, "workers", "worker_threads")
        if self.name == "single":
            require(self, self.workers == 1, "workers",
                     "1 with collector=single (collector=multisync or ray scales out)")


@dataclass
class RaySection:
    """The Ray cluster of ``collector=ray``."""

    address: str | None = None
    """``None``: start a local Ray on 127.0.0.1 (no dashboard, no usage stats);
    else an existing cluster: ``auto`` (the one ``ray start`` runs on this
    machine) or ``HEAD_IP:6379``."""

    def __post_init__(self) -> None:
        if self.address is not None:
            require(self, bool(self.address.strip()), "address",
                     "'auto', 'HOST:PORT' or null (a local cluster)")
