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
from ceeus_torchrl.models.layers import EnsembleMLP, add_bias_bmm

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

    Row ``i`` holds the pairs whose first index is ``i``, in increasing ``j``.
    Uses only reshapes and slices (no index gather): dropping the first
    element of the flattened square leaves the diagonal at the end of every
    row of length ``N + 1``.
    """
    *lead, n, n2, f = t.shape
    if n != n2:
        raise ValueError(f"expected a [..., N, N, F] square, got {tuple(t.shape)}")
    flat = t.reshape(*lead, n * n, f)[..., 1:, :]
    return flat.reshape(*lead, n - 1, n + 1, f)[..., :n, :].reshape(*lead, n, n - 1, f)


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
        self._prepared_weights: list[dict[str, Any]] | None = None
        self._prepared_versions: tuple[int, ...] | None = None
        self._prepared_depth = 0
        self._neighbour_indices: dict[tuple[int, str], torch.Tensor] = {}

    # ------------------------------------------------------- inference weights
    def _param_versions(self) -> tuple[int, ...]:
        return tuple(p._version for p in self.parameters())

    @torch.no_grad()
    def _inference_weights(self) -> list[dict[str, Any]]:
        """Per-round weights of the inference kernels (folded, contiguous).

        Round ``r``: ``w_uv`` ``[E, f, 2w]`` (the source and target blocks of
        the first edge layer side by side: ``U | V`` in one GEMM), ``w_k`` and
        ``b_k`` (its context block and bias); the node MLP's first layer as
        ``w_x`` (node block), ``w_c`` (context block), ``w_m`` (the folded
        message block ``W_3 W_Nm``), ``b`` (its bias) and ``b_m`` (its bias
        plus the folded ``b_3 W_Nm``, used when there are messages). The last
        entry also holds the global MLP's ``g_w_c``, ``g_w_m``, ``g_b``,
        ``g_b_m`` (folded with the last round's edge MLP).
        """
        out: list[dict[str, Any]] = []
        cd = self.context_dim
        e = self.ensemble_size
        for edge, node in zip(self.edge_mlps, self.node_mlps, strict=True):
            w1 = edge.first.weight
            f = (w1.shape[1] - cd) // 2
            wn = node.first.weight
            w_msg = wn[:, f + cd :]
            entry = {
                "w_uv": torch.cat((w1[:, :f], w1[:, f : 2 * f]), dim=-1),
                "w_k": w1[:, 2 * f :].contiguous(),
                "b_k": edge.first.bias.unsqueeze(1),
                "w_x": wn[:, :f].contiguous(),
                "w_c": wn[:, f : f + cd].contiguous(),
                "w_m": torch.bmm(edge.last.weight, w_msg),
                "b": node.first.bias.unsqueeze(1),
                "b_m": torch.baddbmm(
                    node.first.bias.unsqueeze(1), edge.last.bias.unsqueeze(1), w_msg
                ),
                "edge_members": [edge.member_params(i) for i in range(e)],
                "node_members": [node.member_params(i) for i in range(e)],
            }
            out.append(entry)
        edge = self.edge_mlps[-1]
        first = self.global_mlp.first
        g_msg = first.weight[:, cd:]
        out[-1].update(
            {
                "g_w_c": first.weight[:, :cd].contiguous(),
                "g_w_m": torch.bmm(edge.last.weight, g_msg),
                "g_b": first.bias.unsqueeze(1),
                "g_b_m": torch.baddbmm(
                    first.bias.unsqueeze(1), edge.last.bias.unsqueeze(1), g_msg
                ),
            }
        )
        return out

    @contextmanager
    def prepared(self) -> Iterator[GNNEnsembleNet]:
        """Compute the folded inference weights once for a block of forward calls.

        Inside the block, every forward pass without autograd (``torch.no_grad``
        or ``inference_mode``) reuses the folded and re-laid-out weights
        (performance.md §4, step 3) instead of recomputing them per model
        step; the results are the same. The planner and
        :meth:`ObjectCentricModelEnv.imagine` enter it once per planning call.
        The cache is keyed on the parameters' version counters, so an
        in-place update (an optimiser step, ``load_state_dict``) inside the
        block triggers a recomputation; forward passes with autograd never
        use it. Nesting is allowed.

        Examples:
            >>> import torch
            >>> net = GNNEnsemble(agent_dim=4, object_dim=6, action_dim=2, hidden=16).module
            >>> with torch.no_grad(), net.prepared():
            ...     g, x = net(torch.zeros(3, 5, 4), torch.zeros(3, 5, 2, 6), torch.zeros(3, 2))
            >>> x.shape
            torch.Size([3, 5, 2, 6])
        """
        if self._prepared_depth == 0:
            # Computed on entry, so that compiled code (which cannot check the
            # versions) finds them too.
            self._prepared_weights = self._inference_weights()
            self._prepared_versions = self._param_versions()
        self._prepared_depth += 1
        try:
            yield self
        finally:
            self._prepared_depth -= 1
            if self._prepared_depth == 0:
                self._prepared_weights = None
                self._prepared_versions = None

    def _current_inference_weights(self) -> list[dict[str, Any]]:
        if self._prepared_depth == 0:
            return self._inference_weights()
        versions = self._param_versions()
        if self._prepared_weights is None or versions != self._prepared_versions:
            self._prepared_weights = self._inference_weights()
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
                return self._core_inference(c, h)
            if self._prepared_weights is not None:
                return self._core_compiled_prepared(c, h, self._prepared_weights)
        n = h.shape[-2]
        hbar = None
        edge = self.edge_mlps[0]
        for edge, node in zip(self.edge_mlps, self.node_mlps, strict=True):
            hbar = self._mean_hidden_messages(edge, h, c) if n > 1 else None
            h = self._node_update(node, edge, h, c, hbar)
        return self._global_update(edge, c, hbar), h

    # -------------------------------------------------- inference (no autograd)
    def _core_compiled_prepared(
        self, c: torch.Tensor, h: torch.Tensor, weights: list[dict[str, Any]]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The batched formulation on the weights of :meth:`prepared` (``torch.compile``).

        Inside a compiled rollout the folded weights are then inputs of the
        graph instead of two extra GEMMs per model step.
        """
        e, m, n, _ = h.shape
        hbar = None
        for p, edge, node in zip(weights, self.edge_mlps, self.node_mlps, strict=True):
            f = h.shape[-1]
            w = edge.first.out_features
            flat = h.reshape(e, m * n, f)
            if n > 1:
                uv = torch.bmm(flat, p["w_uv"])
                k = add_bias_bmm(p["b_k"], c, p["w_k"])
                pre = (uv[..., :w].view(e, m, n, 1, w) + k.view(e, m, 1, 1, w)) + uv[
                    ..., w:
                ].view(e, m, 1, n, w)
                hbar = edge.hidden_from_preactivation(off_diagonal(pre)).mean(dim=-2)
            else:
                hbar = None
            wn = node.first.out_features
            bias = p["b"] if hbar is None else p["b_m"]
            ctx = add_bias_bmm(bias, c, p["w_c"])
            pre = torch.bmm(flat, p["w_x"]).view(e, m, n, wn) + ctx.view(e, m, 1, wn)
            if hbar is not None:
                msg = torch.bmm(hbar.reshape(e, m * n, -1), p["w_m"])
                pre = pre + msg.view(e, m, n, wn)
            h = node.last(node.hidden_from_preactivation(pre))
        p = weights[-1]
        if hbar is None:
            pre = add_bias_bmm(p["g_b"], c, p["g_w_c"])
        else:
            pre = add_bias_bmm(p["g_b_m"], c, p["g_w_c"])
            pre = pre + torch.bmm(hbar.mean(dim=-2), p["g_w_m"])
        mlp = self.global_mlp
        return mlp.last(mlp.hidden_from_preactivation(pre)), h

    def _core_inference(
        self, c: torch.Tensor, h: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_core` without autograd, with per-member kernels (same maths).

        The edge chain (the bulk of the work, ``N(N-1)`` rows per graph) runs
        member by member: one member's ``[M N (N-1), w]`` edge tensor stays in
        the CPU's L2 cache through the whole chain, every LayerNorm applies
        its member's affine inside ATen's fused kernel, and every Linear is a
        plain 2-D GEMM. The folded weights come from :meth:`prepared` when
        inside that block. Eager CPU inference only; autograd and
        ``torch.compile`` take the batched formulation.
        """
        weights = self._current_inference_weights()
        n = h.shape[-2]
        hbar = None
        for p, edge, node in zip(weights, self.edge_mlps, self.node_mlps, strict=True):
            hbar = self._member_messages(edge, p, h, c) if n > 1 else None
            h = self._member_node_update(node, p, h, c, hbar)
        p = weights[-1]
        if hbar is None:
            pre = torch.baddbmm(p["g_b"], c, p["g_w_c"])
        else:
            pre = torch.baddbmm(p["g_b_m"], hbar.mean(dim=-2), p["g_w_m"])
            pre = torch.baddbmm(pre, c, p["g_w_c"])
        mlp = self.global_mlp
        return mlp.last(mlp.hidden_from_preactivation(pre)), h

    def _member_messages(
        self,
        edge: EnsembleMLP,
        p: dict[str, Any],
        h: torch.Tensor,
        c: torch.Tensor,
    ) -> torch.Tensor:
        """Mean over ``j != i`` of the last hidden edge state, ``[E, M, N, w]``."""
        e, m, n, f = h.shape
        w = edge.first.out_features
        uv = torch.bmm(h.reshape(e, m * n, f), p["w_uv"])
        k = torch.baddbmm(p["b_k"], c, p["w_k"])
        uk = uv[..., :w].view(e, m, n, 1, w) + k.view(e, m, 1, 1, w)
        v = uv[..., w:].view(e, m, n, w)
        col = self._neighbour_index(n, h.device)
        out = torch.empty(e, m, n, w, dtype=h.dtype, device=h.device)
        for member in range(e):
            # V_j gathered in off-diagonal order [M, N (N-1), w], then + U_i + K.
            pre = torch.index_select(v[member], 1, col)
            pre.view(m, n, n - 1, w).add_(uk[member])
            pre = pre.view(-1, w)
            hid = edge.member_hidden_from_preactivation(
                member, pre, p["edge_members"][member]
            )
            torch.mean(hid.reshape(m, n, n - 1, w), dim=2, out=out[member])
        return out

    def _neighbour_index(self, n: int, device: torch.device) -> torch.Tensor:
        """``j`` of the off-diagonal pairs ``(i, j)``, row-major (as :func:`off_diagonal`)."""
        key = (n, str(device))
        index = self._neighbour_indices.get(key)
        if index is None:
            i, j = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
            index = j[i != j].to(device)
            self._neighbour_indices[key] = index
        return index

    def _member_node_update(
        self,
        node: EnsembleMLP,
        p: dict[str, Any],
        h: torch.Tensor,
        c: torch.Tensor,
        hbar: torch.Tensor | None,
    ) -> torch.Tensor:
        e, m, n, f = h.shape
        w = node.first.out_features
        # Out-of-place GEMMs throughout (FlopCounterMode does not see in-place ones).
        if hbar is None:
            pre = torch.baddbmm(p["b"], h.reshape(e, m * n, f), p["w_x"])
        else:
            pre = torch.baddbmm(p["b_m"], hbar.view(e, m * n, -1), p["w_m"])
            pre = torch.baddbmm(pre, h.reshape(e, m * n, f), p["w_x"])
        pre.view(e, m, n, w).add_(torch.bmm(c, p["w_c"]).view(e, m, 1, w))
        out = torch.empty(
            e, m * n, node.last.out_features, dtype=h.dtype, device=h.device
        )
        for member in range(e):
            params = p["node_members"][member]
            hid = node.member_hidden_from_preactivation(member, pre[member], params)
            node.member_output(member, hid, out[member], params)
        return out.view(e, m, n, -1)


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
