"""Saving and loading world models with their normalisers and optimiser state."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ceeus_torchrl.models.gnn import GNNEnsemble
from ceeus_torchrl.models.mlp import MLPEnsemble
from ceeus_torchrl.models.training import EnsembleTrainer

__all__ = [
    "atomic_torch_save",
    "build_world_model",
    "checkpoint_path",
    "load_world_model",
    "pretrained_names",
    "save_world_model",
]

FORMAT = "ceeus_torchrl.world_model/1"
PRETRAINED_DIR = Path(__file__).resolve().parent.parent / "pretrained"
"""The world models shipped in the package (``pretrained:NAME``; docs/pretrained.md)."""
PRETRAINED_PREFIX = "pretrained:"
_CLASSES = {"GNNEnsemble": GNNEnsemble, "MLPEnsemble": MLPEnsemble}


def build_world_model(config: Mapping[str, Any]) -> GNNEnsemble | MLPEnsemble:
    """Build a fresh model from an architecture config (``model.config``)."""
    kwargs = dict(config)
    name = kwargs.pop("class", None)
    if name not in _CLASSES:
        raise ValueError(
            f"unknown world-model class {name!r}; known: {sorted(_CLASSES)}"
        )
    return _CLASSES[name](**kwargs)


def save_world_model(
    path: str | os.PathLike,
    model: GNNEnsemble | MLPEnsemble,
    trainer: EnsembleTrainer | None = None,
    *,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write model weights + normalisers (+ trainer/optimiser state) atomically.

    The file is a dict of state_dicts plus the architecture config, loadable
    with ``torch.load(weights_only=True)``; it is written to a temporary file
    in the same folder and moved into place with ``os.replace``.

    Args:
        path: destination file.
        model: the ensemble (its normalisers are buffers of its state_dict).
        trainer: optionally its trainer (optimiser state, shuffling RNG, counters).
        extra: optional small picklable-free metadata (numbers, strings, tensors).

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {
        "format": FORMAT,
        "config": model.config,
        "model": model.state_dict(),
        "trainer": None if trainer is None else trainer.state_dict(),
        "extra": dict(extra) if extra else {},
    }
    return atomic_torch_save(payload, path)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temporary file in the same folder, then rename it over ``path``.

    A crash mid-write leaves the previous file intact (and no partial file).

    Args:
        obj: what to save.
        path: destination file.

    Returns:
        The path written.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def pretrained_names() -> list[str]:
    """The names of the shipped world models (``pretrained:NAME``).

    Examples:
        >>> "playground" in pretrained_names()
        True
    """
    return sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt"))


def checkpoint_path(spec: str | os.PathLike) -> Path:
    """The checkpoint file that ``spec`` names.

    Args:
        spec: ``pretrained:NAME`` (a world model shipped in the package), a
            free-play run directory (its ``checkpoints/model_latest.pt``) or a
            checkpoint file.

    Returns:
        The file's path.

    Raises:
        ValueError: naming ``spec`` when no such model, run or file exists.

    Examples:
        >>> checkpoint_path("pretrained:playground").name
        'playground.pt'
    """
    text = os.fspath(spec)
    if text.startswith(PRETRAINED_PREFIX):
        name = text[len(PRETRAINED_PREFIX):]
        path = PRETRAINED_DIR / f"{name}.pt"
        if not path.is_file():
            raise ValueError(f"no pretrained model {name!r}; shipped: "
                             + ", ".join(pretrained_names()))
        return path
    path = Path(text)
    if path.is_dir():
        path = path / "checkpoints" / "model_latest.pt"
    if not path.is_file():
        raise ValueError(f"{path} does not exist (give a run directory, a .pt file or "
                         f"{PRETRAINED_PREFIX}NAME)")
    return path


def load_world_model(
    path: str | os.PathLike,
    model: GNNEnsemble | MLPEnsemble | None = None,
    trainer: EnsembleTrainer | None = None,
    *,
    map_location: str | torch.device | None = "cpu",
    env: str | None = None,
    num_objects: int | None = None,
) -> GNNEnsemble | MLPEnsemble:
    """Load a checkpoint written by :func:`save_world_model`, checking what it is for.

    Args:
        path: the checkpoint file, a free-play run directory or
            ``pretrained:NAME`` (see :func:`checkpoint_path`).
        model: a model to load into; its architecture must match the saved one
            (``ValueError`` naming the differing fields otherwise). ``None``
            builds one from the saved config.
        trainer: optionally a trainer (of ``model``) to restore.
        map_location: as for ``torch.load``.
        env: the env the model will be used in (``"playground"`` /
            ``"construction"``); ``ValueError`` when the checkpoint records
            another one (its ``extra["env"]``).
        num_objects: the object count it will see; ``ValueError`` for a model
            with a fixed count (the MLP baseline) that differs.

    Returns:
        The loaded model. The checkpoint's ``extra`` dict is its ``checkpoint_extra`` attribute.

    Raises:
        ValueError: on a corrupt or foreign file, or a model unfit for ``env`` / ``num_objects``.
    """
    path = checkpoint_path(path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ValueError(
            f"{path}: cannot be read (corrupt or not a checkpoint; {type(err).__name__})"
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not a ceeus_torchrl world-model checkpoint")
    config = payload["config"]
    saved_env = payload.get("extra", {}).get("env")
    if env is not None and saved_env != env:
        raise ValueError(f"{path} holds a model trained in {saved_env!r}, not in {env!r}")
    fixed = config.get("num_objects")
    if num_objects is not None and fixed is not None and fixed != num_objects:
        raise ValueError(
            f"the {config['class']} in {path} handles exactly {fixed} objects (its "
            f"free-play count), not {num_objects}; other counts need the GNN model"
        )
    if model is None:
        model = build_world_model(config)
    else:
        current = model.config
        diff = sorted(
            k for k in set(config) | set(current) if config.get(k) != current.get(k)
        )
        if diff:
            detail = ", ".join(
                f"{k}: saved {config.get(k)!r} vs model {current.get(k)!r}"
                for k in diff
            )
            raise ValueError(
                f"{path}: checkpoint architecture differs from the model ({detail})"
            )
    model.load_state_dict(payload["model"])
    if trainer is not None:
        if payload["trainer"] is None:
            raise ValueError(f"{path}: the checkpoint holds no trainer state")
        if trainer.net is not _unwrap(model):
            raise ValueError(
                "load_world_model: the trainer does not train the given model"
            )
        trainer.load_state_dict(payload["trainer"])
    model.checkpoint_extra = payload.get("extra", {})
    return model


def _unwrap(model: nn.Module) -> nn.Module:
    return getattr(model, "module", model)
