"""Batched-ensemble world models (GNN and MLP), normalisers, training and checkpoints.

Training from any TorchRL pipeline: :class:`EnsembleDeltaLoss` (a
``LossModule``) on member-first batches ``[E, B]`` made by
:class:`EnsembleBatchTransform` / :func:`ensemble_batch`, after
:meth:`EnsembleWorldModel.update_normalizers`; :class:`EnsembleTrainer` runs
the paper's epoch scheme on top of them.
"""

from __future__ import annotations

from ceeus_torchrl.models._base import EnsembleWorldModel
from ceeus_torchrl.models.checkpoint import (
    CheckpointError,
    atomic_torch_save,
    build_world_model,
    checkpoint_path,
    load_world_model,
    pretrained_names,
    read_checkpoint,
    save_world_model,
)
from ceeus_torchrl.models.gnn import GNNEnsemble, GNNEnsembleNet
from ceeus_torchrl.models.layers import (
    EnsembleLayerNorm,
    EnsembleLinear,
    EnsembleMLP,
    ensemble_init_,
    off_diagonal,
)
from ceeus_torchrl.models.loss import (
    EnsembleBatchTransform,
    EnsembleDeltaLoss,
    ensemble_batch,
    member_losses,
)
from ceeus_torchrl.models.mlp import MLPEnsemble, MLPEnsembleNet
from ceeus_torchrl.models.normalizer import RunningNormalizer
from ceeus_torchrl.models.presets import ENV_DIMS, TrainingPreset, training_preset
from ceeus_torchrl.models.training import EnsembleTrainer, TrainResult
from ceeus_torchrl.models.transitions import Transitions, read_transitions

__all__: list[str] = [
    "CheckpointError",
    "ENV_DIMS",
    "EnsembleBatchTransform",
    "EnsembleDeltaLoss",
    "EnsembleLayerNorm",
    "EnsembleLinear",
    "EnsembleMLP",
    "EnsembleTrainer",
    "EnsembleWorldModel",
    "GNNEnsemble",
    "GNNEnsembleNet",
    "MLPEnsemble",
    "MLPEnsembleNet",
    "RunningNormalizer",
    "TrainResult",
    "TrainingPreset",
    "Transitions",
    "atomic_torch_save",
    "build_world_model",
    "checkpoint_path",
    "ensemble_batch",
    "ensemble_init_",
    "load_world_model",
    "member_losses",
    "off_diagonal",
    "pretrained_names",
    "read_checkpoint",
    "read_transitions",
    "save_world_model",
    "training_preset",
]
