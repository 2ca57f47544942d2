"""Batched-ensemble layers: every weight carries a leading member dim ``E``.

The whole ensemble runs as one batched matmul per layer (``torch.baddbmm``),
with no Python loop over members. Inputs are laid out ``[E, *, in]``: the
member dim first, any number of middle dims, features last.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

__all__ = [
    "INIT_MODES",
    "EnsembleLayerNorm",
    "EnsembleLinear",
    "EnsembleMLP",
    "add_bias_bmm",
    "ensemble_init_",
    "off_diagonal",
    "relu_from_output",
]

INIT_MODES = ("truncated_normal", "original_untruncated")
"""Weight initialisations: a real truncated normal, or the original's untruncated one."""
DEFAULT_INIT = "original_untruncated"
"""The original code's initialisation, behind the published numbers (docs/deviations.md D10)."""


def ensemble_init_(
    weight: torch.Tensor, init: str = DEFAULT_INIT
) -> torch.Tensor:
    """Initialise an ensemble weight ``[E, in, out]`` in place.

    Each member gets ``N(0, s^2)`` with ``s = 1 / (2 sqrt(fan_in))``.
    ``"truncated_normal"`` (the paper) redraws values beyond ``2 s``;
    ``"original_untruncated"`` (the default) reproduces the original code, whose
    truncation never took effect (docs/deviations.md D10).

    Args:
        weight: tensor of shape ``[E, fan_in, fan_out]``.
        init: one of :data:`INIT_MODES`.

    Returns:
        ``weight``, initialised.
    """
    if init not in INIT_MODES:
        raise ValueError(f"init must be one of {INIT_MODES}, got {init!r}")
    if weight.dim() != 3:
        raise ValueError(
            f"expected an [E, in, out] weight, got shape {tuple(weight.shape)}"
        )
    std = 1.0 / (2.0 * math.sqrt(weight.shape[1]))
    with torch.no_grad():
        if init == "truncated_normal":
            nn.init.trunc_normal_(weight, mean=0.0, std=std, a=-2.0 * std, b=2.0 * std)
        else:
            weight.normal_(0.0, std)
    return weight


def add_bias_bmm(
    bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor
) -> torch.Tensor:
    """``bias + x @ weight`` (``torch.baddbmm``; under ``torch.compile`` a bmm plus an add).

    ATen's ``baddbmm`` first copies the broadcast bias over the whole output
    and then accumulates the GEMM into it; compiled, that copy is a separate
    pass over the output, while a plain ``bmm`` followed by the add lets
    inductor fuse the bias into the consumer (LayerNorm, activation). Eager
    keeps ``baddbmm`` (same values up to float rounding).
    """
    if torch.compiler.is_compiling():
        return torch.bmm(x, weight) + bias
    return torch.baddbmm(bias, x, weight)


def off_diagonal(t: torch.Tensor) -> torch.Tensor:
    """Entries ``(i, j), j != i`` of a ``[..., N, N, F]`` square as ``[..., N, N - 1, F]``.

    Row ``i`` holds the pairs whose first index is ``i``, in increasing ``j``:
    entry ``k`` is ``j = k + (k >= i)``, a choice between two shifted slices
    of the row. There is no index gather or index arithmetic, so a compiled
    kernel vectorises it, and a broadcast (expanded) square is read without
    being materialised. The dense GNN uses it for its edges (no self-loops).

    Args:
        t: a ``[..., N, N, F]`` tensor.

    Returns:
        The ``[..., N, N - 1, F]`` off-diagonal entries, row by row.

    Examples:
        >>> off_diagonal(torch.arange(9).view(3, 3, 1)).squeeze(-1)
        tensor([[1, 2],
                [3, 5],
                [6, 7]])
    """
    *_, n, n2, _ = t.shape
    if n != n2:
        raise ValueError(f"expected a [..., N, N, F] square, got {tuple(t.shape)}")
    k = torch.arange(n - 1, device=t.device)
    upper = (k.unsqueeze(0) >= torch.arange(n, device=t.device).unsqueeze(1)).unsqueeze(-1)
    return torch.where(upper, t[..., 1:, :], t[..., :-1, :])


class EnsembleLinear(nn.Module):
    """``E`` independent linear layers applied with one batched matmul.

    Args:
        in_features: input width.
        out_features: output width.
        ensemble_size: number of members ``E``.
        bias: whether to learn a bias ``[E, out]`` (initialised to 0).
        init: weight initialisation, one of :data:`INIT_MODES`.

    Examples:
        >>> layer = EnsembleLinear(3, 4, ensemble_size=5)
        >>> layer(torch.randn(5, 7, 3)).shape
        torch.Size([5, 7, 4])
        >>> layer(torch.randn(5, 2, 7, 3)).shape
        torch.Size([5, 2, 7, 4])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        ensemble_size: int,
        *,
        bias: bool = True,
        init: str = DEFAULT_INIT,
    ) -> None:
        super().__init__()
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        self.ensemble_size = int(ensemble_size)
        self.init = init
        self.weight = nn.Parameter(
            torch.empty(ensemble_size, in_features, out_features)
        )
        if bias:
            self.bias = nn.Parameter(torch.zeros(ensemble_size, out_features))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Redraw the weights and zero the bias."""
        ensemble_init_(self.weight, self.init)
        if self.bias is not None:
            with torch.no_grad():
                self.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply member ``e``'s layer to ``x[e]``; ``x`` is ``[E, *, in]``."""
        shape = x.shape
        flat = x.reshape(shape[0], -1, shape[-1])
        if self.bias is None:
            out = torch.bmm(flat, self.weight)
        else:
            out = add_bias_bmm(self.bias.unsqueeze(1), flat, self.weight)
        return out.view(*shape[:-1], self.out_features)

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"ensemble_size={self.ensemble_size}, bias={self.bias is not None}"
        )


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the last dim with a per-member affine ``gamma, beta [E, dim]``.

    Args:
        dim: normalised (last) dim.
        ensemble_size: number of members ``E``.
        eps: LayerNorm epsilon.

    Examples:
        >>> norm = EnsembleLayerNorm(4, ensemble_size=5)
        >>> norm(torch.randn(5, 3, 2, 4)).shape
        torch.Size([5, 3, 2, 4])
    """

    def __init__(self, dim: int, ensemble_size: int, *, eps: float = 1e-5) -> None:
        super().__init__()
        self.dim = int(dim)
        self.eps = float(eps)
        self.weight = nn.Parameter(torch.ones(ensemble_size, dim))
        self.bias = nn.Parameter(torch.zeros(ensemble_size, dim))
        # A unit weight selects ATen's faster affine CPU kernel (measured 1.7x over weight=None).
        self.register_buffer("_unit", torch.ones(dim), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise ``x`` (``[E, *, dim]``) and apply member ``e``'s affine to ``x[e]``."""
        y = torch.nn.functional.layer_norm(x, (self.dim,), self._unit, None, self.eps)
        view = (x.shape[0],) + (1,) * (x.dim() - 2) + (self.dim,)
        return torch.addcmul(self.bias.view(view), y, self.weight.view(view))

    def extra_repr(self) -> str:
        return f"dim={self.dim}, ensemble_size={self.weight.shape[0]}, eps={self.eps}"


class _ReLUFromOutput(torch.autograd.Function):
    """ReLU whose backward reads the saved output, ``grad * sign(relu(x))``."""

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[torch.Tensor], output: torch.Tensor) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (output,) = ctx.saved_tensors
        return grad * torch.sign(output)


def relu_from_output(x: torch.Tensor) -> torch.Tensor:
    """``relu(x)``, differentiated from its output rather than from a saved mask.

    The same values and gradients as ``torch.relu``. It is what the compiled
    training step uses: for ``torch.relu`` inductor's CPU backend saves a
    boolean mask for the backward pass, and its vectorised store of that mask
    took 5.1 of the 5.8 ms of the first edge kernel of a PLAYGROUND training
    step here, while the output is saved anyway (the next layer's weight
    gradient reads it).

    Examples:
        >>> x = torch.tensor([-1.0, 2.0], requires_grad=True)
        >>> relu_from_output(x).sum().backward()
        >>> x.grad
        tensor([0., 1.])
    """
    return _ReLUFromOutput.apply(x)


_ACTIVATIONS = {"relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh}

MemberParams = tuple[
    list[tuple[torch.Tensor, torch.Tensor | None]],
    list[tuple[torch.Tensor, torch.Tensor, float]],
]
"""One member's ``(linears, norms)`` (see :meth:`EnsembleMLP.member_params`)."""


class EnsembleMLP(nn.Module):
    """Ensemble MLP: ``num_layers`` hidden blocks ``Linear -> [LayerNorm] -> act``, then a Linear.

    The output layer has no norm and no activation. The hidden chain is also
    exposed piecewise (:meth:`hidden_from_preactivation`), which the factored
    GNN uses to run the first and last layers at node level.

    Args:
        in_features: input width.
        hidden: width of every hidden layer.
        out_features: output width.
        num_layers: number of hidden layers (>= 1).
        ensemble_size: number of members ``E``.
        activation: ``"relu"``, ``"silu"`` or ``"tanh"``.
        layer_norm: whether each hidden layer has a LayerNorm before the activation.
        init: weight initialisation, one of :data:`INIT_MODES`.
        layer_norm_eps: LayerNorm epsilon.

    Examples:
        >>> mlp = EnsembleMLP(6, 16, 2, num_layers=2, ensemble_size=3)
        >>> mlp(torch.randn(3, 10, 6)).shape
        torch.Size([3, 10, 2])
    """

    def __init__(
        self,
        in_features: int,
        hidden: int,
        out_features: int,
        *,
        num_layers: int = 2,
        ensemble_size: int = 5,
        activation: str = "relu",
        layer_norm: bool = True,
        init: str = DEFAULT_INIT,
        layer_norm_eps: float = 1e-5,
    ) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        widths: Sequence[int] = [in_features] + [hidden] * num_layers + [out_features]
        self.linears = nn.ModuleList(
            EnsembleLinear(widths[i], widths[i + 1], ensemble_size, init=init)
            for i in range(num_layers + 1)
        )
        if layer_norm:
            self.norms = nn.ModuleList(
                EnsembleLayerNorm(hidden, ensemble_size, eps=layer_norm_eps)
                for _ in range(num_layers)
            )
        else:
            self.norms = nn.ModuleList()
        self.act = _ACTIVATIONS[activation]()
        self.num_layers = int(num_layers)

    @property
    def first(self) -> EnsembleLinear:
        """The input layer."""
        return self.linears[0]

    @property
    def last(self) -> EnsembleLinear:
        """The output layer (no norm, no activation)."""
        return self.linears[-1]

    def _block(self, i: int, x: torch.Tensor) -> torch.Tensor:
        fresh = i > 0
        if len(self.norms):
            x = self.norms[i](x)
            fresh = True
        if isinstance(self.act, nn.ReLU):
            if not torch.is_grad_enabled():
                if fresh:
                    return torch.relu_(x)  # x is an intermediate of this MLP: in place is safe
            elif torch.compiler.is_compiling():
                return relu_from_output(x)
        return self.act(x)

    def hidden_from_preactivation(self, pre: torch.Tensor) -> torch.Tensor:
        """Run the chain from the first layer's pre-activation to the last hidden state."""
        h = self._block(0, pre)
        for i in range(1, self.num_layers):
            h = self._block(i, self.linears[i](h))
        return h

    def member_params(self, member: int) -> MemberParams:
        """Member ``member``'s weights as plain tensors, for the inference kernels.

        Returns ``(linears, norms)``: ``[(weight [in, out], bias [out] or None)]``
        per Linear layer and ``[(gamma, beta, eps)]`` per LayerNorm (views,
        no copies). Callers that run many forward passes with fixed weights
        can compute this once (see ``GNNEnsembleNet.prepared``).
        """
        linears = [
            (lin.weight[member], None if lin.bias is None else lin.bias[member])
            for lin in self.linears
        ]
        norms = [
            (norm.weight[member], norm.bias[member], norm.eps) for norm in self.norms
        ]
        return linears, norms

    @staticmethod
    def member_linear(
        layer: tuple[torch.Tensor, torch.Tensor | None], x: torch.Tensor
    ) -> torch.Tensor:
        """One member's Linear ``(weight [in, out], bias)`` on ``x`` ``[..., in]`` (one 2-D GEMM).

        Eager, the bias goes into ``addmm``. Compiled, the bias is added to the
        GEMM's output after it is viewed back to ``x``'s leading shape: inductor
        then fuses the add into the consumer (a LayerNorm) rather than rewriting
        it to ``addmm``, which first copies the bias over the whole output.
        A weight in a lower precision than ``x`` (e.g. bfloat16) runs the GEMM
        in that precision and returns ``x``'s dtype; compiled, both casts fuse
        into the neighbouring kernels.
        """
        weight, bias = layer
        rows = x.reshape(-1, x.shape[-1])
        shape = (*x.shape[:-1], weight.shape[-1])
        if weight.dtype != rows.dtype:
            out = torch.mm(rows.to(weight.dtype), weight).to(x.dtype).view(shape)
            return out if bias is None else out + bias
        if bias is None:
            return torch.mm(rows, weight).view(shape)
        if torch.compiler.is_compiling():
            return torch.mm(rows, weight).view(shape) + bias
        return torch.addmm(bias, rows, weight).view(shape)

    def member_output(
        self, member: int, hidden: torch.Tensor, params: MemberParams | None = None
    ) -> torch.Tensor:
        """The output layer of member ``member`` on ``hidden`` ``[..., hidden]``.

        ``params`` is :meth:`member_params` (computed here when omitted).
        """
        linears = (params or self.member_params(member))[0]
        return self.member_linear(linears[-1], hidden)

    def member_hidden_from_preactivation(
        self, member: int, pre: torch.Tensor, params: MemberParams | None = None
    ) -> torch.Tensor:
        """:meth:`hidden_from_preactivation` of one member on ``pre`` ``[..., hidden]``.

        The inference kernel of the dense GNN (no autograd): each LayerNorm
        takes member ``member``'s affine directly (one fused kernel, no
        separate ``addcmul``), the Linear layers are single 2-D GEMMs on
        contiguous member weights, and the activation runs in place. ``pre``
        must be a fresh intermediate the caller does not read again (it may
        be overwritten when the MLP has no LayerNorm). ``params`` is
        :meth:`member_params` (computed here when omitted).
        """
        linears, norms = params or self.member_params(member)
        h = pre
        for i in range(self.num_layers):
            if i > 0:
                h = self.member_linear(linears[i], h)
            if norms:
                gamma, beta, eps = norms[i]
                h = torch.nn.functional.layer_norm(h, (h.shape[-1],), gamma, beta, eps)
            h = _act_inplace(self.act, h)
        return h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the MLP to ``x`` of shape ``[E, *, in]``."""
        return self.last(self.hidden_from_preactivation(self.first(x)))


def _act_inplace(act: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply ``act`` in place on an intermediate ``x`` (inference kernels only)."""
    if isinstance(act, nn.ReLU):
        return torch.relu_(x)
    if isinstance(act, nn.Tanh):
        return torch.tanh_(x)
    if isinstance(act, nn.SiLU):
        return torch.nn.functional.silu(x, inplace=True)
    return act(x)
