"""No-autograd inference path of :class:`~ceeus_torchrl.models.GNNEnsembleNet` (the ``net``
of every function here; typed ``nn.Module`` so that this module does not import ``gnn``).

The training forward pass (``gnn.py``) runs all members at once in batched
GEMMs, with autograd. Without autograd the net computes the same maths here,
one member after another, on weights folded and re-laid-out once
(:func:`inference_weights`); :class:`PreparedWeights` caches them for a block
of forward calls (``GNNEnsembleNet.prepared``). See docs/method.md, "GNN dense evaluation".
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn

from ceeus_torchrl.models.layers import (
    EnsembleMLP,
    MemberParams,
    add_bias_bmm,
    off_diagonal,
)

__all__ = ["PreparedWeights", "inference_core", "inference_weights"]


@torch.no_grad()
def inference_weights(
    net: nn.Module, matmul_dtype: torch.dtype | None = None
) -> dict[str, Any]:
    """Weights of the inference kernels of ``net`` (folded, contiguous).

    ``"members"``: entry ``i`` holds member ``i``'s plain 2-D tensors per
    message-passing round (``"rounds"``): ``w_in`` ``[f, 2w + w_n]`` (the
    source and target blocks of the first edge layer and the node block of
    the node MLP's first layer side by side: ``U | V | X`` in one GEMM),
    ``w_ctx`` ``[d_ctx, w + w_n]`` (their context blocks), ``b_k`` (the first
    edge layer's bias), ``w_m`` (the folded message block ``W_3 W_Nm``),
    ``b`` (the node layer's bias) and ``b_m`` (its bias plus the folded
    ``b_3 W_Nm``, used when there are messages), ``edge`` / ``node`` (the
    MLPs' :meth:`EnsembleMLP.member_params`). ``"global"``: the global MLP's
    first layer for all members at once (``[E, ...]``): ``w_c``, ``w_m``
    (folded with the last round's edge MLP), ``b``, ``b_m``.

    Args:
        net: the GNN ensemble.
        matmul_dtype: ``None``, or the dtype of the edge and node MLPs'
            hidden-to-hidden weights (their middle layers and the folded
            message block, about 80 % of the FLOPs). The input and output
            layers, the global MLP, biases and LayerNorms keep the model's dtype.

    Returns:
        The nested dict described above.

    Examples:
        >>> from ceeus_torchrl.models import GNNEnsembleNet
        >>> net = GNNEnsembleNet(agent_dim=4, object_dim=6, action_dim=2, hidden=8, ensemble_size=3)
        >>> weights = inference_weights(net)
        >>> len(weights["members"]), tuple(weights["members"][0]["rounds"][0]["w_in"].shape)
        (3, (6, 24))
    """
    cd = net.context_dim
    rounds: list[dict[str, torch.Tensor]] = []
    for edge, node in zip(net.edge_mlps, net.node_mlps, strict=True):
        w1 = edge.first.weight
        f = (w1.shape[1] - cd) // 2
        wn = node.first.weight
        w_msg = wn[:, f + cd :]
        rounds.append(
            {
                "w_in": torch.cat((w1[:, :f], w1[:, f : 2 * f], wn[:, :f]), dim=-1),
                "w_ctx": torch.cat((w1[:, 2 * f :], wn[:, f : f + cd]), dim=-1),
                "b_k": edge.first.bias,
                "w_m": _cast(torch.bmm(edge.last.weight, w_msg), matmul_dtype),
                "b": node.first.bias,
                "b_m": torch.baddbmm(
                    node.first.bias.unsqueeze(1), edge.last.bias.unsqueeze(1), w_msg
                ).squeeze(1),
            }
        )
    members = []
    for i in range(net.ensemble_size):
        member_rounds = []
        for stacked, edge, node in zip(rounds, net.edge_mlps, net.node_mlps, strict=True):
            entry: dict[str, Any] = {k: v[i] for k, v in stacked.items()}
            entry["edge"] = _member_params(edge, i, matmul_dtype)
            entry["node"] = _member_params(node, i, matmul_dtype)
            member_rounds.append(entry)
        members.append({"rounds": member_rounds})
    edge = net.edge_mlps[-1]
    first = net.global_mlp.first
    g_msg = first.weight[:, cd:]
    glob = {
        "w_c": first.weight[:, :cd].contiguous(),
        "w_m": torch.bmm(edge.last.weight, g_msg),
        "b": first.bias.unsqueeze(1),
        "b_m": torch.baddbmm(first.bias.unsqueeze(1), edge.last.bias.unsqueeze(1), g_msg),
    }
    return {"members": members, "global": glob}


def inference_core(
    net: nn.Module, c: torch.Tensor, h: torch.Tensor, weights: dict[str, Any]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The net's normalised core without autograd, one member after another (same maths).

    Each member runs its edges and nodes before the next one starts, on its
    own ``[M, ...]`` slice: its largest tensor, the ``[M, N, N - 1, w]`` edge
    state (0.8 MB for 128 CONSTRUCTION graphs), stays in the CPU's L2 cache
    from the pre-activation through the middle GEMM to the mean over
    neighbours, every LayerNorm applies its member's affine inside one fused
    kernel, and every Linear is a plain 2-D GEMM. The same code runs eager
    and under ``torch.compile``, where each stage between two GEMMs fuses
    into one loop (``benchmarks/bench_world_models.py`` times it against the
    original's edge-list formulation). The small global MLP runs batched
    over members.

    Args:
        net: the GNN ensemble.
        c: normalised context ``[g, a]``, ``[E, M, d_ctx]``.
        h: normalised node attributes ``[x, s]``, ``[E, M, N, f]``.
        weights: :func:`inference_weights` of ``net``.

    Returns:
        The normalised agent and object deltas, ``[E, M, d_agent]`` and
        ``[E, M, N, d_obj]``.

    Examples:
        >>> from ceeus_torchrl.models import GNNEnsembleNet
        >>> net = GNNEnsembleNet(agent_dim=4, object_dim=6, action_dim=2, hidden=8)
        >>> c, h = torch.randn(5, 7, 6), torch.randn(5, 7, 3, 6)
        >>> with torch.no_grad():
        ...     dg, dx = inference_core(net, c, h, inference_weights(net))
        >>> dg.shape, dx.shape
        (torch.Size([5, 7, 4]), torch.Size([5, 7, 3, 6]))
    """
    outs = [
        _member_core(net, member, p, c[member], h[member])
        for member, p in enumerate(weights["members"])
    ]
    x = torch.stack([x for x, _ in outs])
    # The global MLP is small: all members in one batched GEMM per layer.
    p = weights["global"]
    if outs[0][1] is None:
        pre = add_bias_bmm(p["b"], c, p["w_c"])
    else:
        hbar = torch.stack([hbar.mean(dim=1) for _, hbar in outs])
        pre = add_bias_bmm(p["b_m"], hbar, p["w_m"]) + torch.bmm(c, p["w_c"])
    mlp = net.global_mlp
    return mlp.last(mlp.hidden_from_preactivation(pre)), x


def _member_core(
    net: nn.Module,
    member: int,
    weights: dict[str, Any],
    c: torch.Tensor,
    h: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One member's edges and nodes: context ``[M, d_ctx]``, nodes ``[M, N, f]``.

    Returns the node deltas ``[M, N, d_obj]`` and the last round's mean
    hidden edge state per node ``[M, N, w]`` (``None`` for ``N = 1``).
    """
    m, n, _ = h.shape
    hbar = None
    for p, edge, node in zip(weights["rounds"], net.edge_mlps, net.node_mlps, strict=True):
        w = edge.first.out_features
        xin = EnsembleMLP.member_linear((p["w_in"], None), h)  # U | V | X
        ctx = torch.mm(c, p["w_ctx"])  # K | node context
        node_pre = xin[..., 2 * w :] + ctx[:, w:].unsqueeze(1)
        if n > 1:
            # pre_ij = U_i + K + V_j over the pairs j != i.
            v = xin[..., w : 2 * w]
            pre = off_diagonal(v.unsqueeze(1).expand(m, n, n, w))
            pre.add_((xin[..., :w] + (ctx[:, :w] + p["b_k"]).unsqueeze(1)).unsqueeze(2))
            hidden = edge.member_hidden_from_preactivation(member, pre, p["edge"])
            hbar = hidden.mean(dim=2)
            msg = EnsembleMLP.member_linear((p["w_m"], p["b_m"]), hbar)
            node_pre = node_pre + msg
        else:
            node_pre = node_pre + p["b"]
        hidden = node.member_hidden_from_preactivation(member, node_pre, p["node"])
        h = node.member_output(member, hidden, p["node"])
    return h, hbar


def _cast(t: torch.Tensor, dtype: torch.dtype | None) -> torch.Tensor:
    return t if dtype is None else t.to(dtype)


def _member_params(
    mlp: EnsembleMLP, member: int, matmul_dtype: torch.dtype | None
) -> MemberParams:
    """:meth:`EnsembleMLP.member_params`, middle layers cast to ``matmul_dtype``."""
    linears, norms = mlp.member_params(member)
    if matmul_dtype is not None:
        linears = [
            (_cast(w, matmul_dtype), b) if 0 < i < len(linears) - 1 else (w, b)
            for i, (w, b) in enumerate(linears)
        ]
    return linears, norms


class PreparedWeights:
    """The inference weights of one net, kept for the blocks of ``GNNEnsembleNet.prepared``.

    Outside a block nothing is kept (:meth:`current` folds the weights at
    every call). Inside, the weights folded on entry are reused until an
    in-place parameter update (an optimiser step, ``load_state_dict``) bumps
    a parameter's version counter, which triggers a recomputation.

    Attributes:
        weights: the cached :func:`inference_weights`, or ``None`` outside a block.
        versions: the parameter versions they were computed from.
        depth: how many blocks are open (blocks nest).
        dtype: the ``matmul_dtype`` of the outermost block.

    Examples:
        >>> from ceeus_torchrl.models import GNNEnsembleNet
        >>> net = GNNEnsembleNet(agent_dim=4, object_dim=6, action_dim=2, hidden=8)
        >>> cache = PreparedWeights()
        >>> with cache.block(net):
        ...     cache.current(net) is cache.weights
        True
        >>> cache.weights is None
        True
    """

    def __init__(self) -> None:
        self.weights: dict[str, Any] | None = None
        self.versions: tuple[int, ...] | None = None
        self.depth = 0
        self.dtype: torch.dtype | None = None

    @staticmethod
    def _versions(net: nn.Module) -> tuple[int, ...]:
        return tuple(p._version for p in net.parameters())

    @contextmanager
    def block(
        self, net: nn.Module, matmul_dtype: torch.dtype | None = None
    ) -> Iterator[None]:
        """Keep ``net``'s inference weights for the duration of the block.

        Args:
            net: the net whose weights to fold.
            matmul_dtype: see :func:`inference_weights`. An inner block
                takes the outer block's; naming a different one raises.
        """
        if matmul_dtype is not None and not matmul_dtype.is_floating_point:
            raise ValueError(f"matmul_dtype must be a floating dtype, got {matmul_dtype}")
        if self.depth == 0:
            # Computed on entry, so that compiled code (which cannot check the
            # versions) finds them too.
            self.dtype = matmul_dtype
            self.weights = inference_weights(net, matmul_dtype)
            self.versions = self._versions(net)
        elif matmul_dtype is not None and matmul_dtype != self.dtype:
            raise ValueError(
                f"prepared(matmul_dtype={matmul_dtype}) nested inside a block prepared "
                f"with matmul_dtype={self.dtype}"
            )
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if self.depth == 0:
                self.weights = None
                self.versions = None
                self.dtype = None

    def current(self, net: nn.Module) -> dict[str, Any]:
        """The inference weights of ``net`` as they are now (cached inside a block).

        Args:
            net: the net the cache belongs to.

        Returns:
            The :func:`inference_weights`.
        """
        if self.depth == 0:
            return inference_weights(net)
        versions = self._versions(net)
        if self.weights is None or versions != self.versions:
            self.weights = inference_weights(net, self.dtype)
            self.versions = versions
        return self.weights
