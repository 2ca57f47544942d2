"""A long run's life: its state on disk and exact resume, safe stops, progress and ETA.

:mod:`~ceeus_torchrl.runs.state` writes and reads a free-play run's
checkpoints and resume bundle; :mod:`~ceeus_torchrl.runs.stopping` turns
Ctrl-C into a stop at the next safe point; :mod:`~ceeus_torchrl.runs.progress`
shows the bar, the ETA and one line per iteration; :class:`FreePlay` is a free-play
run as one object (collect a round, train, log, checkpoint, resume).
"""

from __future__ import annotations

from ceeus_torchrl.runs.cli import (
    did_you_mean,
    latest_run,
    launch,
    log_file,
    one_line_config_errors,
    one_line_errors,
    quiet_library_loggers,
    remove_if_empty,
    resolve_device,
    seed_everything,
)
from ceeus_torchrl.runs.free_play import FreePlay, Training
from ceeus_torchrl.runs.methods import method_name
from ceeus_torchrl.runs.metrics import rnd_metrics, train_metrics
from ceeus_torchrl.runs.progress import (
    EtaModel,
    RunProgress,
    format_seconds,
    iteration_line,
)
from ceeus_torchrl.runs.state import (
    RESUME_DIR,
    RESUME_FORMAT,
    Resumed,
    find_resume_state,
    flat_config,
    free_play_data,
    hparams,
    load_resume_state,
    logger_state,
    make_logger,
    read_resume_state,
    restore_rng_state,
    rng_snapshot,
    save_checkpoint,
    saved_logger_kind,
    torch_threads,
    truncate_csv_logs,
)
from ceeus_torchrl.runs.stopping import StopRequested, StopSignals

__all__ = [
    "RESUME_DIR",
    "RESUME_FORMAT",
    "EtaModel",
    "FreePlay",
    "Resumed",
    "RunProgress",
    "StopRequested",
    "StopSignals",
    "Training",
    "did_you_mean",
    "find_resume_state",
    "flat_config",
    "format_seconds",
    "free_play_data",
    "hparams",
    "iteration_line",
    "latest_run",
    "launch",
    "load_resume_state",
    "log_file",
    "logger_state",
    "make_logger",
    "method_name",
    "one_line_config_errors",
    "one_line_errors",
    "quiet_library_loggers",
    "read_resume_state",
    "remove_if_empty",
    "resolve_device",
    "restore_rng_state",
    "rnd_metrics",
    "rng_snapshot",
    "save_checkpoint",
    "saved_logger_kind",
    "seed_everything",
    "torch_threads",
    "train_metrics",
    "truncate_csv_logs",
]
