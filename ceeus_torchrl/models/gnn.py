"""The CEE-US GNN ensemble world model, dense and factored (performance.md §4)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_OBS
from ceeus_torchrl.models._base import EnsembleDynamicsNet, transition_in_keys
from ceeus_torchrl.models.layers import EnsembleMLP, MemberParams, add_bias_bmm

__all__ = ["ENV_DIMS", "GNNEnsemble", "GNNEnsembleNet", "off_diagonal"]

ENV_DIMS: dict[str, dict[str, int]] = {
    "playground": {"agent_dim": 4, "object_dim": 6, "static_dim": 3, "action_dim": 2},
    "construction": {
        "agent_dim": 10,
        "object_dim": 12,
        "static_dim": 0,
        "action_dim": 4,
    },
}
"""State/action sizes of the two environments (CONTRACT keys table)."""

_GNN_HIDDEN = {"playground": 64, "construction": 128}


def off_diagonal(t: torch.Tensor) -> torch.Tensor:
    """Entries ``(i, j), j != i`` of a ``[..., N, N, F]`` square as ``[..., N, N - 1, F]``.

    Row ``i`` holds the pairs whose first index is ``i``, in increasing ``j``:
    entry ``k`` is ``j = k + (k >= i)``, a choice between two shifted slices
    of the row. There is no index gather or index arithmetic, so a compiled
    kernel vectorises it, and a broadcast (expanded) square is read without
    being materialised.
    """
    *_, n, n2, _ = t.shape
    if n != n2:
        raise ValueError(f"expected a [..., N, N, F] square, got {tuple(t.shape)}")
    k = torch.arange(n - 1, device=t.device)
    upper = (k.unsqueeze(0) >= torch.arange(n, device=t.device).unsqueeze(1)).unsqueeze(-1)
    return torch.where(upper, t[..., 1:, :], t[..., :-1, :])


class GNNEnsembleNet(EnsembleDynamicsNet):
    """Tensor-level GNN ensemble (the ``.module`` of :class:`GNNEnsemble`).

    Objects are the nodes of a fully connected graph without self-loops; the
    agent state ``g`` is the global attribute and the action ``a`` extra
    context ``c = [g, a]`` fed to every edge, node and global MLP
    (method.md §2). Edge ``e_ij = f_E([x_i, x_j, c])``; node ``i`` receives
    ``m_i = mean_{j != i} e_ij``; ``dx_i = f_N([x_i, c, m_i])``;
    ``dg = f_G([c, mean_{i != j} e_ij])``. The outputs are normalised deltas.

    Computed densely with the exact factorisation of performance.md §4: the
    first edge layer runs per node (``U_i + V_j + K``), the hidden edge state
    is averaged before the (linear) last edge layer, and that layer is folded
    into the first layers of the node and global MLPs. For ``N = 1`` the
    messages are defined as 0. With ``message_passing_rounds > 1`` every round
    has its own edge and node MLPs; the node MLPs of all but the last round
    output ``hidden``-wide node embeddings that replace the node attributes,
    and the global MLP reads the last round's messages.

    See :class:`GNNEnsemble` for the arguments.
    """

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
        init: str = "truncated_normal",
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
        # Inference weights cached by :meth:`prepared` (with the parameter
        # versions they were computed from), else None.
        self._prepared_weights: dict[str, Any] | None = None
        self._prepared_versions: tuple[int, ...] | None = None
        self._prepared_depth = 0
        self._prepared_dtype: torch.dtype | None = None

    # ------------------------------------------------------- inference weights
    def _param_versions(self) -> tuple[int, ...]:
        return tuple(p._version for p in self.parameters())

    @torch.no_grad()
    def _inference_weights(self, matmul_dtype: torch.dtype | None = None) -> dict[str, Any]:
        """Weights of the inference kernels (folded, contiguous).

        ``"members"``: entry ``i`` holds member ``i``'s plain 2-D tensors per
        message-passing round (``"rounds"``): ``w_in`` ``[f, 2w + w_n]`` (the
        source and target blocks of the first edge layer and the node block
        of the node MLP's first layer side by side: ``U | V | X`` in one
        GEMM), ``w_ctx`` ``[d_ctx, w + w_n]`` (their context blocks),
        ``b_k`` (the first edge layer's bias), ``w_m`` (the folded message
        block ``W_3 W_Nm``), ``b`` (the node layer's bias) and ``b_m`` (its
        bias plus the folded ``b_3 W_Nm``, used when there are messages),
        ``edge`` / ``node`` (the MLPs' :meth:`EnsembleMLP.member_params`).
        ``"global"``: the global MLP's first layer for all members at once
        (``[E, ...]``): ``w_c``, ``w_m`` (folded with the last round's edge
        MLP), ``b``, ``b_m``. With ``matmul_dtype`` the edge and node MLPs'
        hidden-to-hidden weights (their middle layers and the folded message
        block, about 80 % of the FLOPs) are cast to it; the input and output
        layers, the global MLP, biases and LayerNorms keep the model's dtype.
        """
        cd = self.context_dim
        rounds: list[dict[str, torch.Tensor]] = []
        for edge, node in zip(self.edge_mlps, self.node_mlps, strict=True):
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
        for i in range(self.ensemble_size):
            member_rounds = []
            for stacked, edge, node in zip(
                rounds, self.edge_mlps, self.node_mlps, strict=True
            ):
                entry: dict[str, Any] = {k: v[i] for k, v in stacked.items()}
                entry["edge"] = _member_params(edge, i, matmul_dtype)
                entry["node"] = _member_params(node, i, matmul_dtype)
                member_rounds.append(entry)
            members.append({"rounds": member_rounds})
        edge = self.edge_mlps[-1]
        first = self.global_mlp.first
        g_msg = first.weight[:, cd:]
        glob = {
            "w_c": first.weight[:, :cd].contiguous(),
            "w_m": torch.bmm(edge.last.weight, g_msg),
            "b": first.bias.unsqueeze(1),
            "b_m": torch.baddbmm(
                first.bias.unsqueeze(1), edge.last.bias.unsqueeze(1), g_msg
            ),
        }
        return {"members": members, "global": glob}

    @contextmanager
    def prepared(
        self, matmul_dtype: torch.dtype | None = None
    ) -> Iterator[GNNEnsembleNet]:
        """Compute the folded inference weights once for a block of forward calls.

        Inside the block, every forward pass without autograd (``torch.no_grad``
        or ``inference_mode``) reuses the folded and re-laid-out weights
        (performance.md §4, step 3) instead of recomputing them per model
        step; the results are the same. The planner and
        :meth:`ObjectCentricModelEnv.imagine` enter it once per planning call.
        The cache is keyed on the parameters' version counters, so an
        in-place update (an optimiser step, ``load_state_dict``) inside the
        block triggers a recomputation; forward passes with autograd never
        use it. Nesting is allowed (inner blocks reuse the outer weights).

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
        if matmul_dtype is not None and not matmul_dtype.is_floating_point:
            raise ValueError(f"matmul_dtype must be a floating dtype, got {matmul_dtype}")
        if self._prepared_depth == 0:
            # Computed on entry, so that compiled code (which cannot check the
            # versions) finds them too.
            self._prepared_dtype = matmul_dtype
            self._prepared_weights = self._inference_weights(matmul_dtype)
            self._prepared_versions = self._param_versions()
        elif matmul_dtype is not None and matmul_dtype != self._prepared_dtype:
            raise ValueError(
                f"prepared(matmul_dtype={matmul_dtype}) nested inside a block prepared "
                f"with matmul_dtype={self._prepared_dtype}"
            )
        self._prepared_depth += 1
        try:
            yield self
        finally:
            self._prepared_depth -= 1
            if self._prepared_depth == 0:
                self._prepared_weights = None
                self._prepared_versions = None
                self._prepared_dtype = None

    def _current_inference_weights(self) -> dict[str, Any]:
        if self._prepared_depth == 0:
            return self._inference_weights()
        versions = self._param_versions()
        if self._prepared_weights is None or versions != self._prepared_versions:
            self._prepared_weights = self._inference_weights(self._prepared_dtype)
            self._prepared_versions = versions
        return self._prepared_weights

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
                return self._core_inference(c, h, self._current_inference_weights())
            if self._prepared_weights is not None:
                # Compiled code cannot check the version counters: it reads the
                # weights :meth:`prepared` computed on entry.
                return self._core_inference(c, h, self._prepared_weights)
        n = h.shape[-2]
        hbar = None
        edge = self.edge_mlps[0]
        for edge, node in zip(self.edge_mlps, self.node_mlps, strict=True):
            hbar = self._mean_hidden_messages(edge, h, c) if n > 1 else None
            h = self._node_update(node, edge, h, c, hbar)
        return self._global_update(edge, c, hbar), h

    # -------------------------------------------------- inference (no autograd)
    def _core_inference(
        self, c: torch.Tensor, h: torch.Tensor, weights: dict[str, Any]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_core` without autograd, one ensemble member after another (same maths).

        Each member runs its edges and nodes before the next one starts, on
        its own ``[M, ...]`` slice: its largest tensor, the
        ``[M, N, N - 1, w]`` edge state (0.8 MB for 128 CONSTRUCTION graphs),
        stays in the CPU's L2 cache from the pre-activation through the
        middle GEMM to the mean over neighbours, every LayerNorm applies its
        member's affine inside one fused kernel, and every Linear is a plain
        2-D GEMM. The same code runs eager and under ``torch.compile``, where
        each stage between two GEMMs fuses into one loop
        (``benchmarks/bench_world_models.py`` times it against the original's
        edge-list formulation). The small global MLP runs batched over members. ``weights`` come from
        :meth:`_inference_weights`. Autograd takes the batched formulation.
        """
        outs = [
            self._member_core(member, p, c[member], h[member])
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
        mlp = self.global_mlp
        return mlp.last(mlp.hidden_from_preactivation(pre)), x

    def _member_core(
        self,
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
        for p, edge, node in zip(
            weights["rounds"], self.edge_mlps, self.node_mlps, strict=True
        ):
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


class GNNEnsemble(TensorDictModule):
    """Ensemble of object-centric GNN world models as a TensorDict module.

    Reads ``("agent", "observation")`` ``[*B, E, d_agent]``,
    ``("objects", "observation")`` ``[*B, E, N, d_obj]``,
    ``("objects", "static")`` (only when ``static_dim > 0``) and ``"action"``
    (``[*B, A]`` shared, or ``[*B, E, A]`` per member), and writes the
    predicted NEXT agent and object states over the same keys. Works for any
    number of objects ``N``. The inner :attr:`module` (a
    :class:`GNNEnsembleNet`) takes and returns the tensors positionally.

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
        init: ``"truncated_normal"`` (paper) or ``"original_untruncated"``.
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
    """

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
        init: str = "truncated_normal",
        layer_norm_eps: float = 1e-5,
        normalizer_count_init: int = 0,
        normalizer_ddof: int = 0,
    ) -> None:
        net = GNNEnsembleNet(
            agent_dim,
            object_dim,
            action_dim,
            static_dim,
            hidden,
            num_layers,
            ensemble_size,
            message_passing_rounds,
            init=init,
            layer_norm_eps=layer_norm_eps,
            normalizer_count_init=normalizer_count_init,
            normalizer_ddof=normalizer_ddof,
        )
        super().__init__(
            net,
            in_keys=transition_in_keys(static_dim),
            out_keys=[AGENT_OBS, OBJECTS_OBS],
        )

    @classmethod
    def preset(cls, env: str, **overrides: Any) -> GNNEnsemble:
        """The paper's model for ``env`` (``"playground"``: w 64; ``"construction"``: w 128)."""
        if env not in ENV_DIMS:
            raise ValueError(f"env must be one of {sorted(ENV_DIMS)}, got {env!r}")
        kwargs: dict[str, Any] = {**ENV_DIMS[env], "hidden": _GNN_HIDDEN[env]}
        kwargs.update(overrides)
        return cls(**kwargs)

    @property
    def ensemble_size(self) -> int:
        """Number of members ``E``."""
        return self.module.ensemble_size

    @property
    def config(self) -> dict[str, Any]:
        """Architecture config (``"class"`` plus constructor arguments)."""
        return dict(self.module.config)
