"""``cee_us.py``'s schema: :class:`FreePlayConfig` and its ``env``, ``model``, ``model_preset``,
``intrinsic_reward`` and ``collector`` options, generated from the library's registries."""


from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from ceeus_torchrl.envs.factory import object_kwargs
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.models import training_preset
from ceeus_torchrl.rewards import RNDReward, RNDTrainer
from ceeus_torchrl.runs.methods import method_name
from ceeus_torchrl.runs.state import flat_config
from ceeus_torchrl.sections import (
    COLLECTORS,
    ENV_SECTIONS,
    INTRINSIC_REWARDS,
    MODELS,
    CollectorSection,
    DisagreementSection,
    RaySection,
    RNDSection,
    WandbSection,
    at_least,
    check_choices,
    choices,
    one_of,
    require,
)
from ceeus_torchrl.tasks import get_task
from ceeus_torchrl.tasks.base import FreePlayTask
from schemas.common import (
    LoggerName,
    RecipeConfig,
    constructor_defaults,
    load,
    named_keys,
    node_of,
    resolve_planner,
    schema,
)

Policy = choices("Policy", ("icem", "random", "scripted"), __name__)
WallCheck = choices("WallCheck", ("position", "original"), __name__)


@dataclass
class FreePlayConfig(RecipeConfig):
    """``cee_us.py``: env and model come from their groups."""

    env: Any = MISSING
    model: Any = MISSING
    # icem (CEE-US) | random (a baseline for the interaction metrics) | scripted (the env's
    # noisy scripted explorer, ceeus_torchrl.explorers: data rich in object interactions)
    policy: Policy = "icem"
    # auto: continue the run in output_dir if it holds one; true: require one; false: refuse
    # one; latest: continue the newest run of this env and model next to output_dir
    resume: bool | str = "auto"
    logger: LoggerName = "csv"
    wandb: WandbSection = field(default_factory=WandbSection)
    checkpoint_every: int = 25  # iterations (one is always written at the end)
    plot_every: int = 25  # iterations (one plot is always made at the end)
    # Uncertainty heatmaps (ceeus_torchrl.analysis.heatmaps) of the model every N iterations
    # into heatmaps/ (0: none); heatmap_bin_size in metres (None: the paper's, r/10 or 2 cm).
    heatmap_every: int = 0
    heatmap_bin_size: float | None = None
    # PLAYGROUND wall metric: position | original (also tests velocities, docs/deviations.md D18)
    wall_check: WallCheck = "original"
    heldout_episodes: int = 50  # held-out model-test episodes, collected once (the original: 50)
    heldout_seed: int = 10  # env seed of the held-out set (the original's)
    intrinsic_reward: Any = MISSING  # the intrinsic_reward group: disagreement | rnd
    collector: CollectorSection = field(default_factory=CollectorSection)
    ray: RaySection = field(default_factory=RaySection)
    output_dir: str = "runs/cee_us/${env.name}_${model.name}_${now:%Y%m%d-%H%M%S}"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choices(self)
        if self.policy == "scripted":
            from ceeus_torchrl.explorers import SCRIPTED_EXPLORERS

            require(self, self.env.name in SCRIPTED_EXPLORERS, "policy",
                     f"icem or random with env={self.env.name}: only "
                     f"{', '.join(SCRIPTED_EXPLORERS)} have a scripted explorer")
        one_of(self, "resume", ("auto", True, False, "latest"))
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


def free_play_node(saved: Mapping[str, Any]) -> DictConfig:
    """A saved free-play config (a resumed run's) as a typed node again."""
    saved = saved_free_play_config(saved)
    node = schema(FreePlayConfig, env=ENV_SECTIONS[saved["env"]["name"]],
                  model=MODELS[saved["model"]["name"]][0],
                  intrinsic_reward=INTRINSIC_REWARDS[saved["intrinsic_reward"]["name"]])
    return OmegaConf.merge(node, saved)


def saved_free_play_config(saved: Mapping[str, Any]) -> dict[str, Any]:
    """A saved free-play config in this version's layout (older runs name no intrinsic
    reward and keep the planner's options in ``planner``)."""
    saved = dict(saved)
    saved["intrinsic_reward"] = {"name": "disagreement", **saved.get("intrinsic_reward", {})}
    planner = dict(saved.get("planner", {}))
    moved = {k: planner.pop(k) for k in ("compile", "matmul_dtype") if k in planner}
    saved["planner"] = planner
    saved["planner_options"] = {**moved, **saved.get("planner_options", {})}
    return saved


def register_free_play() -> None:
    """Store ``cee_us.py``'s schema and its ``env``, ``model``, ``model_preset``,
    ``intrinsic_reward`` and ``collector`` options."""
    cs = ConfigStore.instance()
    cs.store(name="cee_us_schema", node=schema(FreePlayConfig))
    for name in COLLECTORS:  # scaled-out collectors start with two workers
        cs.store(group="collector", name=name,
                 node=node_of(CollectorSection, name=name, workers=1 if name == "single" else 2))
    for env, section in ENV_SECTIONS.items():
        task: FreePlayTask = get_task(env, "free_play")
        n = task.num_objects
        objects = object_kwargs(env, "free_play", n)
        cs.store(group="env", name=env, package="_global_", node={
            "env": node_of(section, name=env, episode_length=task.episode_length(n),
                         episodes_per_iteration=task.episodes_per_iteration,
                         iterations=task.iterations, **objects),
            "planner": dataclasses.asdict(task.planner_config()),
        })
    cs.store(group="intrinsic_reward", name="disagreement", node=node_of(DisagreementSection))
    rnd = {**constructor_defaults(RNDReward), **constructor_defaults(RNDTrainer)}
    names = {f.name for f in dataclasses.fields(RNDSection)} - {"name"}
    cs.store(group="intrinsic_reward", name="rnd", package="_global_", node={
        "intrinsic_reward": node_of(RNDSection, **{k: rnd[k] for k in names}),
        "model": {"ensemble_size": 1},  # the original's RND baselines plan with one model
    })
    for kind, (section, model_class) in MODELS.items():
        defaults = constructor_defaults(model_class)
        names = {f.name for f in dataclasses.fields(section)} - {"name", "hidden", "train"}
        cs.store(group="model", name=kind,
                 node=node_of(section, name=kind, **{k: defaults[k] for k in names}))
        for env in ENV_SECTIONS:
            preset = training_preset(env, kind)
            cs.store(group="model_preset", name=f"{env}_{kind}", package="model",
                     node={**preset.model_kwargs(), "train": preset.trainer_kwargs()})


# ------------------------------------------------------------ new and resumed runs
RESUMABLE_KEYS = (
    "resume", "device", "num_threads", "logger", "wandb", "video", "video_steps",
    "plot_every", "checkpoint_every", "heatmap_every", "heatmap_bin_size", "collector", "ray",
    "output_dir",
    "model.train.num_threads", "model.train.compile",
)
"""Keys (and sections) a resumed run may change; every other setting is the run's own.

``collector`` and ``ray`` included: a run may be scaled out (or back) when
it resumes; only a ``collector=single`` run resumed as one is exact."""


def new_run_config(cfg: DictConfig, overrides: Iterable[str]) -> FreePlayConfig:
    """The config of a new run, checked, its planner resolved once (``planner.profile``).

    ``overrides``: the command line's (Hydra's ``overrides.task``); the planner
    keys it names keep their values (:func:`~schemas.common.resolve_planner`). The run
    saves this config (``config.yaml``, hparams, resume state), so it says what ran.
    """
    new = load(cfg)
    return resolve_planner(new, get_task(new.env.name, "free_play"), overrides)


def resumed_config(cfg: DictConfig, saved: Mapping, overrides: Iterable[str]) -> FreePlayConfig:
    """The saved config of a run, with this command line's resumable keys applied.

    A resumed run keeps its own settings, its planner as resolved when the run
    started, so they need not be typed again. The command line may change only
    ``RESUMABLE_KEYS``, and ``env.iterations`` when it names it (a run extended
    with more iterations; the caller checks that it is not fewer than the run
    has done): each other key it names (``seed=3``) must keep the run's
    value, and with a group option (``env=``, ``model=``, ``model_preset=``,
    ``budget=``: it names no single key but sets many) the whole config it
    composes, checked and resolved as a new run's, must be the run's, as when
    re-running the run's own command line. Otherwise raises
    :class:`ConfigError` listing the keys that differ.
    """
    overrides = list(overrides)
    current, old = flat_config(cfg), flat_config(saved_free_play_config(saved))
    named = named_keys(overrides)
    extend = EXTENDABLE_KEY in named
    if not named <= current.keys():  # a group option: every key, the planner resolved
        current = flat_config(new_run_config(cfg, overrides))
        named = current.keys() | old.keys()
    conflicts = [
        f"{key}: the run has {old.get(key)!r}, the command line gives {current.get(key)!r}"
        for key in sorted(named)
        if not _resumable(key) and not (extend and key == EXTENDABLE_KEY)
        and current.get(key) != old.get(key)
    ]
    if conflicts:
        raise ConfigError(
            "cannot resume the run in output_dir with different settings (start a new "
            "output_dir instead):\n  " + "\n  ".join(conflicts)
        )
    try:
        merged = free_play_node(saved)
    except Exception as err:  # noqa: BLE001 - any mismatch means an older recipe's run
        raise ConfigError(f"the run's saved config does not fit this recipe: {err}") from err
    for key in RESUMABLE_KEYS + ((EXTENDABLE_KEY,) if extend else ()):
        OmegaConf.update(merged, key, OmegaConf.select(cfg, key), merge=False)
    return load(merged)


EXTENDABLE_KEY = "env.iterations"
"""The one run setting a resumed run may raise: more iterations extend a run."""


def _resumable(key: str) -> bool:
    """Whether ``key`` is, or lies in, one of :data:`RESUMABLE_KEYS`."""
    return any(key == name or key.startswith(f"{name}.") for name in RESUMABLE_KEYS)
