"""Figures of the uncertainty heatmaps (:mod:`ceeus_torchrl.analysis.heatmaps` computes them):
one heatmap, a panel of several, and the heatmap a free play draws every few iterations."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle
from torch import nn

from ceeus_torchrl.analysis.heatmaps import (
    Heatmap,
    disagreement_heatmap,
    make_heatmap_env,
    recorded_state,
)


# ----------------------------------------------------------------- figures
def _draw(ax: Any, result: Heatmap, vmin: float | None, vmax: float | None) -> Any:
    """The heatmap on ``ax`` with the objects outlined; returns the image."""
    image = ax.imshow(result.values, origin="lower", extent=result.extent, cmap="viridis",
                      vmin=vmin, vmax=vmax, interpolation="nearest")
    style = {"fill": False, "edgecolor": "white", "linewidth": 1.0}
    for o in result.objects:
        if o.shape == "circle":
            ax.add_patch(Circle((o.x, o.y), o.size, **style))
        else:
            ax.add_patch(Rectangle((o.x - o.size, o.y - o.size), 2 * o.size, 2 * o.size,
                                   angle=math.degrees(o.angle), rotation_point="center", **style))
    if result.walls is not None:  # the walls' inner faces
        w = result.walls
        ax.add_patch(Rectangle((-w, -w), 2 * w, 2 * w, fill=False, edgecolor="white",
                               linestyle="--", linewidth=0.8))
    ax.plot(*result.agent_xy, marker="x", color="red", markersize=6, linestyle="none")
    ax.set_xlim(result.extent[0], result.extent[1])
    ax.set_ylim(result.extent[2], result.extent[3])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    return image


def _save(fig: Figure, path: Path) -> Path:
    """Save a PNG atomically (a temporary file renamed over ``path``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    FigureCanvasAgg(fig)
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    return path


def _label(result: Heatmap) -> str:
    return ("ensemble disagreement (Eq. 6), "
            f"{result.reduction} over {result.num_actions} actions")


def plot_heatmap(result: Heatmap, path: str | os.PathLike, *, title: str | None = None,
                 vmin: float | None = None, vmax: float | None = None) -> Path:
    """One heatmap as a PNG: objects outlined (white), the recorded agent (red x), a colourbar.

    Args:
        result: the heatmap.
        path: the PNG to write (atomically).
        title: the figure's title (default: env and bin size).
        vmin: lower end of the colour scale (default: the grid's minimum).
        vmax: upper end (default: the grid's maximum).

    Returns:
        The path written.

    Examples:
        >>> import tempfile
        >>> from ceeus_torchrl.models import GNNEnsemble
        >>> env = make_heatmap_env("playground", seed=0)
        >>> model = GNNEnsemble.preset("playground", hidden=8, ensemble_size=3)
        >>> result = disagreement_heatmap(model, recorded_state(env), env=env, bin_size=1.0)
        >>> plot_heatmap(result, Path(tempfile.mkdtemp()) / "h.png").name
        'h.png'
    """
    fig = Figure(figsize=(6.2, 5.2))
    ax = fig.add_subplot()
    image = _draw(ax, result, vmin, vmax)
    fig.colorbar(image, ax=ax, label=_label(result))
    ax.set_title(title or f"{result.env}: bins of {result.bin_size * 100:g} cm")
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_heatmap_panel(results: Sequence[Heatmap], labels: Sequence[str], path: str | os.PathLike,
                       *, shared_scale: bool = True, title: str | None = None) -> Path:
    """Several heatmaps side by side (e.g. checkpoints of a free play: Fig. 3's layout).

    Args:
        results: the heatmaps, left to right.
        labels: a title per panel (e.g. ``"iteration 25"``).
        path: the PNG to write (atomically).
        shared_scale: one colour scale (min to max over all panels) and one
            colourbar, so panels compare; ``False``: each panel its own.
        title: the figure's title.

    Returns:
        The path written.
    """
    if not results or len(results) != len(labels):
        raise ValueError(f"need one label per heatmap, got {len(results)} heatmaps and {len(labels)} labels")
    lo = min(float(r.values.min()) for r in results) if shared_scale else None
    hi = max(float(r.values.max()) for r in results) if shared_scale else None
    n = len(results)
    fig = Figure(figsize=(4.2 * n + (1.2 if shared_scale else 0.0), 4.4))
    axes = fig.subplots(1, n, squeeze=False)[0]
    image = None
    for ax, result, label in zip(axes, results, labels, strict=True):
        image = _draw(ax, result, lo, hi)
        ax.set_title(label)
        if not shared_scale:
            fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    if shared_scale and image is not None:
        fig.colorbar(image, ax=list(axes), label=_label(results[0]), fraction=0.02, pad=0.02)
    if title:
        fig.suptitle(title)
    if not shared_scale:
        fig.tight_layout()
    return _save(fig, Path(path))


# ------------------------------------------------------------ free play
def heatmap_for_free_play(
    model: nn.Module,
    env: str,
    path: str | os.PathLike,
    *,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    title: str | None = None,
    **heatmap_kwargs: Any,
) -> Heatmap:
    """A heatmap of ``model`` at ``env``'s reset state with ``seed``: the PNG plus its JSON summary.

    For a free-play loop every N iterations: it builds its own env (the
    collection envs and every RNG of the run are untouched), evaluates under
    ``torch.no_grad()``, writes ``path`` (a PNG) and ``path`` with suffix
    ``.json`` (:meth:`Heatmap.summary`).

    Args:
        model: the ensemble (any device).
        env: ``"playground"`` or ``"construction"``.
        path: the PNG to write.
        seed: the env's seed: the same seed gives the same object layout, so
            heatmaps of successive iterations compare.
        env_kwargs: the env's own arguments (``objects=``, ``num_blocks=``);
            ``None``: the env's defaults.
        title: the PNG's title.
        **heatmap_kwargs: passed to :func:`disagreement_heatmap` (``bin_size``, ...).

    Returns:
        The :class:`Heatmap`.
    """
    real = make_heatmap_env(env, seed=seed, **dict(env_kwargs or {}))
    try:
        result = disagreement_heatmap(model, recorded_state(real), env=real, **heatmap_kwargs)
    finally:
        real.close()
    path = Path(path)
    plot_heatmap(result, path, title=title)
    path.with_suffix(".json").write_text(json.dumps(result.summary(), indent=2))
    return result
