"""evaluate.py's figures: whole free-play iterations on x, shares of steps from 0 on y."""

from __future__ import annotations

import matplotlib
import pytest

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402

from ceeus_torchrl import evaluation  # noqa: E402


@pytest.fixture
def saved_axes(monkeypatch):
    """The axes of each figure the plot functions save (instead of a file)."""
    seen = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: seen.append(fig.axes))
    return seen


def _ticks(ax) -> list[float]:
    low, high = ax.get_xlim()
    return [t for t in ax.get_xticks() if low <= t <= high]


def test_success_curves_of_one_iteration_have_one_whole_tick(saved_axes, tmp_path):
    rows = [{"method": "CEE-US", "iteration": 2, "task": "push", "num_objects": 4,
             "run": "r", "score": s} for s in (0.0, 1.0)]
    evaluation.plot_curves(evaluation.summarise(rows), tmp_path / "c.png")
    (ax,) = saved_axes[0]
    assert _ticks(ax) == [2.0]


def test_interaction_axes_are_whole_iterations_and_fractions_from_zero(saved_axes, tmp_path):
    summary = {"CEE-US": {"rel_air_time": {"curve": [(1, 0.02), (2, 0.05), (3, 0.04)]}}}
    evaluation.plot_interaction(summary, tmp_path / "i.png")
    (ax,) = saved_axes[0]
    assert all(t == int(t) for t in _ticks(ax))
    low, high = ax.get_ylim()
    assert low == 0.0 and 0.05 <= high <= 0.06
