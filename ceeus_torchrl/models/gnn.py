"""The CEE-US GNN ensemble world model, dense and factored (performance.md §4)."""

from __future__ import annotations

from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_OBS
from ceeus_torchrl.models._base import EnsembleDynamicsNet, transition_in_keys
from ceeus_torchrl.models.layers import EnsembleMLP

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
        k = torch.baddbmm(edge.first.bias.unsqueeze(1), c, weight[:, 2 * f :])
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
        ctx = torch.baddbmm(first.bias.unsqueeze(1), c, weight[:, f : f + cd])
        pre = torch.bmm(h.reshape(e, m * n, f), weight[:, :f]).view(e, m, n, w)
        pre = pre + ctx.view(e, m, 1, w)
        if hbar is not None:
            w_msg = weight[:, f + cd :]
            folded_w = torch.bmm(edge.last.weight, w_msg)
            folded_b = torch.bmm(edge.last.bias.unsqueeze(1), w_msg)
            msg = torch.baddbmm(folded_b, hbar.reshape(e, m * n, -1), folded_w)
            pre = pre + msg.view(e, m, n, w)
        return node.last(node.hidden_from_preactivation(pre))

    def _global_update(
        self, edge: EnsembleMLP, c: torch.Tensor, hbar: torch.Tensor | None
    ) -> torch.Tensor:
        first = self.global_mlp.first
        cd = self.context_dim
        pre = torch.baddbmm(first.bias.unsqueeze(1), c, first.weight[:, :cd])
        if hbar is not None:
            w_msg = first.weight[:, cd:]
            folded_w = torch.bmm(edge.last.weight, w_msg)
            folded_b = torch.bmm(edge.last.bias.unsqueeze(1), w_msg)
            pre = pre + torch.baddbmm(folded_b, hbar.mean(dim=-2), folded_w)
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
        n = h.shape[-2]
        hbar = None
        edge = self.edge_mlps[0]
        for edge, node in zip(self.edge_mlps, self.node_mlps, strict=True):
            hbar = self._mean_hidden_messages(edge, h, c) if n > 1 else None
            h = self._node_update(node, edge, h, c, hbar)
        return self._global_update(edge, c, hbar), h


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
