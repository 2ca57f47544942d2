"""``torch.compile`` with a fallback to eager code, shared by the planner and the trainer."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from typing import Any, Literal

import torch
from torch.utils._pytree import tree_map

__all__ = ["CompiledOrEager", "compile_or_none", "default_compile_kwargs"]


def default_compile_kwargs(device: torch.device | str) -> dict[str, Any]:
    """The ``torch.compile`` options of the library's hot paths on ``device``.

    Shapes are static (``dynamic=False``): a planning call and a training
    step always see the same shapes, so nothing recompiles after the first
    call. On CUDA, ``mode="reduce-overhead"`` replays the compiled kernels as
    CUDA graphs, which removes the per-kernel launch cost that dominates
    these small kernels on a GPU.

    Args:
        device: where the compiled function runs.

    Returns:
        Keyword arguments of ``torch.compile``.

    Examples:
        >>> default_compile_kwargs("cpu")
        {'dynamic': False}
        >>> default_compile_kwargs("cuda")["mode"]
        'reduce-overhead'
    """
    kwargs: dict[str, Any] = {"dynamic": False}
    if torch.device(device).type == "cuda":
        kwargs["mode"] = "reduce-overhead"
    return kwargs


class CompiledOrEager:
    """``torch.compile(fn)``, falling back to ``fn`` for good if compiling fails.

    An exception at the first call (e.g. no working C++ compiler for inductor)
    is reported once as a ``RuntimeWarning`` and the call is run eagerly, which
    re-raises errors that come from the inputs rather than from the compiler.

    With CUDA graphs (``mode="reduce-overhead"``) every call starts a new
    graph step and returns copies of the outputs: a replay overwrites the
    memory of the previous replay's outputs, which the callers keep (the
    imagined rewards of every step, the losses of a training step).

    Args:
        fn: the function to compile.
        kwargs: ``torch.compile`` keyword arguments.
        owner: who compiles, for the warning (e.g. ``"ICEMPlanner"``).

    Examples:
        >>> step = CompiledOrEager(torch.sin, {"dynamic": False}, owner="example")
        >>> step.state
        'untried'
    """

    def __init__(
        self, fn: Callable[..., Any], kwargs: Mapping[str, Any], *, owner: str
    ) -> None:
        self._eager = fn
        self._compiled = torch.compile(fn, **kwargs)
        self._owner = owner
        self._cudagraphs = kwargs.get("mode") in ("reduce-overhead", "max-autotune")
        self.state: Literal["untried", "compiled", "eager"] = "untried"
        """``"compiled"`` after a successful first call, ``"eager"`` after a fallback."""

    def _run_compiled(self, *args: Any) -> Any:
        if not self._cudagraphs:
            return self._compiled(*args)
        torch.compiler.cudagraph_mark_step_begin()
        out = self._compiled(*args)
        return tree_map(lambda t: t.clone() if isinstance(t, torch.Tensor) else t, out)

    def __call__(self, *args: Any) -> Any:
        if self.state == "eager":
            return self._eager(*args)
        if self.state == "compiled":
            return self._run_compiled(*args)
        try:
            out = self._run_compiled(*args)
        except Exception as exc:  # noqa: BLE001 - any compiler failure falls back
            warnings.warn(
                f"{self._owner}: torch.compile failed, running eagerly instead "
                f"({type(exc).__name__}: {str(exc)[:300]})",
                RuntimeWarning,
                stacklevel=3,
            )
            self.state = "eager"
            return self._eager(*args)
        self.state = "compiled"
        return out


def compile_or_none(
    fn: Callable[..., Any],
    compile: bool | Mapping[str, Any],
    device: torch.device | str,
    *,
    owner: str,
) -> CompiledOrEager | None:
    """A hot path's ``compile`` option applied: ``None`` when off, else :class:`CompiledOrEager`.

    Args:
        fn: the function to compile.
        compile: ``False``, ``True`` (:func:`default_compile_kwargs`) or a dict of
            ``torch.compile`` keyword arguments applied over those defaults.
        device: where ``fn`` runs.
        owner: who compiles, for the fallback warning.

    Examples:
        >>> compile_or_none(torch.sin, False, "cpu", owner="example") is None
        True
        >>> compile_or_none(torch.sin, {"fullgraph": True}, "cpu", owner="example").state
        'untried'
    """
    if not compile:
        return None
    kwargs = default_compile_kwargs(device)
    if isinstance(compile, Mapping):
        kwargs.update(compile)
    return CompiledOrEager(fn, kwargs, owner=owner)
