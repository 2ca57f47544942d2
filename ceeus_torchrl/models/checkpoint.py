"""Saving and loading world models with their normalisers and optimiser state."""

from __future__ import annotations

import os
import pickle
import re
import tempfile
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ceeus_torchrl.models.gnn import GNNEnsemble
from ceeus_torchrl.models.mlp import MLPEnsemble
from ceeus_torchrl.models.training import EnsembleTrainer

__all__ = [
    "CheckpointError",
    "atomic_torch_save",
    "build_world_model",
    "checkpoint_path",
    "load_world_model",
    "pretrained_names",
    "read_checkpoint",
    "save_world_model",
]

FORMAT = "ceeus_torchrl.world_model/1"
WHAT = "ceeus_torchrl world-model checkpoint"
"""What a world-model checkpoint is called in error messages."""
PRETRAINED_DIR = Path(__file__).resolve().parent.parent / "pretrained"
"""The world models shipped in the package (``pretrained:NAME``; docs/pretrained.md)."""
PRETRAINED_PREFIX = "pretrained:"
_CLASSES = {"GNNEnsemble": GNNEnsemble, "MLPEnsemble": MLPEnsemble}
# The library's file kinds (a format string without its "/version"), to name
# a file of one kind given where another is expected.
_KINDS = {
    "ceeus_torchrl.world_model": "a world-model checkpoint",
    "ceeus_torchrl/free_play_resume": "a free-play resume state",
}
_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's default (zip) format
_PICKLE_PROTO = b"\x80"  # the legacy torch format starts with a pickle protocol opcode


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, with a message naming the file and why.

    A ``ValueError``, so code that catches those keeps working.

    Examples:
        >>> try:
        ...     read_checkpoint("no/such.pt", FORMAT, WHAT)
        ... except CheckpointError as err:
        ...     print(err)
        no/such.pt does not exist
    """


def read_checkpoint(
    path: str | os.PathLike,
    expected_format: str,
    what: str,
    *,
    keys: Iterable[str] = (),
    map_location: str | torch.device | None = "cpu",
) -> dict[str, Any]:
    """Read a torch file safely (``weights_only=True``) and check that it is what is expected.

    Every way the file can be unfit gives one :class:`CheckpointError` whose
    message names the file and the problem (never torch's own advice nor an
    OS error number): it does not exist or cannot be read, it is empty, it is
    truncated or corrupt, it holds something else (another kind of file, a
    plain ``state_dict``, pickled Python objects) or it was saved by another
    format version. The payload must be a dict whose ``"format"`` entry is
    ``expected_format``, a ``"kind/version"`` string.

    Args:
        path: the file.
        expected_format: the ``"format"`` entry it must hold, e.g.
            ``"ceeus_torchrl.world_model/1"``.
        what: what the file should be, for the messages (e.g.
            ``"ceeus_torchrl world-model checkpoint"``).
        keys: entries the payload must also hold.
        map_location: as for ``torch.load``.

    Returns:
        The payload.

    Raises:
        CheckpointError: naming ``path`` and what is wrong with it.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> _ = atomic_torch_save({"format": "demo/1", "x": 1}, folder / "a.pt")
        >>> read_checkpoint(folder / "a.pt", "demo/1", "demo file", keys=["x"])["x"]
        1
        >>> _ = (folder / "b.pt").write_bytes(b"")
        >>> try:
        ...     read_checkpoint(folder / "b.pt", "demo/1", "demo file")
        ... except CheckpointError as err:
        ...     print(str(err).replace(str(folder), "DIR"))
        DIR/b.pt is empty (0 bytes), not a demo file
    """
    path = Path(path)
    head = _read_head(path, what)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - classified below, all mean an unfit file
        # ``from None``: torch's message (its advice on weights_only, an errno)
        # would only confuse; the original stays reachable as __context__.
        raise CheckpointError(_load_problem(path, head, err, what)) from None
    fmt = payload.get("format") if isinstance(payload, Mapping) else None
    if fmt != expected_format:
        if isinstance(fmt, str) and _kind(fmt) == _kind(expected_format):
            raise CheckpointError(
                f"{path} was saved by another format version ({fmt!r}; this version "
                f"of ceeus_torchrl reads {expected_format!r})"
            )
        raise CheckpointError(f"{path} is not a {what} (it holds {_describe(payload)})")
    missing = [key for key in keys if key not in payload]
    if missing:
        raise CheckpointError(
            f"{path} is truncated or corrupt (a {what} without {', '.join(missing)})"
        )
    return dict(payload)


def _read_head(path: Path, what: str) -> bytes:
    """The first bytes of ``path``; a clear error where it is missing, empty or a folder."""
    try:
        with path.open("rb") as f:
            head = f.read(8)
    except FileNotFoundError:
        raise CheckpointError(f"{path} does not exist") from None
    except IsADirectoryError:
        raise CheckpointError(f"{path} is a directory, not a {what}") from None
    except OSError as err:  # e.g. no permission: its text without the errno
        reason = err.strerror or type(err).__name__
        raise CheckpointError(f"{path} cannot be read ({reason.lower()})") from None
    if not head:
        raise CheckpointError(f"{path} is empty (0 bytes), not a {what}")
    return head


def _load_problem(path: Path, head: bytes, err: Exception, what: str) -> str:
    """The message for a ``torch.load`` failure: a corrupt file, or one of pickled objects."""
    torch_file = head.startswith(_ZIP_MAGIC) or head.startswith(_PICKLE_PROTO)
    # A complete torch file that stores Python objects: weights_only refuses
    # their classes ("Unsupported global: GLOBAL module.Name").
    refused = re.search(r"GLOBAL ([\w.]+)", str(err))
    if isinstance(err, pickle.UnpicklingError) and refused and torch_file:
        return (
            f"{path} is not a {what} (it holds pickled Python objects, e.g. "
            f"{refused.group(1)}, which a safe load refuses)"
        )
    if head.startswith(_ZIP_MAGIC) and not zipfile.is_zipfile(path):
        detail = "the archive ends early"  # the zip directory is written last
    elif torch_file:
        detail = f"reading failed with {type(err).__name__}"
    else:
        detail = "it has no torch file header"
    return f"{path} is truncated or corrupt (not a complete torch file: {detail})"


def _kind(fmt: str) -> str:
    return fmt.rpartition("/")[0] or fmt


def _describe(payload: Any) -> str:
    """A few words on what a torch file holds, for "is not a ..." messages."""
    if isinstance(payload, torch.Tensor):
        return f"a tensor of shape {tuple(payload.shape)}"
    if not isinstance(payload, Mapping):
        return f"a {type(payload).__name__}"
    fmt = payload.get("format")
    if isinstance(fmt, str):
        return f"{_KINDS.get(_kind(fmt), 'a file')} of format {fmt!r}"
    if payload and all(isinstance(v, torch.Tensor) for v in payload.values()):
        return f"a plain state_dict of {len(payload)} tensors"
    names = [repr(k) for k in list(payload)[:4]]
    more = ", ..." if len(payload) > 4 else ""
    return f"a dict with keys {', '.join(names)}{more}" if names else "an empty dict"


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
    weights_dtype: torch.dtype | None = None,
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
        weights_dtype: store the learned weights in this dtype (``torch.float16``:
            half the file, for shipping a wide model; the normalisers keep their
            precision); loading casts them back to the model's dtype.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = model.state_dict()
    if weights_dtype is not None:
        weights = {name for name, _ in model.named_parameters()}
        state = {k: v.to(weights_dtype) if k in weights else v for k, v in state.items()}
    payload: dict[str, Any] = {
        "format": FORMAT,
        "config": model.config,
        "model": state,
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
        CheckpointError: naming ``spec`` when no such model, run or file exists.

    Examples:
        >>> checkpoint_path("pretrained:playground").name
        'playground.pt'
    """
    text = os.fspath(spec)
    if text.startswith(PRETRAINED_PREFIX):
        name = text[len(PRETRAINED_PREFIX):]
        path = PRETRAINED_DIR / f"{name}.pt"
        if not path.is_file():
            raise CheckpointError(f"no pretrained model {name!r}; shipped: "
                                  + ", ".join(pretrained_names()))
        return path
    path = Path(text)
    if path.is_dir():
        path = path / "checkpoints" / "model_latest.pt"
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist (give a run directory, a .pt file or "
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
            (the error names the differing fields otherwise). ``None``
            builds one from the saved config.
        trainer: optionally a trainer (of ``model``) to restore.
        map_location: as for ``torch.load``.
        env: the env the model will be used in (``"playground"``,
            ``"construction"``, ``"robodesk"``); an error when the checkpoint records
            another one (its ``extra["env"]``).
        num_objects: the object count it will see; an error for a model
            with a fixed count (the MLP baseline) that differs.

    Returns:
        The loaded model. The checkpoint's ``extra`` dict is its ``checkpoint_extra`` attribute.

    Raises:
        CheckpointError: (a ``ValueError``) naming the file, for a missing,
            empty, corrupt or foreign file, another format version, saved
            weights that do not fit ``model`` or ``trainer``, or a model unfit
            for ``env`` / ``num_objects``.
        ValueError: when ``trainer`` does not train ``model``.

    Examples:
        >>> model = load_world_model("pretrained:playground", env="playground")
        >>> type(model).__name__
        'GNNEnsemble'
    """
    path = checkpoint_path(path)
    payload = read_checkpoint(
        path, FORMAT, WHAT, keys=("config", "model"), map_location=map_location
    )
    config, extra = payload["config"], payload.get("extra") or {}
    if not isinstance(config, Mapping) or not isinstance(extra, Mapping):
        raise CheckpointError(f"{path} is truncated or corrupt (its config is not a dict)")
    saved_env = extra.get("env")
    if env is not None and saved_env != env:
        raise CheckpointError(
            f"{path} holds a model trained in {saved_env!r}, not in {env!r}"
        )
    fixed = config.get("num_objects")
    if num_objects is not None and fixed is not None and fixed != num_objects:
        raise CheckpointError(
            f"the {config.get('class')} in {path} handles exactly {fixed} objects (its "
            f"free-play count), not {num_objects}; other counts need the GNN model"
        )
    if model is None:
        try:
            model = build_world_model(config)
        except (TypeError, ValueError) as err:  # an unknown class or argument
            raise CheckpointError(f"{path} holds a model that cannot be built ({err})") from None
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
            raise CheckpointError(
                f"{path} holds a model of another architecture than the given one ({detail})"
            )
    _load_weights(path, model, payload["model"])
    if trainer is not None:
        if payload.get("trainer") is None:
            raise CheckpointError(f"{path} holds no trainer state")
        if trainer.net is not _unwrap(model):
            raise ValueError(
                "load_world_model: the trainer does not train the given model"
            )
        try:
            trainer.load_state_dict(payload["trainer"])
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise CheckpointError(
                f"{path}: its trainer state does not fit the given trainer "
                f"({type(err).__name__}: {str(err)[:200]})"
            ) from None
    model.checkpoint_extra = dict(extra)
    return model


def _load_weights(path: Path, model: nn.Module, saved: Any) -> None:
    """``model.load_state_dict(saved)``; an error naming the keys that do not fit."""
    if not isinstance(saved, Mapping):
        raise CheckpointError(f"{path} is truncated or corrupt (its weights are not a dict)")
    own = model.state_dict()
    problems = []
    for label, names in (
        ("missing", [k for k in own if k not in saved]),
        ("unexpected", [k for k in saved if k not in own]),
        ("of another shape", [
            f"{k} (saved {tuple(saved[k].shape)} vs model {tuple(own[k].shape)})"
            for k in own
            if k in saved and isinstance(saved[k], torch.Tensor)
            and isinstance(own[k], torch.Tensor) and saved[k].shape != own[k].shape
        ]),
    ):
        if names:
            more = f" and {len(names) - 3} more" if len(names) > 3 else ""
            problems.append(f"{label}: {', '.join(names[:3])}{more}")
    if problems:
        raise CheckpointError(
            f"{path}: the saved weights do not fit the model ({'; '.join(problems)})"
        )
    try:
        model.load_state_dict(saved)
    except (RuntimeError, TypeError, ValueError) as err:  # e.g. a non-tensor entry
        raise CheckpointError(
            f"{path}: the saved weights do not fit the model ({str(err)[:300]})"
        ) from None


def _unwrap(model: nn.Module) -> nn.Module:
    return getattr(model, "module", model)
