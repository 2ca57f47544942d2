"""The paper's environment sizes and per-model settings, in one place.

Model widths and training settings are those of the CEE-US paper (Tables S2
and S7), per environment and per model kind (``"gnn"`` or ``"mlp"``).
:meth:`GNNEnsemble.preset <ceeus_torchrl.models.GNNEnsemble.preset>`,
:meth:`MLPEnsemble.preset <ceeus_torchrl.models.MLPEnsemble.preset>` and
:meth:`EnsembleTrainer.preset <ceeus_torchrl.models.EnsembleTrainer.preset>`
read them from here, and so can a recipe (see :func:`training_preset`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from ceeus_torchrl.tasks import desk

__all__ = ["ENV_DIMS", "MODEL_KINDS", "NORMALIZER_MODES", "TrainingPreset", "training_preset"]

ENV_DIMS: dict[str, dict[str, int]] = {
    "playground": {"agent_dim": 4, "object_dim": 6, "static_dim": 3, "action_dim": 2},
    "construction": {
        "agent_dim": 10,
        "object_dim": 12,
        "static_dim": 0,
        "action_dim": 4,
    },
    "robodesk": {
        "agent_dim": desk.AGENT_DIM,
        "object_dim": desk.ENTITY_DIM,
        "static_dim": desk.STATIC_DIM,
        "action_dim": desk.ACTION_DIM,
    },
}
"""State/action sizes of the environments (the "Conventions" keys table of docs/library.md)."""

MODEL_KINDS = ("gnn", "mlp")
"""The model kinds with presets: the GNN ensemble and the unstructured MLP baseline."""

NORMALIZER_MODES = ("running", "full_buffer")
"""How :class:`~ceeus_torchrl.models.EnsembleTrainer` refreshes the normalisers."""


@dataclass(frozen=True)
class TrainingPreset:
    """The paper's width and training settings of one model kind on one environment.

    Attributes:
        hidden: hidden width of the model.
        lr: Adam learning rate.
        weight_decay: coupled L2 weight decay.
        batch_size: transitions per member per gradient step.
        epochs: epochs per training call.
        normalizer_mode: ``"running"`` or ``"full_buffer"`` (see
            :class:`~ceeus_torchrl.models.EnsembleTrainer`).
        adam_eps: Adam epsilon.
        num_layers: hidden layers, where the env's model differs from the
            model kind's default (ROBODESK's MLP: 4); ``None`` otherwise.

    Examples:
        >>> preset = training_preset("construction", "gnn")
        >>> preset.hidden, preset.normalizer_mode
        (128, 'full_buffer')
        >>> sorted(preset.trainer_kwargs())
        ['adam_eps', 'batch_size', 'epochs', 'lr', 'normalizer_mode', 'weight_decay']
    """

    hidden: int
    lr: float
    weight_decay: float
    batch_size: int
    epochs: int
    normalizer_mode: str
    adam_eps: float = 1e-4
    num_layers: int | None = None

    def __post_init__(self) -> None:
        if self.normalizer_mode not in NORMALIZER_MODES:
            raise ValueError(
                f"normalizer_mode must be one of {NORMALIZER_MODES}, "
                f"got {self.normalizer_mode!r}"
            )

    def trainer_kwargs(self) -> dict[str, Any]:
        """The :class:`~ceeus_torchrl.models.EnsembleTrainer` keyword arguments.

        Returns:
            Every field but ``hidden`` and ``num_layers`` (which size the model,
            not the trainer).

        Examples:
            >>> training_preset("playground", "mlp").trainer_kwargs()["batch_size"]
            128
        """
        kwargs = dataclasses.asdict(self)
        del kwargs["hidden"], kwargs["num_layers"]
        return kwargs

    def model_kwargs(self) -> dict[str, int]:
        """The model's size: ``hidden``, and ``num_layers`` where the preset sets it."""
        return {"hidden": self.hidden,
                **({} if self.num_layers is None else {"num_layers": self.num_layers})}


_PRESETS = MappingProxyType(
    {
        ("gnn", "playground"): TrainingPreset(
            hidden=64, lr=1e-4, weight_decay=5e-5, batch_size=125, epochs=25,
            normalizer_mode="running",
        ),
        ("gnn", "construction"): TrainingPreset(
            hidden=128, lr=1e-5, weight_decay=1e-3, batch_size=125, epochs=25,
            normalizer_mode="full_buffer",
        ),
        ("mlp", "playground"): TrainingPreset(
            hidden=128, lr=1e-4, weight_decay=5e-5, batch_size=128, epochs=50,
            normalizer_mode="running",
        ),
        ("mlp", "construction"): TrainingPreset(
            hidden=256, lr=1e-4, weight_decay=5e-5, batch_size=256, epochs=50,
            normalizer_mode="full_buffer",
        ),
    }
)
# ROBODESK: the original's robodesk/common/gnn_ensemble.yaml (width 256, batch 250,
# 20 epochs, running normaliser; CONSTRUCTION's lr and decay) and mlp_ensemble.yaml
# (4 x 1024 SiLU on the flat observation, CONSTRUCTION's MLP training, running
# normaliser; docs/deviations.md D48).
_PRESETS = MappingProxyType({
    **_PRESETS,
    ("gnn", "robodesk"): dataclasses.replace(_PRESETS["gnn", "construction"], hidden=256,
                                             batch_size=250, epochs=20,
                                             normalizer_mode="running"),
    ("mlp", "robodesk"): dataclasses.replace(_PRESETS["mlp", "construction"], hidden=1024,
                                             num_layers=4, normalizer_mode="running"),
})


def training_preset(env: str, model: str = "gnn") -> TrainingPreset:
    """The paper's settings of model kind ``model`` on ``env``.

    Args:
        env: ``"playground"``, ``"construction"`` or ``"robodesk"``.
        model: ``"gnn"`` (CEE-US) or ``"mlp"`` (the unstructured baseline).

    Returns:
        The frozen :class:`TrainingPreset`; ``dataclasses.asdict`` gives a dict.

    Examples:
        >>> training_preset("playground").lr
        0.0001
        >>> training_preset("construction", "mlp").hidden
        256
    """
    if env not in ENV_DIMS:
        raise ValueError(f"env must be one of {sorted(ENV_DIMS)}, got {env!r}")
    if model not in MODEL_KINDS:
        raise ValueError(f"model must be one of {MODEL_KINDS}, got {model!r}")
    return _PRESETS[model, env]
