"""A free-play run's state on disk: checkpoints, the exact-resume bundle, generators, logs.

A run directory holds ``checkpoints/`` (the world model after every
checkpointed iteration, :func:`save_run_state`), ``resume/`` (everything an
exact resume needs, swapped in atomically), ``logs/`` (the TorchRL logger's)
and ``config.yaml``.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import os
import random
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from ceeus_torchrl.collection.envs import base_envs
from ceeus_torchrl.errors import ConfigError

RESUME_FORMAT = "ceeus_torchrl/free_play_resume/1"
"""The resume state's format (``partial`` is absent in the checkpoints of older versions)."""


RESUME_DIR = "resume"


def _numpy_state_to_tensors(state: tuple) -> tuple:
    name, keys, pos, has_gauss, cached = state
    return (name, torch.from_numpy(keys.copy()), int(pos), int(has_gauss), float(cached))


def rng_snapshot(env, planner) -> dict:
    """Every generator's state now (a copy): global, each env's and the planner's.

    Taken after every round of episodes, it is what a run stopped before the
    next round saves, so that the resumed run draws the same episodes.
    """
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


def restore_rng_state(state: Mapping, env) -> bool:
    """Restore the global generators, and the envs' where saved; whether the envs' were."""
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


def save_checkpoint(run_dir: Path, iteration: int, *, config: Any, history,
                    model, trainer, rng: dict, buffer, logger=None, reward=None, rnd_trainer=None,
                    partial: Mapping[str, Any] | None = None) -> None:
    """Write the world-model checkpoint and the full resume state, both atomically.

    ``config``: the run's resolved config, a dataclass with ``env.name`` and
    ``logger`` (the free-play recipe's ``FreePlayConfig``), saved as a dict.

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
    (``{"rounds": rounds of episodes collected, "stats": CollectionStats.state_dict()}``;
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
    """Their :class:`~ceeus_torchrl.collection.CollectionStats` state."""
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
        and draws new streams (:func:`~ceeus_torchrl.collection.stream_seed`). Restore the planner with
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
    exact = restore_rng_state(state["rng"], env)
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


def make_logger(kind: str, run_dir: Path, state_dict: dict | None = None, *,
                wandb: Any = None):
    """The TorchRL logger of ``kind`` (csv, tensorboard, wandb), writing under ``run_dir/logs``.

    ``wandb``: the W&B ``project`` and ``mode`` (a ``WandbSection``) for ``kind="wandb"``.

    ``state_dict`` (a resumed run's :func:`logger_state`) continues the same
    logger: its counters, and for W&B the same run; the state of another kind
    of logger is ignored. Its saved directory is replaced by ``run_dir``, so a
    run directory that was moved logs where it is now.
    """
    from torchrl.record.loggers import get_logger

    if state_dict is not None:
        if saved_logger_kind(state_dict) == kind:  # TorchRL's own keys only
            state_dict = {k: v for k, v in state_dict.items() if k != "kind"}
            state_dict["log_dir"] = os.path.abspath(run_dir)  # where the run is now
        else:
            state_dict = None  # another kind of logger named on resume starts afresh

    if kind == "wandb":  # the W&B run is named after the run directory
        return get_logger("wandb", logger_name=str(run_dir), experiment_name=run_dir.name,
                          state_dict=state_dict, wandb_kwargs={"project": wandb.project,
                                                               "mode": wandb.mode})
    return get_logger(kind, logger_name=str(run_dir), experiment_name="logs",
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


# ------------------------------------------------------------------ configs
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


def hparams(cfg: object) -> dict[str, object]:
    """The config as flat scalar hparams (TensorBoard accepts no nesting, lists or None)."""
    return {k: v if isinstance(v, (int, float, str, bool)) else str(v)
            for k, v in flat_config(cfg).items()}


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
