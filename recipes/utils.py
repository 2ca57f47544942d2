"""Factories, run-directory helpers and free-play checkpoints shared by the recipes.

Collection (collectors, workers, weight sync, planning records) is in
``collection.py``. Everything here composes library pieces; nothing of the
library imports it.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import dataclasses
import os
import shutil
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

# Headless MuJoCo rendering (videos only): EGL where the library exists. mujoco
# imports the named backend at import time, so never name a missing one.
os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "disable")
import configs  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

from ceeus_torchrl.tasks import get_task  # noqa: E402

if TYPE_CHECKING:
    from torchrl.envs import EnvBase, TransformedEnv

    from ceeus_torchrl.models import EnsembleTrainer, EnsembleWorldModel
    from ceeus_torchrl.planners import ICEMConfig, ICEMPlanner
    from ceeus_torchrl.rewards import EnsembleDisagreementReward, RNDReward, RNDTrainer


class ConfigError(SystemExit):
    """A run that cannot start (a resume conflict, no CUDA, no rendering, a bad checkpoint).

    A ``SystemExit``: the recipe stops with this one line and exit status 1,
    without a traceback.
    """


def remove_if_empty(folder: Path) -> None:
    """Remove ``folder`` when it holds nothing (Hydra creates the run directory before the recipe starts)."""
    with contextlib.suppress(OSError):
        folder.rmdir()


@contextlib.contextmanager
def one_line_errors(run_dir: Path) -> Iterator[None]:
    """Report any error of the block as one line; remove ``run_dir`` if it is still empty.

    The recipes' own errors (:class:`ConfigError`, ``SystemExit``) already
    are one line. Any other exception becomes ``error: Type: message`` with
    exit status 1; ``HYDRA_FULL_ERROR=1`` shows the full traceback instead.
    """
    try:
        yield
    except BaseException as err:
        remove_if_empty(run_dir)
        if isinstance(err, SystemExit) or os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        if isinstance(err, KeyboardInterrupt):
            raise ConfigError("interrupted") from None
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ConfigError(f"error: {type(err).__name__}: {first} "
                          "(HYDRA_FULL_ERROR=1 shows the traceback)") from None


@contextlib.contextmanager
def log_file(path: Path) -> Iterator[None]:
    """Also write the recipe's log lines (logger ``cee_us``, INFO) to ``path``, as they happen."""
    import logging

    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("[%(asctime)s] %(message)s", "%Y-%m-%d %H:%M:%S"))
    logger = logging.getLogger("cee_us")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        handler.close()


def latest_run(parent: Path, env: str, model: str,
               intrinsic_reward: str = "disagreement") -> Path | None:
    """The run in ``parent`` of ``env``, ``model`` and ``intrinsic_reward`` whose
    checkpoint is newest (``resume=latest``)."""
    found = []
    for run_dir in parent.iterdir() if parent.is_dir() else ():
        folder = find_resume_state(run_dir) if run_dir.is_dir() else None
        if folder is None or not (run_dir / "config.yaml").is_file():
            continue
        saved = OmegaConf.load(run_dir / "config.yaml")
        names = (OmegaConf.select(saved, "env.name"), OmegaConf.select(saved, "model.name"),
                 OmegaConf.select(saved, "intrinsic_reward.name", default="disagreement"))
        if names == (env, model, intrinsic_reward):
            found.append(((folder / "state.pt").stat().st_mtime, run_dir))
    return max(found)[1] if found else None


def hparams(cfg: configs.RecipeConfig) -> dict[str, object]:
    """The config as flat scalar hparams (TensorBoard accepts no nesting, lists or None)."""
    return {k: v if isinstance(v, (int, float, str, bool)) else str(v)
            for k, v in flat_config(cfg).items()}


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when available, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config value device={name!r} is invalid: CUDA is not available")
    return device


def require_rendering(what: str) -> None:
    """Fail at start-up, not at the end of a run, when no GL backend is available."""
    if os.environ.get("MUJOCO_GL") == "disable":
        raise ConfigError(
            f"{what} needs MuJoCo rendering, but no GL backend is available: install "
            "Mesa's EGL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri) or set MUJOCO_GL=osmesa"
        )


def make_logger(cfg: configs.FreePlayConfig, run_dir: Path, state_dict: dict | None = None):
    """The TorchRL logger of ``cfg.logger``, writing under ``run_dir/logs``.

    ``state_dict`` (a resumed run's :func:`logger_state`) continues the same
    logger: its counters, and for W&B the same run; the state of another kind
    of logger is ignored. Its saved directory is replaced by ``run_dir``, so a
    run directory that was moved logs where it is now.
    """
    from torchrl.record.loggers import get_logger

    if state_dict is not None:
        if saved_logger_kind(state_dict) == cfg.logger:  # TorchRL's own keys only
            state_dict = {k: v for k, v in state_dict.items() if k != "kind"}
            state_dict["log_dir"] = os.path.abspath(run_dir)  # where the run is now
        else:
            state_dict = None  # another kind of logger named on resume starts afresh

    if cfg.logger == "wandb":  # the W&B run is named after the run directory
        return get_logger("wandb", logger_name=str(run_dir), experiment_name=run_dir.name,
                          state_dict=state_dict, wandb_kwargs={"project": cfg.wandb.project,
                                                               "mode": cfg.wandb.mode})
    return get_logger(cfg.logger, logger_name=str(run_dir), experiment_name="logs",
                      state_dict=state_dict)


def logger_state(logger, kind: str) -> dict[str, Any] | None:
    """What a checkpoint keeps of the TorchRL logger of kind ``kind`` (for :func:`make_logger`)."""
    if logger is None or not hasattr(logger, "state_dict"):
        return None
    return {"kind": kind, **logger.state_dict()}


def saved_logger_kind(state: Mapping[str, Any]) -> str:
    """The kind of logger a saved state belongs to (states saved before :func:`logger_state`
    named it are told apart by what TorchRL keeps for each kind)."""
    if "kind" in state:
        return state["kind"]
    local = state.get("local", {})
    return "wandb" if "id" in local else "csv" if "scalars" in local else "tensorboard"


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


# ------------------------------------------------------------------ factories
def make_env(env: str, task: str, *, device: torch.device, seed: int, max_episode_steps: int,
             **env_kwargs) -> TransformedEnv:
    """The real env ``env`` for ``task``, with ``InitTracker`` for the planner.

    ``env_kwargs``: the env's own arguments (``objects=`` or ``num_blocks=``,
    ``reward_form=``, ...; ROBODESK has no object argument).
    """
    from torchrl.envs import InitTracker, TransformedEnv

    from ceeus_torchrl.envs import ENV_CLASSES

    base = ENV_CLASSES[env](task=task, seed=seed, max_episode_steps=max_episode_steps, device=device,
                     **env_kwargs)
    return TransformedEnv(base, InitTracker())


def env_dims(env) -> dict[str, int]:
    """Agent, object, static and action sizes read off an env's specs."""
    obs = env.observation_spec
    objects = obs["objects"]
    return {
        "agent_dim": obs["agent", "observation"].shape[-1],
        "object_dim": objects["observation"].shape[-1],
        "static_dim": objects["static"].shape[-1] if "static" in objects.keys() else 0,
        "action_dim": env.action_spec.shape[-1],
    }


def make_world_model(section: configs.ModelSection, env: EnvBase) -> EnsembleWorldModel:
    """The GNN ensemble, or the MLP baseline for the env's object count, of the model section."""
    from ceeus_torchrl.models import GNNEnsemble, MLPEnsemble

    kwargs = {k: v for k, v in dataclasses.asdict(section).items() if k not in ("name", "train")}
    if section.name == "gnn":
        return GNNEnsemble(**env_dims(env), **kwargs)
    num_objects = env.observation_spec["objects", "observation"].shape[-2]
    return MLPEnsemble(**env_dims(env), num_objects=num_objects, **kwargs)


def make_planner(config: ICEMConfig, env: EnvBase, model: EnsembleWorldModel, reward: torch.nn.Module,
                 *, seed: int, compile: bool, matmul_dtype: str) -> ICEMPlanner:
    """iCEM with ``config`` over the model env of ``env``'s specs and ``WorldModelWrapper(model, reward)``."""
    from torchrl.modules import WorldModelWrapper

    from ceeus_torchrl.envs import ObjectCentricModelEnv
    from ceeus_torchrl.planners import ICEMPlanner

    model_env = ObjectCentricModelEnv.from_env(env, WorldModelWrapper(model, reward))
    return ICEMPlanner(model_env, config, seed=seed, compile=compile, matmul_dtype=matmul_dtype)


def make_intrinsic_reward(section: configs.IntrinsicRewardSection, model: EnsembleWorldModel,
                          env: EnvBase | None) -> EnsembleDisagreementReward | RNDReward:
    """The planner's intrinsic reward of ``section``: the ensemble's disagreement (its
    normalised units read the model's target normaliser scales), or a new RND module
    for the state of ``env`` (only read for RND), on the model's device."""
    from ceeus_torchrl.rewards import EnsembleDisagreementReward, RNDReward

    if section.name == "rnd":
        dims = env_dims(env)
        num_objects = env.observation_spec["objects", "observation"].shape[-2]
        device = next(model.parameters()).device
        return RNDReward(dims["agent_dim"], dims["object_dim"], num_objects,
                         **section.reward_kwargs()).to(device)
    # The model's output (delta) normalisers themselves, not their scale tensors: the
    # reward reads their current scales, also after a weight sync replaced the buffers
    # (TorchRL's first sync of a worker does).
    scales = ({"agent_scale": model.module.agent_delta_norm,
               "object_scale": model.module.object_delta_norm}
              if section.space == "normalized" else {})
    return EnsembleDisagreementReward(section.disagreement, section.space, **scales)


def make_rnd_trainer(section: configs.IntrinsicRewardSection, reward: torch.nn.Module, *,
                     seed: int) -> RNDTrainer | None:
    """The RND module's trainer for ``intrinsic_reward=rnd`` (``None`` otherwise)."""
    from ceeus_torchrl.rewards import RNDTrainer

    if section.name != "rnd":
        return None
    return RNDTrainer(reward, **section.trainer_kwargs(), seed=seed)


def make_trainer(train: configs.TrainSection, model: EnsembleWorldModel, *,
                 seed: int) -> EnsembleTrainer:
    """The ensemble trainer with the model section's training settings."""
    from ceeus_torchrl.models import EnsembleTrainer

    kwargs = dataclasses.asdict(train)
    del kwargs["num_threads"]  # the recipe's, see torch_threads
    return EnsembleTrainer(model, **kwargs, seed=seed)


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch threads (``None``: as they are), then restore."""
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)

def base_envs(env: EnvBase) -> list:
    """The MuJoCo envs inside a collection env (one, or a ``SerialEnv``'s, in order)."""
    from torchrl.envs import SerialEnv, TransformedEnv

    base = env.base_env if isinstance(env, TransformedEnv) else env
    if isinstance(base, SerialEnv):
        if base.is_closed:
            base.start()
        return list(base._envs)
    return [base]
def train_metrics(result) -> dict[str, float]:
    """Per-member and mean losses of one training call, for the logger."""
    out = {"train/loss": result.train_loss.mean().item(), "train/steps": result.num_steps}
    out.update({f"train/loss_member_{i}": v for i, v in enumerate(result.train_loss.tolist())})
    if result.held_out_loss is not None:
        out["heldout/loss"] = result.held_out_loss.mean().item()
        out.update({f"heldout/loss_member_{i}": v
                    for i, v in enumerate(result.held_out_loss.tolist())})
    return out


def rnd_metrics(result) -> dict[str, float]:
    """The RND module's training of one iteration (none without ``intrinsic_reward=rnd``)."""
    if result is None:
        return {}
    return {"rnd/loss": result.loss[-1].item(), "rnd/steps": result.num_steps}


# --------------------------------------------------------------- checkpoints
RESUME_DIR = "resume"


def _numpy_state_to_tensors(state: tuple) -> tuple:
    name, keys, pos, has_gauss, cached = state
    return (name, torch.from_numpy(keys.copy()), int(pos), int(has_gauss), float(cached))


def rng_snapshot(env, planner) -> dict:
    """Every generator's state now (a copy): global, each env's and the planner's.

    Taken after every round of episodes, it is what a run stopped before the
    next round saves, so that the resumed run draws the same episodes.
    """
    import copy
    import random

    return copy.deepcopy({
        "torch": torch.get_rng_state(),
        # numpy's state holds an array: stored as a tensor so weights_only loading works.
        "numpy": _numpy_state_to_tensors(np.random.get_state()),
        "python": random.getstate(),
        # The collector has already reset the envs for the next episode: store each
        # generator as it was before that reset, so the resumed run redraws it. None:
        # the envs and planners live in scaled-out workers and are not saved.
        "env": None if env is None else [e.last_reset_rng_state for e in base_envs(env)],
        "planner": None if planner is None else planner.planning_state(),
    })


def _set_rng_state(state: Mapping, env) -> bool:
    """Restore the global generators, and the envs' where saved; whether the envs' were."""
    import random

    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy(), pos, has_gauss, cached))
    random.setstate(state["python"])
    saved = state["env"]
    if isinstance(saved, Mapping):  # a checkpoint of one env (before env.num_envs)
        saved = [saved]
    if env is None or saved is None:
        return False
    envs = base_envs(env)
    if len(saved) != len(envs):
        return False
    for base, env_state in zip(envs, saved, strict=True):
        base.set_rng_state(env_state)
    return True


def save_checkpoint(run_dir: Path, iteration: int, *, config: configs.FreePlayConfig, history,
                    model, trainer, rng: dict, buffer, logger=None, reward=None, rnd_trainer=None,
                    partial: Mapping[str, Any] | None = None) -> None:
    """Write the world-model checkpoint and the full resume state, both atomically.

    ``checkpoints/model_iter_XXXX.pt`` (kept for every checkpoint, for zero-shot
    evaluation of intermediate models) and ``checkpoints/model_latest.pt`` hold
    the model with its normalisers (``model_iter_0250.pt`` is the model after
    250 iterations, the original's ``checkpoints_249``). ``resume/`` holds
    the resolved config and everything an exact resume needs: optimiser, the
    intrinsic reward's state (``reward``: an RND module's networks and
    statistics, and ``rnd_trainer``'s optimiser; the disagreement reward has none), the
    generators of :func:`rng_snapshot` ``rng`` (each env's of a batched env and
    the planner's; ``None`` for scaled-out collectors, whose envs and planners
    live in their workers), the iteration counter, the metric history and the
    replay buffer. ``partial``: a run stopped inside iteration ``iteration``
    (``{"rounds": rounds of episodes collected, "stats": collection.CollectionStats.state_dict()}``;
    all rounds collected means its training is pending); then only ``resume/``
    is written. It is written to ``resume.tmp/`` and swapped in by renames, so
    a crash at any point leaves a complete previous checkpoint (``resume/``
    or, mid-swap, ``resume.old/``).
    """
    from ceeus_torchrl.models import atomic_torch_save, save_world_model

    env_name = config.env.name
    if partial is None:
        ckpt_dir = run_dir / "checkpoints"
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        extra = {"env": env_name, "iteration": iteration}
        save_world_model(ckpt_dir / f"model_iter_{iteration:04d}.pt", model, extra=extra)
        shutil.copyfile(ckpt_dir / f"model_iter_{iteration:04d}.pt", ckpt_dir / ".model_latest.tmp")
        os.replace(ckpt_dir / ".model_latest.tmp", ckpt_dir / "model_latest.pt")

    tmp, final, old = (run_dir / f"{RESUME_DIR}{s}" for s in (".tmp", "", ".old"))
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    state = {
        "format": RESUME_FORMAT,
        "env": env_name,
        "config": dataclasses.asdict(config),
        "iteration": iteration,
        "partial": None if partial is None else dict(partial),
        "history": history,
        "model": model.state_dict(),
        "trainer": trainer.state_dict(),
        "reward": {} if reward is None else reward.state_dict(),
        "rnd_trainer": None if rnd_trainer is None else rnd_trainer.state_dict(),
        "rng": rng,
        "logger": logger_state(logger, config.logger),
    }
    atomic_torch_save(state, tmp / "state.pt")
    buffer.dumps(tmp / "buffer")
    if final.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)


RESUME_FORMAT = "ceeus_torchrl/free_play_resume/1"
"""The resume state's format (``partial`` is absent in the checkpoints of older versions)."""


RESUMABLE_KEYS = (
    "resume", "device", "num_threads", "logger", "wandb", "video", "video_steps",
    "plot_every", "checkpoint_every", "heatmap_every", "heatmap_bin_size", "collector", "ray",
    "output_dir",
    "model.train.num_threads", "model.train.compile",
)
"""Keys (and sections) a resumed run may change; every other setting is the run's own.

``collector`` and ``ray`` included: a run may be scaled out (or back) when
it resumes; only a ``collector=single`` run resumed as one is exact."""


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, object]:
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        out.update(_flatten(value, f"{name}.") if isinstance(value, Mapping) else {name: value})
    return out


def flat_config(cfg: object) -> dict[str, object]:
    """A config (dataclasses, DictConfig or dict) as ``{"a.b.c": value}`` (lists and ``None`` kept)."""
    if dataclasses.is_dataclass(cfg):
        cfg = dataclasses.asdict(cfg)
    elif isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    return _flatten(cfg)


def new_run_config(cfg: DictConfig, overrides: Iterable[str]) -> configs.FreePlayConfig:
    """The config of a new run, checked, its planner resolved once (``planner.profile``).

    ``overrides``: the command line's (Hydra's ``overrides.task``); the planner
    keys it names keep their values (:func:`configs.resolve_planner`). The run
    saves this config (``config.yaml``, hparams, resume state), so it says what ran.
    """
    new = configs.load(cfg)
    return configs.resolve_planner(new, get_task(new.env.name, "free_play"), overrides)


def resumed_config(cfg: DictConfig, saved: Mapping, overrides: Iterable[str]) -> configs.FreePlayConfig:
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
    current, old = flat_config(cfg), flat_config(dict(saved))
    named = configs.named_keys(overrides)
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
        merged = configs.free_play_node(saved)
    except Exception as err:  # noqa: BLE001 - any mismatch means an older recipe's run
        raise ConfigError(f"the run's saved config does not fit this recipe: {err}") from err
    for key in RESUMABLE_KEYS + ((EXTENDABLE_KEY,) if extend else ()):
        OmegaConf.update(merged, key, OmegaConf.select(cfg, key), merge=False)
    return configs.load(merged)


EXTENDABLE_KEY = "env.iterations"
"""The one run setting a resumed run may raise: more iterations extend a run."""


def _resumable(key: str) -> bool:
    """Whether ``key`` is, or lies in, one of :data:`RESUMABLE_KEYS`."""
    return any(key == name or key.startswith(f"{name}.") for name in RESUMABLE_KEYS)


def find_resume_state(run_dir: Path) -> Path | None:
    """The complete resume folder of a run, if any (``resume/``, else ``resume.old/``)."""
    for name in (RESUME_DIR, f"{RESUME_DIR}.old"):
        folder = run_dir / name
        if (folder / "state.pt").is_file() and (folder / "buffer").is_dir():
            return folder
    return None


def read_resume_state(folder: Path) -> dict:
    """Load and check ``folder/state.pt``; one clear line when it is unfit (any way)."""
    from ceeus_torchrl.models import CheckpointError, read_checkpoint

    try:
        return read_checkpoint(folder / "state.pt", RESUME_FORMAT,
                               "ceeus_torchrl free-play resume state",
                               keys=("config", "iteration", "model", "trainer", "rng"))
    except CheckpointError as err:
        raise ConfigError(f"cannot resume: {err}") from None


@dataclasses.dataclass
class Resumed:
    """Where a resumed run goes on (:func:`load_resume_state`)."""

    iteration: int
    """Iterations finished (and trained)."""
    rounds: int
    """Rounds of episodes of iteration ``iteration`` already collected (0: none)."""
    stats: dict
    """Their :class:`collection.CollectionStats` state."""
    history: list[dict]
    logger_state: dict | None
    planner_state: dict | None
    """``None`` where the envs' generators could not be restored (see :func:`load_resume_state`)."""


def load_resume_state(folder: Path, state: Mapping, *, model, trainer, env, buffer,
                      reward=None, rnd_trainer=None) -> Resumed:
    """Restore a run from its resume ``state`` (all but the planner, see below).

    ``env``: the in-process collection env (``None`` for scaled-out
    collectors, whose envs live in their workers). ``buffer``'s storage may
    be larger than the saved one (a run extended with more iterations).

    Returns:
        Where the run goes on. Its ``planner_state`` is ``None`` where the
        envs' generators could not be restored (the run was collected by
        workers, or ``env`` is ``None``): then the resumed run is not exact
        and draws new streams (:func:`collection.stream_seed`). Restore the planner with
        ``load_planning_state`` only after building the collector: the
        collector runs the policy once when it is built, which would advance
        the restored generators.
    """
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

    model.load_state_dict(state["model"])
    trainer.load_state_dict(state["trainer"])
    if reward is not None:  # resume states of older versions hold no reward state
        reward.load_state_dict(state.get("reward", {}))
    if rnd_trainer is not None:
        rnd_trainer.load_state_dict(state["rnd_trainer"])
    exact = _set_rng_state(state["rng"], env)
    saved = state["config"]["env"]
    saved_size = saved["iterations"] * saved["episodes_per_iteration"] * saved["episode_length"]
    if saved_size == buffer.storage.max_size:
        buffer.loads(folder / "buffer")
    else:  # extended: the saved transitions, in order, into the larger storage
        scratch = folder.parent / "buffer_storage.extend"
        shutil.rmtree(scratch, ignore_errors=True)
        old = TensorDictReplayBuffer(storage=LazyMemmapStorage(saved_size, scratch_dir=scratch))
        old.loads(folder / "buffer")
        buffer.extend(old[:len(old)])
        del old
        shutil.rmtree(scratch, ignore_errors=True)
    partial = state.get("partial") or {"rounds": 0, "stats": {}}
    return Resumed(iteration=state["iteration"], rounds=partial["rounds"], stats=partial["stats"],
                   history=list(state["history"]), logger_state=state["logger"],
                   planner_state=state["rng"]["planner"] if exact else None)


def free_play_data(run_dir: Path) -> tuple[dict, TensorDictBase]:
    """A free-play run's saved config and its transitions ``[M]``, in collection order.

    The transitions are the replay buffer of the run's latest checkpoint (its
    resume state), read into memory; each episode's steps are contiguous.
    Raises :class:`ConfigError` naming the directory when it holds no run.
    """
    import tempfile

    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

    folder = find_resume_state(run_dir) if run_dir.is_dir() else None
    if folder is None:
        raise ConfigError(f"{run_dir} holds no free-play run with a checkpoint "
                          "(give a run directory of recipes/cee_us.py)")
    saved = read_resume_state(folder)["config"]
    env = saved["env"]
    size = env["iterations"] * env["episodes_per_iteration"] * env["episode_length"]
    with tempfile.TemporaryDirectory() as scratch:
        buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(size, scratch_dir=scratch))
        buffer.loads(folder / "buffer")
        transitions = buffer[:len(buffer)].clone().to_tensordict()  # into memory, then the scratch goes
    return saved, transitions


def truncate_csv_logs(log_dir: Path, start_iteration: int) -> None:
    """Drop CSV rows logged at or after ``start_iteration`` (work redone after a resume)."""
    for csv_file in Path(log_dir).rglob("*.csv"):
        rows = csv_file.read_text().splitlines()
        kept = [r for r in rows if r and int(float(r.split(",")[0])) < start_iteration]
        csv_file.write_text("".join(f"{r}\n" for r in kept))
