"""Readable figures of free play and of the model analysis (matplotlib, Agg backend).

:func:`plot_free_play` draws a free-play run (or several runs, grouped into
methods) from its per-iteration ``history``: the list of dicts the free-play
recipe keeps (``{"iteration": 0, "interaction/rel_one_object_time": ..., ...}``,
also saved in ``resume/state.pt``). One panel each for the interaction
metrics (fractions of steps, on [0, 1]), the normalised train and held-out
losses, the held-out state error in raw units (when logged) and the time
per part of an iteration (planning, simulation, training). Lines carry
human-readable names (:data:`METRIC_LABELS`); the x axis counts free-play
iterations from 1 in integer ticks. Several runs of one method are drawn as
their mean with the min-max range across seeds shaded (or ±1 std).

:func:`plot_multistep_error` draws the cumulative open-loop error over the
horizon per model (Fig. S6), a panel per part of the state.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

METRIC_LABELS: dict[str, str] = {
    "interaction/rel_one_object_time": "1 object moved",
    "interaction/rel_two_objects_time": "2 objects moved",
    "interaction/rel_more_than_two_objects_time": "3 or more objects moved",
    "interaction/rel_two_or_more_objects_time": "2 or more objects moved",
    "interaction/rel_air_time": "object in the air",
    "interaction/rel_obj_flip_time": "object flipped",
    "interaction/rel_wall_time": "agent at a wall",
    "interaction/rel_drawer_time": "drawer moved",
    "interaction/rel_slide_time": "slide moved",
    "interaction/rel_button_time": "button pressed",
    "interaction/rel_ball_time": "ball moved",
    "interaction/rel_upright_block_time": "upright block moved",
    "interaction/rel_flat_block_time": "flat block moved",
    "interaction/rel_any_entity_time": "any entity moved",
    "train/loss": "train loss",
    "heldout/loss": "held-out loss",
    "rnd/loss": "RND predictor loss",
    "heldout/error_agent": "held-out error, agent",
    "heldout/error_objects": "held-out error, objects",
    "time/planning": "planning",
    "time/simulation": "simulation",
    "time/training": "training",
}
"""Human-readable names of the free-play logger keys."""

PANELS: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("interaction", tuple(k for k in METRIC_LABELS if k.startswith("interaction/")),
     "fraction of time steps"),
    ("losses (normalised)", ("train/loss", "heldout/loss", "rnd/loss"),
     "mean squared error, normalised"),
    ("held-out state error (raw units)", ("heldout/error_agent", "heldout/error_objects"),
     "MSE per dim, raw units"),
    ("time per iteration", ("time/planning", "time/simulation", "time/training"), "seconds"),
)
"""The free-play figure's panels: title, the keys they may show (in order), y label."""

_MARKERS = ("o", "s", "^", "D", "v", "P", "X")
_DASHES = ("-", "--", ":", "-.")


def metric_label(key: str) -> str:
    """The human-readable name of a logger key.

    Examples:
        >>> metric_label("interaction/rel_one_object_time")
        '1 object moved'
        >>> metric_label("interaction/rel_new_thing_time")
        'new thing'
    """
    if key in METRIC_LABELS:
        return METRIC_LABELS[key]
    name = key.rsplit("/", 1)[-1].removeprefix("rel_").removesuffix("_time")
    return name.replace("_", " ")


def line_style(k: int, layer: int = 0) -> dict[str, Any]:
    """The k-th line of a panel: its own marker, and width and size shrinking with k.

    Lines drawn later are thinner with smaller markers, so a line hidden by
    an identical earlier one still shows inside it. ``layer`` (a method's
    index) picks the dash pattern.

    Examples:
        >>> line_style(0)["marker"], line_style(1)["marker"], line_style(0, 1)["linestyle"]
        ('o', 's', '--')
    """
    return {"marker": _MARKERS[k % len(_MARKERS)], "linestyle": _DASHES[layer % len(_DASHES)],
            "linewidth": max(0.8, 2.8 - 0.6 * k), "markersize": max(3.0, 8.5 - 1.6 * k),
            "markerfacecolor": "none" if k % 2 else None, "zorder": 2 + k}


def _as_methods(histories: Any) -> dict[str, list[list[Mapping[str, Any]]]]:
    """One run's history (a list of dicts) or ``{method: [history, ...]}``, as the latter."""
    if isinstance(histories, Mapping):
        return {str(m): [list(h) for h in runs] for m, runs in histories.items()}
    return {"": [list(histories)]}


def _curve(runs: Sequence[Sequence[Mapping[str, Any]]], key: str,
           spread: str) -> tuple[list[int], list[float], list[float], list[float]] | None:
    """Iterations (from 1), mean, lower and upper band of ``key`` across ``runs``."""
    per_iteration: dict[int, list[float]] = {}
    for history in runs:
        for row in history:
            value = row.get(key)
            if value is None or not isinstance(value, (int, float)) or math.isnan(value):
                continue
            per_iteration.setdefault(int(row["iteration"]) + 1, []).append(float(value))
    if not per_iteration:
        return None
    xs = sorted(per_iteration)
    mean, low, high = [], [], []
    for x in xs:
        values = per_iteration[x]
        m = sum(values) / len(values)
        mean.append(m)
        if spread == "std":
            std = math.sqrt(sum((v - m) ** 2 for v in values) / max(1, len(values) - 1))
            low.append(m - std)
            high.append(m + std)
        else:
            low.append(min(values))
            high.append(max(values))
    return xs, mean, low, high


def _save(fig, path: Path) -> Path:
    """Save as PNG atomically (a plot being written is never half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")  # tight: the legends outside the axes fit
    plt.close(fig)
    os.replace(tmp, path)
    return path


def plot_free_play(
    histories: Sequence[Mapping[str, Any]] | Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
    path: str | os.PathLike,
    title: str | None = None,
    *,
    spread: str = "minmax",
) -> Path:
    """The free-play figure of one run or of several methods with several seeds each.

    Args:
        histories: one run's ``history`` (the free-play recipe's list of
            per-iteration dicts with ``"iteration"``, counted from 0, and the
            logged metrics), or ``{method label: [history of each seed]}``.
        path: the PNG to write (atomically).
        title: the figure's title.
        spread: the band around the mean of a method with several seeds:
            ``"minmax"`` (the seeds' range, the default) or ``"std"`` (±1
            sample standard deviation).

    Returns:
        ``path``. Panels with no logged metric are left out.

    Examples:
        >>> import tempfile, pathlib
        >>> history = [{"iteration": i, "interaction/rel_one_object_time": 0.1 * i,
        ...             "train/loss": 1.0 / (i + 1), "time/planning": 2.0} for i in range(3)]
        >>> out = plot_free_play(history, pathlib.Path(tempfile.mkdtemp()) / "f.png", "demo")
        >>> out.stat().st_size > 1000
        True
    """
    if spread not in ("minmax", "std"):
        raise ValueError(f"spread must be 'minmax' or 'std', got {spread!r}")
    methods = _as_methods(histories)
    logged = {k for runs in methods.values() for h in runs for row in h for k in row}
    panels = []
    for name, keys, ylabel in PANELS:
        if name == "interaction":  # the known metrics first, then any other interaction key
            keys = (*[k for k in keys if k in logged],
                    *sorted(k for k in logged if k.startswith("interaction/") and k not in keys))
        keys = tuple(k for k in keys if k in logged)
        if keys:
            panels.append((name, keys, ylabel))
    if not panels:
        raise ValueError("plot_free_play: the histories hold none of the free-play metrics")
    fig, axes = plt.subplots(len(panels), 1, figsize=(9.0, 2.9 * len(panels)), squeeze=False,
                             sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    seeds_text = []
    for ax, (name, keys, ylabel) in zip(axes[:, 0], panels, strict=True):
        for layer, (method, runs) in enumerate(methods.items()):
            for k, key in enumerate(keys):
                curve = _curve(runs, key, spread)
                if curve is None:
                    continue
                xs, mean, low, high = curve
                # One method: its name goes into the title, not into every label.
                label = (metric_label(key) if len(methods) == 1
                         else f"{metric_label(key)}, {method}")
                color = colors[k % len(colors)]
                # Unclipped: markers of fractions at exactly 0 or 1 stay whole.
                ax.plot(xs, mean, label=label, color=color, clip_on=name != "interaction",
                        **line_style(k, layer))
                if len(runs) > 1:
                    ax.fill_between(xs, low, high, color=color, alpha=0.15, linewidth=0)
        ax.set_title(name, fontsize=10, loc="left")
        ax.set_ylabel(ylabel, fontsize=9)
        if name == "interaction":
            ax.set_ylim(0.0, 1.0)
        elif name.startswith("losses") or name.startswith("held-out"):
            positive = all(v > 0 for line in ax.get_lines() for v in line.get_ydata())
            if positive and ax.get_lines():
                ax.set_yscale("log")  # losses fall over orders of magnitude
        else:
            ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    for method, runs in methods.items():
        if len(runs) > 1:
            seeds_text.append(f"{method}: {len(runs)} seeds")
    axes[-1, 0].set_xlabel("free-play iteration")
    axes[-1, 0].xaxis.set_major_locator(MaxNLocator(integer=True))
    only = next(iter(methods)) if len(methods) == 1 else ""
    if only:
        title = f"{title}: {only}" if title else only
    if seeds_text:
        band = "min-max range" if spread == "minmax" else "±1 std"
        title = (title + "\n" if title else "") + (
            f"mean across seeds, shaded: {band} ({'; '.join(seeds_text)})")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_multistep_error(results: Mapping[str, Any], path: str | os.PathLike,
                         title: str | None = None) -> Path:
    """Cumulative open-loop error over the horizon per model, a panel per state part (Fig. S6).

    Args:
        results: ``{label: MultistepError}`` (from
            :func:`~ceeus_torchrl.metrics.multistep_prediction_error`).
        path: the PNG to write.
        title: the figure's title.

    Returns:
        ``path``. The no-change baseline of the first result is drawn in grey.

    Examples:
        >>> import tempfile, pathlib, torch
        >>> from ceeus_torchrl.metrics import MultistepError
        >>> r = MultistepError(3, 1, "ensemble_mean", "squared",
        ...                    {p: torch.ones(3) for p in ("agent", "objects", "all")},
        ...                    {p: torch.ones(3) * 2 for p in ("agent", "objects", "all")})
        >>> out = plot_multistep_error({"GNN": r}, pathlib.Path(tempfile.mkdtemp()) / "m.png")
        >>> out.stat().st_size > 1000
        True
    """
    parts = (("all", "all dims"), ("agent", "agent dims"), ("objects", "object dims"))
    fig, axes = plt.subplots(1, 3, figsize=(13.0, 3.8), squeeze=False)
    first = next(iter(results.values()), None)
    for ax, (part, name) in zip(axes[0], parts, strict=True):
        for k, (label, result) in enumerate(results.items()):
            curve = result.per_step[part].cumsum(0).tolist()
            ax.plot(range(1, len(curve) + 1), curve, label=label, **line_style(k, k),
                    markevery=max(1, len(curve) // 10))
        if first is not None:
            base = first.baseline_per_step[part].cumsum(0).tolist()
            ax.plot(range(1, len(base) + 1), base, color="0.55", linestyle=(0, (1, 1)),
                    linewidth=1.2, label="predict no change", zorder=1)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("prediction step")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.3)
    if first is not None:
        measure = "squared" if first.error == "squared" else "absolute"
        axes[0, 0].set_ylabel(f"cumulative {measure} error\n(summed over steps and dims)")
    axes[0, -1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, Path(path))


__all__ = ["METRIC_LABELS", "line_style", "metric_label", "plot_free_play", "plot_multistep_error"]
