"""What a command-line run needs around the library: one-line errors (Hydra's included),
a log file, the device, the seeds, and the newest run of a kind (``resume=latest``)."""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.runs.state import find_resume_state


def remove_if_empty(folder: Path) -> None:
    """Remove ``folder`` when it holds nothing (Hydra creates the run directory before the recipe starts)."""
    with contextlib.suppress(OSError):
        folder.rmdir()


_ONE_LINE = "CEEUS_ONE_LINE_ERRORS"
"""Set by :func:`launch`: it asked Hydra to raise (``HYDRA_FULL_ERROR``), the user did not."""


def _full_traceback() -> bool:
    return os.environ.get("HYDRA_FULL_ERROR") == "1" and os.environ.get(_ONE_LINE) != "1"


QUIET_LOGGERS = ("absl",)
"""Libraries whose INFO lines a recipe's log leaves out (dm_control's ``MUJOCO_GL=egl,
attempting to import ...`` and ``MuJoCo library version is ...``, through absl)."""


def quiet_library_loggers() -> None:
    """Show only warnings and errors of :data:`QUIET_LOGGERS` in a recipe's INFO log."""
    for name in QUIET_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)


def launch(main: Callable[[], object]) -> None:
    """Run a recipe's ``@hydra.main`` function; a command line that Hydra cannot compose
    (an unknown option, a value of the wrong type or not among a setting's choices)
    exits with one line naming the key, as the recipes' own start-up errors do.

    Hydra raises its errors instead of printing its report while ``HYDRA_FULL_ERROR=1``,
    so this sets it; a user who sets it gets Hydra's full report and tracebacks.
    """
    quiet_library_loggers()
    if _full_traceback():
        main()
        return
    os.environ["HYDRA_FULL_ERROR"] = os.environ[_ONE_LINE] = "1"
    with one_line_config_errors():
        main()


@contextlib.contextmanager
def one_line_config_errors() -> Iterator[None]:
    """Turn Hydra's and OmegaConf's composition errors in the block into
    ``SystemExit("config error: KEY: message")``, one line."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        yield
    except (HydraException, OmegaConfBaseException) as err:
        raise SystemExit(f"config error: {_composition_message(err)}") from None


def did_you_mean(name: str, known: Iterable[str], prefix: str = "") -> str:
    """`` (did you mean PREFIX+X?)`` for the known name X closest to ``name``, else ``""``."""
    import difflib

    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.5)
    return f" (did you mean {prefix}{close[0]}?)" if close else ""


def _composition_message(err: BaseException) -> str:
    import dataclasses

    from hydra.errors import MissingConfigException
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError

    if isinstance(err, MissingConfigException) and err.missing_cfg_file:
        group, _, option = err.missing_cfg_file.rpartition("/")
        known = f" (options: {', '.join(err.options)})" if err.options else ""
        hint = did_you_mean(option, err.options or ())
        return f"{group + '=' if group else ''}{option}: no such option{hint or known}"
    cause = err.__cause__ if err.__cause__ is not None else err
    key = getattr(cause, "full_key", None)
    first = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
    if key and isinstance(cause, (ConfigAttributeError, ConfigKeyError)):
        section = getattr(cause, "object_type", None)
        if dataclasses.is_dataclass(section):  # an unknown key: the section's closest one
            parent, _, name = key.rpartition(".")
            first += did_you_mean(name, [f.name for f in dataclasses.fields(section)],
                                  prefix=f"{parent}." if parent else "")
    return f"{key}: {first}" if key else first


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
        if isinstance(err, SystemExit) or _full_traceback():
            raise
        if isinstance(err, KeyboardInterrupt):
            raise ConfigError("interrupted") from None
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ConfigError(f"error: {type(err).__name__}: {first} "
                          "(HYDRA_FULL_ERROR=1 shows the traceback)") from None


@contextlib.contextmanager
def log_file(path: Path) -> Iterator[None]:
    """Also write the recipe's log lines (logger ``cee_us``, INFO) to ``path``, as they happen."""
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
