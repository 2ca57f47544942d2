"""The CEE-US GNN ensemble world model, computed densely with an exact factorisation.

The training forward pass lives here (all members batched, autograd); the
no-autograd inference kernels it switches to are in
:mod:`ceeus_torchrl.models.gnn_inference`. See docs/method.md, "GNN dense evaluation".
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import ClassVar

import torch
from torch import nn

from ceeus_torchrl.models._base import EnsembleDynamicsNet, EnsembleWorldModel
from ceeus_torchrl.models.gnn_inference import PreparedWeights, inference_core
from ceeus_torchrl.models.layers import (
    DEFAULT_INIT,
    EnsembleMLP,
    add_bias_bmm,
    off_diagonal,
)

__all__ = ["GNNEnsemble", "GNNEnsembleNet"]


class GNNEnsembleNet(EnsembleDynamicsNet):
    """Tensor-level GNN ensemble (the ``.module`` of :class:`GNNEnsemble`).

    Objects are the nodes of a fully connected graph without self-loops; the
    agent state ``g`` is the global attribute and the action ``a`` extra
    context ``c = [g, a]`` fed to every edge, node and global MLP
    (docs/method.md, "GNN world model"). Edge ``e_ij = f_E([x_i, x_j, c])``; node ``i``
    receives ``m_i = mean_{j != i} e_ij``; ``dx_i = f_N([x_i, c, m_i])``;
    ``dg = f_G([c, mean_{i != j} e_ij])``. The outputs are normalised deltas.

    Computed densely with an exact factorisation: the first edge layer is
    linear in ``[x_i, x_j, c]``, so it runs per node and per graph
    (``U_i + V_j + K``) instead of per edge; the last edge layer is linear
    too, so the hidden edge state is averaged first and that layer is folded
    into the first layers of the node and global MLPs. For ``N = 1`` the
    messages are defined as 0. With ``message_passing_rounds > 1`` every round
    has its own edge and node MLPs; the node MLPs of all but the last round
    output ``hidden``-wide node embeddings that replace the node attributes,
    and the global MLP reads the last round's messages. Without autograd the
    forward pass runs the per-member kernels of
    :mod:`~ceeus_torchrl.models.gnn_inference` (same maths).

    See :class:`GNNEnsemble` for the arguments.

    Examples:
        >>> import torch
        >>> net = GNNEnsembleNet(agent_dim=4, object_dim=6, action_dim=2, hidden=16)
        >>> g, x = net(torch.zeros(3, 5, 4), torch.zeros(3, 5, 2, 6), torch.zeros(3, 2))
        >>> g.shape, x.shape
        (torch.Size([3, 5, 4]), torch.Size([3, 5, 2, 6]))
    """

    kind: ClassVar[str] = "gnn"

    def __init__(
        self,
        agent_dim: int,
        object_dim: int,
        action_dim: int,
        static_dim: int = 0,
        hidden: int = 128,
        num_layers: int = 2,
        ensemble_size: int = 5,
        message_passing_rounds: int = 1,
        *,
        init: str = DEFAULT_INIT,
        layer_norm_eps: float = 1e-5,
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
        if message_passing_rounds < 1:
            raise ValueError(
                f"message_passing_rounds must be >= 1, got {message_passing_rounds}"
            )
        self.config = {
            "class": "GNNEnsemble",
            "agent_dim": int(agent_dim),
            "object_dim": int(object_dim),
            "action_dim": int(action_dim),
            "static_dim": int(static_dim),
            "hidden": int(hidden),
            "num_layers": int(num_layers),
            "ensemble_size": int(ensemble_size),
            "message_passing_rounds": int(message_passing_rounds),
            "init": init,
            "layer_norm_eps": float(layer_norm_eps),
            "normalizer_count_init": int(normalizer_count_init),
            "normalizer_ddof": int(normalizer_ddof),
        }
        self.hidden = int(hidden)
        self.context_dim = agent_dim + action_dim
        kw = {
            "num_layers": num_layers,
            "ensemble_size": ensemble_size,
            "activation": "relu",
            "layer_norm": True,
            "init": init,
            "layer_norm_eps": layer_norm_eps,
        }
        self.edge_mlps = nn.ModuleList()
        self.node_mlps = nn.ModuleList()
        f = object_dim + static_dim
        for r in range(message_passing_rounds):
            self.edge_mlps.append(
                EnsembleMLP(2 * f + self.context_dim, hidden, hidden, **kw)
            )
            out = object_dim if r == message_passing_rounds - 1 else hidden
            self.node_mlps.append(
                EnsembleMLP(f + self.context_dim + hidden, hidden, out, **kw)
            )
            f = hidden
        self.global_mlp = EnsembleMLP(
            self.context_dim + hidden, hidden, agent_dim, **kw
        )
        self._prepared = PreparedWeights()

    @contextmanager
    def prepared(
        self, matmul_dtype: torch.dtype | None = None
    ) -> Iterator[GNNEnsembleNet]:
        """Compute the folded inference weights once for a block of forward calls.

        Inside the block, every forward pass without autograd (``torch.no_grad``
        or ``inference_mode``) reuses the folded and re-laid-out weights
        (:func:`~ceeus_torchrl.models.gnn_inference.inference_weights`)
        instead of recomputing them per model step; the results are the same.
        The planner and :meth:`ObjectCentricModelEnv.imagine` enter it once
        per planning call. The cache is keyed on the parameters' version
        counters, so an in-place update (an optimiser step,
        ``load_state_dict``) inside the block triggers a recomputation;
        forward passes with autograd never use it. Nesting is allowed (inner
        blocks reuse the outer weights).

        Args:
            matmul_dtype: ``None`` (the model's own precision) or a lower
                precision for the hidden-to-hidden GEMMs, e.g.
                ``torch.bfloat16`` (AMX on recent Intel CPUs, tensor cores on
                GPUs). Not the paper's: results change at bfloat16 rounding
                (about 0.4 % relative per GEMM). Pays off under
                ``torch.compile``, where the casts fuse into the neighbouring
                kernels; eager it adds cast passes.

        Examples:
            >>> import torch
            >>> net = GNNEnsemble(agent_dim=4, object_dim=6, action_dim=2, hidden=16).module
            >>> with torch.no_grad(), net.prepared():
            ...     g, x = net(torch.zeros(3, 5, 4), torch.zeros(3, 5, 2, 6), torch.zeros(3, 2))
            >>> x.shape
            torch.Size([3, 5, 2, 6])
        """
        with self._prepared.block(self, matmul_dtype):
            yield self

    # ------------------------------------------- training path (batched, autograd)
    def _mean_hidden_messages(
        self, edge: EnsembleMLP, h: torch.Tensor, c: torch.Tensor
    ) -> torch.Tensor:
        """Mean over ``j != i`` of the last hidden edge state, ``[E, M, N, w]``."""
        e, m, n, f = h.shape
        w = edge.first.out_features
        weight = edge.first.weight
        flat = h.reshape(e, m * n, f)
        u = torch.bmm(flat, weight[:, :f]).view(e, m, n, 1, w)
        v = torch.bmm(flat, weight[:, f : 2 * f]).view(e, m, 1, n, w)
        k = add_bias_bmm(edge.first.bias.unsqueeze(1), c, weight[:, 2 * f :])
        pre = (u + k.view(e, m, 1, 1, w)) + v
        hidden = edge.hidden_from_preactivation(off_diagonal(pre))
        return hidden.mean(dim=-2)

    def _node_update(
        self,
        node: EnsembleMLP,
        edge: EnsembleMLP,
        h: torch.Tensor,
        c: torch.Tensor,
        hbar: torch.Tensor | None,
    ) -> torch.Tensor:
        e, m, n, f = h.shape
        cd = self.context_dim
        first = node.first
        w = first.out_features
        weight = first.weight
        ctx = add_bias_bmm(first.bias.unsqueeze(1), c, weight[:, f : f + cd])
        pre = torch.bmm(h.reshape(e, m * n, f), weight[:, :f]).view(e, m, n, w)
        pre = pre + ctx.view(e, m, 1, w)
        if hbar is not None:
            w_msg = weight[:, f + cd :]
            folded_w = torch.bmm(edge.last.weight, w_msg)
            folded_b = torch.bmm(edge.last.bias.unsqueeze(1), w_msg)
            msg = add_bias_bmm(folded_b, hbar.reshape(e, m * n, -1), folded_w)
            pre = pre + msg.view(e, m, n, w)
        return node.last(node.hidden_from_preactivation(pre))

    def _global_update(
        self, edge: EnsembleMLP, c: torch.Tensor, hbar: torch.Tensor | None
    ) -> torch.Tensor:
        first = self.global_mlp.first
        cd = self.context_dim
        pre = add_bias_bmm(first.bias.unsqueeze(1), c, first.weight[:, :cd])
        if hbar is not None:
            w_msg = first.weight[:, cd:]
            folded_w = torch.bmm(edge.last.weight, w_msg)
            folded_b = torch.bmm(edge.last.bias.unsqueeze(1), w_msg)
            pre = pre + add_bias_bmm(folded_b, hbar.mean(dim=-2), folded_w)
        return self.global_mlp.last(self.global_mlp.hidden_from_preactivation(pre))

    def _core(
        self,
        g: torch.Tensor,
        x: torch.Tensor,
        s: torch.Tensor | None,
        a: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        c = torch.cat([g, a], dim=-1)
        h = x if s is None else torch.cat([x, s], dim=-1)
        if not torch.is_grad_enabled():
            if not torch.compiler.is_compiling():
                return inference_core(self, c, h, self._prepared.current(self))
            if self._prepared.weights is not None:
                # Compiled code cannot check the version counters: it reads the
                # weights :meth:`prepared` computed on entry.
                return inference_core(self, c, h, self._prepared.weights)
        n = h.shape[-2]
        hbar = None
        edge = self.edge_mlps[0]
        for edge, node in zip(self.edge_mlps, self.node_mlps, strict=True):
            hbar = self._mean_hidden_messages(edge, h, c) if n > 1 else None
            h = self._node_update(node, edge, h, c, hbar)
        return self._global_update(edge, c, hbar), h


class GNNEnsemble(EnsembleWorldModel):
    """Ensemble of object-centric GNN world models as a TensorDict module.

    Reads ``("agent", "observation")`` ``[*B, E, d_agent]``,
    ``("objects", "observation")`` ``[*B, E, N, d_obj]``,
    ``("objects", "static")`` (only when ``static_dim > 0``) and ``"action"``
    (``[*B, A]`` shared, or ``[*B, E, A]`` per member), and writes the
    predicted NEXT agent and object states over the same keys. Works for any
    number of objects ``N``. The inner :attr:`module` (a
    :class:`GNNEnsembleNet`, built from the same arguments) takes and returns
    the tensors positionally. :meth:`preset` builds the paper's model.

    Args:
        agent_dim: agent state size (the graph's global attribute).
        object_dim: dynamic object state size (predicted).
        action_dim: action size.
        static_dim: static object feature size (input only; 0 for none).
        hidden: width of every hidden layer and of the messages
            (paper: 64 PLAYGROUND, 128 CONSTRUCTION).
        num_layers: hidden layers per MLP (``Linear -> LayerNorm -> ReLU``).
        ensemble_size: number of members ``E``.
        message_passing_rounds: rounds of message passing (paper: 1).
        init: ``"original_untruncated"`` (the original, default) or ``"truncated_normal"`` (paper).
        layer_norm_eps: LayerNorm epsilon.
        normalizer_count_init: phantom zero samples of the normalisers
            (``1`` reproduces the original PLAYGROUND statistics).
        normalizer_ddof: std ddof of the normalisers (``1``: the original
            CONSTRUCTION statistics).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = GNNEnsemble(agent_dim=4, object_dim=6, action_dim=2, static_dim=3, hidden=16)
        >>> td = TensorDict(
        ...     {
        ...         ("agent", "observation"): torch.randn(8, 5, 4),
        ...         ("objects", "observation"): torch.randn(8, 5, 3, 6),
        ...         ("objects", "static"): torch.rand(8, 5, 3, 3),
        ...         "action": torch.rand(8, 2) * 2 - 1,
        ...     },
        ...     batch_size=[8],
        ... )
        >>> model(td)["objects", "observation"].shape
        torch.Size([8, 5, 3, 6])
        >>> GNNEnsemble.preset("construction").config["hidden"]
        128
    """

    net_class = GNNEnsembleNet
    module: GNNEnsembleNet
