"""``torch.compile`` with a fallback to eager code, shared by the planner and the trainer."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from typing import Any, Literal

import torch
from torch.utils._pytree import tree_map

__all__ = [
    "CompileFallbackWarning",
    "CompiledOrEager",
    "compile_or_none",
    "compile_unavailable_reason",
    "default_compile_kwargs",
    "warn_compile_fallback",
]


class CompileFallbackWarning(UserWarning, RuntimeWarning):
    """``compile`` was asked for but cannot apply: the code runs eagerly instead.

    A ``UserWarning``, and a ``RuntimeWarning`` too (the category that a
    failed compile was reported with before), so filters on either match.
    """


def warn_compile_fallback(owner: str, reason: str, *, stacklevel: int = 2) -> None:
    """Warn (:class:`CompileFallbackWarning`) that ``owner`` runs eagerly and why.

    Args:
        owner: who was asked to compile (e.g. ``"ICEMPlanner"``).
        reason: why compiling cannot apply.
        stacklevel: as for ``warnings.warn`` called where this is called
            (2: the line that called the caller).

    Examples:
        >>> import pytest
        >>> with pytest.warns(UserWarning, match="example: compile=True cannot apply"):
        ...     warn_compile_fallback("example", "no reason")
    """
    warnings.warn(
        f"{owner}: compile=True cannot apply ({reason}); running eagerly instead",
        CompileFallbackWarning,
        stacklevel=stacklevel + 1,
    )


def compile_unavailable_reason() -> str | None:
    """Why ``torch.compile`` cannot run on this platform, or ``None`` where it can.

    Examples:
        >>> compile_unavailable_reason() is None  # Linux, a supported Python
        True
    """
    try:
        # Private, but the very check torch.compile runs first (Python
        # version, free-threaded builds); it is absent in some builds.
        from torch._dynamo.eval_frame import check_if_dynamo_supported
    except Exception as exc:  # noqa: BLE001 - any import failure: no compiler
        return f"torch.compile is unavailable in this torch build ({type(exc).__name__})"
    try:
        check_if_dynamo_supported()
    except Exception as exc:  # noqa: BLE001 - its message says what is unsupported
        return f"torch.compile is unavailable here: {exc}"
    return None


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
    is reported once as a :class:`CompileFallbackWarning` (a ``UserWarning``
    and a ``RuntimeWarning``) and the call is run eagerly, which re-raises
    errors that come from the inputs rather than from the compiler.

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
                CompileFallbackWarning,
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

    Where compiling is asked for but cannot apply (``torch.compile`` is
    unavailable on this platform, or refuses ``fn`` or the options), one
    :class:`CompileFallbackWarning` says why and ``None`` is returned: the
    caller runs ``fn`` eagerly. A failure at the first compiled call falls
    back later, in :class:`CompiledOrEager`.

    Args:
        fn: the function to compile.
        compile: ``False``, ``True`` (:func:`default_compile_kwargs`) or a dict of
            ``torch.compile`` keyword arguments applied over those defaults.
        device: where ``fn`` runs.
        owner: who compiles, for the fallback warning.

    Returns:
        The compiled function, or ``None`` to run ``fn`` eagerly.

    Raises:
        TypeError: for a keyword that ``torch.compile`` does not have (a
            mistake in the options, not a platform limit).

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
    reason = compile_unavailable_reason()
    if reason is None:
        try:
            return CompiledOrEager(fn, kwargs, owner=owner)
        except TypeError:
            raise
        except Exception as exc:  # noqa: BLE001 - e.g. an unknown mode, an unsupported platform
            reason = f"torch.compile failed: {type(exc).__name__}: {str(exc)[:300]}"
    # stacklevel 3: the warning points at whoever asked the owner to compile.
    warn_compile_fallback(owner, reason, stacklevel=3)
    return None
