"""Run-directory and command-line helpers shared by the recipes.

The library pieces the recipes compose live in the package
(:mod:`ceeus_torchrl.collection`, :mod:`ceeus_torchrl.runs`,
:mod:`ceeus_torchrl.builders`); nothing of the library imports this file.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import configs
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ceeus_torchrl import runs
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.runs import find_resume_state
from ceeus_torchrl.tasks import get_task

if TYPE_CHECKING:

    pass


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


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when available, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config value device={name!r} is invalid: CUDA is not available")
    return device


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


RESUMABLE_KEYS = (
    "resume", "device", "num_threads", "logger", "wandb", "video", "video_steps",
    "plot_every", "checkpoint_every", "heatmap_every", "heatmap_bin_size", "collector", "ray",
    "output_dir",
    "model.train.num_threads", "model.train.compile",
)
"""Keys (and sections) a resumed run may change; every other setting is the run's own.

``collector`` and ``ray`` included: a run may be scaled out (or back) when
it resumes; only a ``collector=single`` run resumed as one is exact."""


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
    current, old = runs.flat_config(cfg), runs.flat_config(dict(saved))
    named = configs.named_keys(overrides)
    extend = EXTENDABLE_KEY in named
    if not named <= current.keys():  # a group option: every key, the planner resolved
        current = runs.flat_config(new_run_config(cfg, overrides))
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
