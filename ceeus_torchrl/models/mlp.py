"""Unstructured MLP ensemble baseline on the flattened state (the paper's MLP + iCEM)."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, ClassVar

import torch

from ceeus_torchrl.models._base import EnsembleDynamicsNet, EnsembleWorldModel
from ceeus_torchrl.models.layers import DEFAULT_INIT, EnsembleMLP

__all__ = ["MLPEnsemble", "MLPEnsembleNet"]


class MLPEnsembleNet(EnsembleDynamicsNet):
    """Tensor-level MLP ensemble (the ``.module`` of :class:`MLPEnsemble`).

    The input is the concatenation of the normalised agent state, all objects'
    dynamic and static states (flattened in object order) and the action; the
    output is the normalised deltas of the agent and all objects. The object
    count is fixed at construction. See :class:`MLPEnsemble` for the arguments.

    Examples:
        >>> import torch
        >>> net = MLPEnsembleNet(agent_dim=4, object_dim=6, action_dim=2, num_objects=3, hidden=16)
        >>> g, x = net(torch.randn(8, 5, 4), torch.randn(8, 5, 3, 6), torch.randn(8, 2))
        >>> g.shape, x.shape
        (torch.Size([8, 5, 4]), torch.Size([8, 5, 3, 6]))
    """

    kind: ClassVar[str] = "mlp"

    def __init__(
        self,
        agent_dim: int,
        object_dim: int,
        action_dim: int,
        num_objects: int,
        static_dim: int = 0,
        hidden: int = 256,
        num_layers: int = 3,
        ensemble_size: int = 5,
        *,
        activation: str = "silu",
        layer_norm: bool = False,
        init: str = DEFAULT_INIT,
        normalizer_count_init: int = 0,
        normalizer_ddof: int = 0,
    ) -> None:
        super().__init__(
            agent_dim,
            object_dim,
            action_dim,
            static_dim,
            ensemble_size,
            normalizer_count_init=normalizer_count_init,
            normalizer_ddof=normalizer_ddof,
        )
        if num_objects < 1:
            raise ValueError(f"num_objects must be >= 1, got {num_objects}")
        self.num_objects = int(num_objects)
        self.config = {
            "class": "MLPEnsemble",
            "agent_dim": int(agent_dim),
            "object_dim": int(object_dim),
            "action_dim": int(action_dim),
            "num_objects": int(num_objects),
            "static_dim": int(static_dim),
            "hidden": int(hidden),
            "num_layers": int(num_layers),
            "ensemble_size": int(ensemble_size),
            "activation": activation,
            "layer_norm": bool(layer_norm),
            "init": init,
            "normalizer_count_init": int(normalizer_count_init),
            "normalizer_ddof": int(normalizer_ddof),
        }
        n = self.num_objects
        in_features = agent_dim + n * (object_dim + static_dim) + action_dim
        self.mlp = EnsembleMLP(
            in_features,
            hidden,
            agent_dim + n * object_dim,
            num_layers=num_layers,
            ensemble_size=ensemble_size,
            activation=activation,
            layer_norm=layer_norm,
            init=init,
        )

    def _check_num_objects(self, num_objects: int) -> None:
        if num_objects != self.num_objects:
            raise ValueError(
                f"MLPEnsemble was built for {self.num_objects} objects and cannot take "
                f"{num_objects}; the unstructured baseline has a fixed object count "
                "(use GNNEnsemble for other counts)"
            )

    def _core(
        self,
        g: torch.Tensor,
        x: torch.Tensor,
        s: torch.Tensor | None,
        a: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        e, m, n, do = x.shape
        parts = [g, x.reshape(e, m, n * do)]
        if s is not None:
            parts.append(s.reshape(e, m, -1))
        parts.append(a)
        out = self.mlp(torch.cat(parts, dim=-1))
        return out[..., : self.agent_dim], out[..., self.agent_dim :].reshape(
            e, m, n, do
        )


class MLPEnsemble(EnsembleWorldModel):
    """Unstructured ensemble baseline with the same keys as :class:`GNNEnsemble`.

    Paper Table S7: 3 hidden layers of 256 (PLAYGROUND 128), SiLU, no
    LayerNorm, with the same normalisation, delta targets and initialisation
    as the GNN. Only works for the object count it was built for
    (:meth:`preset`: 4 unless overridden). The inner :attr:`module` is an
    :class:`MLPEnsembleNet` built from the same arguments.

    Args:
        agent_dim: agent state size.
        object_dim: dynamic object state size.
        action_dim: action size.
        num_objects: the fixed object count.
        static_dim: static object feature size (0 for none).
        hidden: hidden width.
        num_layers: number of hidden layers.
        ensemble_size: number of members ``E``.
        activation: hidden activation (``"silu"``, ``"relu"`` or ``"tanh"``).
        layer_norm: LayerNorm in the hidden layers (paper: no).
        init: ``"original_untruncated"`` (the original, default) or ``"truncated_normal"`` (paper).
        normalizer_count_init: phantom zero samples of the normalisers.
        normalizer_ddof: std ddof of the normalisers.

    Examples:
        >>> import torch
        >>> model = MLPEnsemble(agent_dim=4, object_dim=6, action_dim=2, num_objects=3, hidden=16)
        >>> agent, objects = model.module(torch.randn(8, 5, 4), torch.randn(8, 5, 3, 6), torch.randn(8, 2))
        >>> objects.shape
        torch.Size([8, 5, 3, 6])
        >>> model = MLPEnsemble.preset("playground")
        >>> model.num_objects, model.config["hidden"]
        (4, 128)
    """

    net_class = MLPEnsembleNet
    preset_defaults: ClassVar[Mapping[str, Any]] = MappingProxyType({"num_objects": 4})
    module: MLPEnsembleNet

    @property
    def num_objects(self) -> int:
        """The fixed object count."""
        return self.module.num_objects
