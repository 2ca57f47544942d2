"""Every unfit checkpoint gives one clear ``CheckpointError`` naming the file and the problem."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ceeus_torchrl.models import (
    CheckpointError,
    EnsembleTrainer,
    GNNEnsemble,
    load_world_model,
    read_checkpoint,
    save_world_model,
)

RESUME_FORMAT = "ceeus_torchrl/free_play_resume/1"


class Opaque:
    """A Python object: a safe (weights-only) load refuses its class."""


def _model(hidden: int = 8) -> GNNEnsemble:
    torch.manual_seed(0)
    return GNNEnsemble(agent_dim=2, object_dim=3, action_dim=2, hidden=hidden)


@pytest.fixture
def good(tmp_path: Path) -> Path:
    return save_world_model(tmp_path / "good.pt", _model(), extra={"env": "playground"})


def _error(path: Path | str, *args, **kwargs) -> str:
    """``load_world_model``'s message, checked for the file's name and for torch's noise."""
    with pytest.raises(CheckpointError) as info:
        load_world_model(path, *args, **kwargs)
    message = str(info.value)
    assert str(path) in message
    assert "weights_only" not in message and "Errno" not in message
    assert "\n" not in message  # one line
    # A torch error is not shown with it (it stays reachable as __context__).
    err = info.value
    assert err.__cause__ is None and (err.__context__ is None or err.__suppress_context__)
    assert isinstance(err, ValueError)
    return message


def test_a_good_checkpoint_loads(good: Path):
    assert isinstance(load_world_model(good, env="playground"), GNNEnsemble)
    assert read_checkpoint(good, "ceeus_torchrl.world_model/1", "x")["extra"]["env"] == "playground"


def test_random_bytes_are_corrupt(tmp_path: Path):
    bad = tmp_path / "random.pt"
    bad.write_bytes(torch.randint(0, 256, (4096,), generator=torch.Generator().manual_seed(0),
                                  dtype=torch.uint8).numpy().tobytes())
    assert "is truncated or corrupt (not a complete torch file" in _error(bad)
    (tmp_path / "text.pt").write_text("not a checkpoint")
    assert "is truncated or corrupt" in _error(tmp_path / "text.pt")


@pytest.mark.parametrize("fraction", [0.5, 0.01, 0.99])
def test_a_truncated_checkpoint_is_named_so(good: Path, tmp_path: Path, fraction: float):
    data = good.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: max(1, int(len(data) * fraction))])
    assert "is truncated or corrupt (not a complete torch file" in _error(cut)


def test_a_truncated_legacy_format_file_is_named_so(tmp_path: Path):
    legacy = tmp_path / "legacy.pt"
    torch.save(_model().state_dict(), legacy, _use_new_zipfile_serialization=False)
    legacy.write_bytes(legacy.read_bytes()[:300])
    assert "is truncated or corrupt" in _error(legacy)


def test_an_empty_file(tmp_path: Path):
    empty = tmp_path / "empty.pt"
    empty.touch()
    assert "is empty (0 bytes)" in _error(empty)


def test_a_missing_file_or_run(tmp_path: Path):
    assert "does not exist" in _error(tmp_path / "nope.pt")
    assert "does not exist" in _error(tmp_path / "run" / "checkpoints" / "model_latest.pt")
    (tmp_path / "run").mkdir()  # a run directory without checkpoints
    with pytest.raises(CheckpointError, match="run/checkpoints/model_latest.pt does not exist"):
        load_world_model(tmp_path / "run")
    with pytest.raises(CheckpointError, match="nope.pt does not exist"):
        read_checkpoint(tmp_path / "nope.pt", RESUME_FORMAT, "free-play resume state")


@pytest.mark.parametrize(
    ("payload", "holds"),
    [
        (lambda: _model().state_dict(), "a plain state_dict of"),
        (lambda: {"format": RESUME_FORMAT, "iteration": 3}, "a free-play resume state"),
        (lambda: {"weights": [1, 2]}, "a dict with keys 'weights'"),
        (lambda: [1, 2, 3], "a list"),
        (lambda: torch.zeros(3), "a tensor of shape (3,)"),
        (lambda: Opaque(), "pickled Python objects, e.g. test_checkpoint_errors.Opaque"),
    ],
    ids=["state_dict", "resume_state", "dict", "list", "tensor", "pickled_object"],
)
def test_a_torch_file_of_another_kind(tmp_path: Path, payload, holds: str):
    other = tmp_path / "other.pt"
    torch.save(payload(), other)
    message = _error(other)
    assert "is not a ceeus_torchrl world-model checkpoint (it holds " in message
    assert holds in message


def test_another_format_version(good: Path, tmp_path: Path):
    payload = torch.load(good, weights_only=True)
    payload["format"] = "ceeus_torchrl.world_model/0"
    old = tmp_path / "old.pt"
    torch.save(payload, old)
    message = _error(old)
    assert "was saved by another format version ('ceeus_torchrl.world_model/0'" in message


def test_a_checkpoint_without_weights(good: Path, tmp_path: Path):
    payload = torch.load(good, weights_only=True)
    del payload["model"]
    torch.save(payload, tmp_path / "partial.pt")
    assert "without model" in _error(tmp_path / "partial.pt")


def test_another_architecture(good: Path):
    message = _error(good, _model(hidden=16))
    assert "another architecture" in message and "hidden: saved 8 vs model 16" in message


def test_weights_that_do_not_fit(good: Path, tmp_path: Path):
    payload = torch.load(good, weights_only=True)
    weights = payload["model"]
    name = next(k for k, v in weights.items() if v.dim() == 2)
    weights[name] = weights[name][:, :1].clone()  # another shape
    weights.pop(next(k for k in weights if k != name))  # a missing key
    weights["stray.weight"] = torch.zeros(2)  # an unexpected key
    torch.save(payload, tmp_path / "edited.pt")
    message = _error(tmp_path / "edited.pt", _model())
    assert "the saved weights do not fit the model" in message
    assert "missing: " in message and "unexpected: stray.weight" in message
    assert f"of another shape: {name} (saved" in message
    # Without a model given, the one built from the saved config fails the same way.
    assert "do not fit" in _error(tmp_path / "edited.pt")


def test_trainer_state_that_does_not_fit(tmp_path: Path):
    model = _model()
    trainer = EnsembleTrainer(model, compile=False)
    path = save_world_model(tmp_path / "with_trainer.pt", model, trainer)
    payload = torch.load(path, weights_only=True)
    del payload["trainer"]["generator"]
    torch.save(payload, path)
    other = _model()
    message = _error(path, other, EnsembleTrainer(other, compile=False))
    assert "its trainer state does not fit the given trainer" in message
    no_trainer = save_world_model(tmp_path / "no_trainer.pt", model)
    assert "holds no trainer state" in _error(no_trainer, other, EnsembleTrainer(other))


def test_unreadable_file(good: Path, monkeypatch: pytest.MonkeyPatch):
    def refuse(self: Path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "open", refuse)  # as chmod 0 would, also for root
    assert "cannot be read (permission denied)" in _error(good)


def test_read_checkpoint_serves_other_formats(tmp_path: Path):
    """The free-play resume state goes through the same checks."""
    state = tmp_path / "state.pt"
    torch.save({"format": RESUME_FORMAT, "iteration": 2}, state)
    what = "ceeus_torchrl free-play resume state"
    assert read_checkpoint(state, RESUME_FORMAT, what, keys=["iteration"])["iteration"] == 2
    with pytest.raises(CheckpointError, match="is truncated or corrupt .*without history"):
        read_checkpoint(state, RESUME_FORMAT, what, keys=["iteration", "history"])
    model_file = save_world_model(tmp_path / "model.pt", _model())
    with pytest.raises(CheckpointError, match=(
            r"model.pt is not a ceeus_torchrl free-play resume state \(it holds a "
            r"world-model checkpoint of format 'ceeus_torchrl.world_model/1'\)")):
        read_checkpoint(model_file, RESUME_FORMAT, what)
    state.write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="state.pt is truncated or corrupt"):
        read_checkpoint(state, RESUME_FORMAT, what)
