"""Zero-shot results as the paper reports them: success per method, iteration and task
(Tables S5/S6), success curves (Fig. S10), and the free-play interaction metrics beside them."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ceeus_torchrl.evaluation.episodes import mean_stderr


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Success per method, free-play iteration and task: mean ± s.e. across seeds.

    Episodes are pooled within a run (seed); the standard error is over the
    runs' means when a method has two runs or more, else over the single
    run's episodes (``stderr_over`` says which).
    """
    per_run: dict[tuple, list[float]] = defaultdict(list)
    for r in rows:
        per_run[(r["method"], r["iteration"], r["task"], r["num_objects"], r["run"])].append(r["score"])
    grouped: dict[tuple, dict[str, list[float]]] = defaultdict(dict)
    for (method, iteration, task, n, run), scores in per_run.items():
        grouped[(method, iteration, task, n)][run] = scores
    entries = []
    for (method, iteration, task, n), runs in sorted(grouped.items(), key=lambda kv: str(kv[0])):
        means = [sum(s) / len(s) for s in runs.values()]
        if len(runs) > 1:
            mean, err = mean_stderr(means)
            over = "seeds"
        else:
            mean, err = mean_stderr(next(iter(runs.values())))
            over = "episodes"
        entries.append({
            "method": method, "iteration": iteration, "task": task, "num_objects": n,
            "success_mean": mean, "success_stderr": err, "stderr_over": over,
            "seeds": len(runs), "episodes": sum(len(s) for s in runs.values()),
            "per_seed": {run: sum(s) / len(s) for run, s in runs.items()},
        })
    return {"entries": entries}


def final_entries(summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Each method's entry at its last evaluated free-play iteration, per task."""
    last: dict[tuple, dict[str, Any]] = {}
    for e in summary["entries"]:
        k = (e["method"], e["task"], e["num_objects"])
        if k not in last or (e["iteration"] or 0) > (last[k]["iteration"] or 0):
            last[k] = e
    return list(last.values())


COUNTING_RULES = {
    "total": "a pick & place count (a full tower) counts when it occurs on more than 5 steps "
             "in all, as the original's evaluation counts (counting=total)",
    "consecutive": "a pick & place count (a full tower) counts when it holds on more than 5 "
                   "consecutive steps (counting=consecutive)",
}
"""How the tables say which counting rule scored the episodes."""


def markdown_table(summary: Mapping[str, Any], counting: str = "total") -> str:
    """A Table S5/S6 layout: a row per task and object count, a column per method;
    its note says the ``counting`` rule the episodes were scored with."""
    final = final_entries(summary)
    methods = sorted({e["method"] for e in final})
    rows = sorted({(e["task"], e["num_objects"]) for e in final})
    cell = {(e["method"], e["task"], e["num_objects"]): e for e in final}
    lines = ["| task | objects | " + " | ".join(methods) + " |",
             "|---|---|" + "---|" * len(methods)]
    for task, n in rows:
        cells = []
        for m in methods:
            e = cell.get((m, task, n))
            if e is None:
                cells.append("–")
                continue
            mark = "" if e["stderr_over"] == "seeds" else "†"
            at = "" if e["iteration"] is None else f", it. {e['iteration']}"
            cells.append(f"{e['success_mean']:.3f} ± {e['success_stderr']:.3f}{mark} "
                         f"({e['seeds']} × {e['episodes'] // e['seeds']} ep.{at})")
        lines.append(f"| {task} | {n} | " + " | ".join(cells) + " |")
    lines += ["", "Success rate, mean ± standard error across seeds (free-play runs), episodes "
              "pooled within a seed; (seeds × episodes per seed, free-play iteration of the "
              "checkpoint). † one seed: the standard error is over its episodes. Scoring: "
              f"{COUNTING_RULES[counting]}."]
    return "\n".join(lines) + "\n"


def _line_style(k: int) -> dict[str, Any]:
    """The k-th method's line: its own dash and marker, so identical curves stay visible."""
    dashes, markers = ("-", "--", ":", "-."), ("o", "s", "^", "D")
    return {"linestyle": dashes[k % 4], "marker": markers[k % 4], "markersize": 8 - 1.5 * (k % 4),
            "markerfacecolor": "none" if k % 2 else None}


def _iteration_axis(ax, iterations: Sequence[int],
                    fractions: Sequence[float] | None = None) -> None:
    """Whole free-play iterations on the x axis (each one when there are few);
    ``fractions``: a y axis from 0 to just above their largest value (at most 1)."""
    from matplotlib.ticker import MaxNLocator

    shown = sorted(set(iterations))
    if 0 < len(shown) <= 8:
        ax.set_xticks(shown)
        if len(shown) == 1:
            ax.set_xlim(shown[0] - 1, shown[0] + 1)
    else:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if fractions is not None:
        ax.set_ylim(0.0, min(1.0, 1.1 * max(fractions, default=0.0)) or 1.0)


def plot_curves(summary: Mapping[str, Any], path: Path) -> None:
    """Success against free-play iteration, a panel per task, a line per method (Fig. S10)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = [e for e in summary["entries"] if e["iteration"] is not None]
    panels = sorted({(e["task"], e["num_objects"]) for e in entries})
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.6), squeeze=False)
    for ax, (task, n) in zip(axes[0], panels, strict=True):
        for k, method in enumerate(sorted({e["method"] for e in entries})):
            pts = sorted((e["iteration"], e["success_mean"], e["success_stderr"]) for e in entries
                         if e["method"] == method and e["task"] == task and e["num_objects"] == n)
            if not pts:
                continue
            x, y, err = zip(*pts, strict=True)
            ax.plot(x, y, label=method, **_line_style(k))
            ax.fill_between(x, [a - b for a, b in zip(y, err, strict=True)],
                            [a + b for a, b in zip(y, err, strict=True)], alpha=0.2)
        ax.set(title=f"{task}, {n} objects", xlabel="free-play iteration",
               ylabel="success rate", ylim=(-0.02, 1.02))
        _iteration_axis(ax, [e["iteration"] for e in entries
                             if e["task"] == task and e["num_objects"] == n])
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ------------------------------------------------------------------ free-play metrics
def interaction_history(run_dir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """A free-play run's interaction metrics per iteration (1 = the first), from its CSV logs."""
    folder = Path(run_dir) / "logs" / "scalars" / "interaction"
    history = {}
    for csv in sorted(folder.glob("*.csv")):
        rows = [line.split(",") for line in csv.read_text().splitlines() if line.strip()]
        # The logs count iterations from 0; here 1 is the first, as the checkpoints count.
        history[csv.stem] = [(int(i) + 1, float(v)) for i, v, *_ in rows]
    return history


# Reading order of the interaction metrics, fewest objects first; the more specific
# names are matched first ("more_than_two_objects" also contains "two_objects").
_METRIC_RANKS = (("more_than_two", 2), ("two_or_more", 2), ("one_object", 0), ("two_objects", 1),
                 ("air", 3), ("flip", 4), ("wall", 5))


def _metric_order(metrics) -> list[str]:
    """Known interaction metrics in reading order, others after them."""
    rank = {m: next((r for key, r in _METRIC_RANKS if key in m), len(_METRIC_RANKS))
            for m in metrics}
    return sorted(metrics, key=lambda m: (rank[m], m))


def interaction_summary(runs: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per method and metric: the seeds' mean per iteration and the mean over all iterations."""
    by_method: dict[str, list[dict[str, list[tuple[int, float]]]]] = defaultdict(list)
    for run in runs:
        history = interaction_history(run["run"]) if Path(run["run"]).is_dir() else {}
        if history:
            by_method[run["method"]].append(history)
    out: dict[str, dict[str, Any]] = {}
    for method, histories in by_method.items():
        out[method] = {}
        for metric in sorted(set().union(*histories)):
            per_iteration: dict[int, list[float]] = defaultdict(list)
            for h in histories:
                for i, v in h.get(metric, []):
                    per_iteration[i].append(v)
            curve = [(i, sum(v) / len(v)) for i, v in sorted(per_iteration.items())]
            out[method][metric] = {"curve": curve, "seeds": len(histories),
                                   "mean": sum(v for _, v in curve) / len(curve)}
    return out


def interaction_table(summary: Mapping[str, Mapping[str, Any]]) -> str:
    """A row per method: each interaction metric's mean over the free-play iterations."""
    metrics = _metric_order({m for per in summary.values() for m in per})
    lines = ["| method | seeds | iterations | " + " | ".join(metrics) + " |",
             "|---|---|---|" + "---|" * len(metrics)]
    for method, per in sorted(summary.items()):
        any_metric = next(iter(per.values()))
        lines.append(f"| {method} | {any_metric['seeds']} | {len(any_metric['curve'])} | "
                     + " | ".join(f"{per[m]['mean']:.3f}" if m in per else "–" for m in metrics)
                     + " |")
    lines += ["", "Fraction of free-play steps, mean over iterations and seeds."]
    return "\n".join(lines) + "\n"


def plot_interaction(summary: Mapping[str, Mapping[str, Any]], path: Path) -> None:
    """Interaction metrics against free-play iteration, a panel per metric, a line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = _metric_order({m for per in summary.values() for m in per})
    if not metrics:
        return
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        steps, values = [], []
        for k, (method, per) in enumerate(sorted(summary.items())):
            if metric in per:
                x, y = zip(*per[metric]["curve"], strict=True)
                ax.plot(x, y, label=method, **_line_style(k))
                steps += x
                values += y
        ax.set(title=metric.removeprefix("rel_").replace("_", " "), xlabel="free-play iteration",
               ylabel="fraction of steps")
        _iteration_axis(ax, steps, values)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
