"""Multi-step and held-out prediction errors, the free-play figure, and the analyse/plots recipes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib
import pytest
import torch
from helpers import run_here as recipe  # in this process: the recipe, not its launch
from tensordict import TensorDict
from torch import nn

from ceeus_torchrl.metrics import (
    HELDOUT_ERROR_KEYS,
    heldout_state_error,
    multistep_prediction_error,
)

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parents[2]


class ShiftNet(nn.Module):
    """Stands in for an ensemble's ``.module``: member m adds ``shifts[m]`` to every dim.

    Actions are ignored, so the expected errors follow by hand.
    """

    def __init__(self, shifts: list[float], scale: float = 1.0) -> None:
        super().__init__()
        self.ensemble_size, self.static_dim = len(shifts), 0
        self.shifts, self.scale = torch.tensor(shifts), scale

    def forward(self, agent, objects, action):
        s = self.shifts.view(-1, 1)
        return self.scale * agent + s, self.scale * objects + s.unsqueeze(-1)


def episodes(agent: torch.Tensor, objects: torch.Tensor) -> TensorDict:
    """One episode ``[1, T]`` from state trajectories ``[T + 1, ...]`` (states, then next states)."""
    t = agent.shape[0] - 1
    return TensorDict({
        ("agent", "observation"): agent[:-1], ("objects", "observation"): objects[:-1],
        "action": torch.zeros(t, 2),
        ("next", "agent", "observation"): agent[1:], ("next", "objects", "observation"): objects[1:],
    }, [t]).unsqueeze(0)


def static_episode(steps: int = 6) -> TensorDict:
    """Nothing moves: agent [2] and one object [1, 3] stay at zero."""
    return episodes(torch.zeros(steps + 1, 2), torch.zeros(steps + 1, 1, 3))


# ------------------------------------------------------------------ multi-step error
def test_ensemble_mean_against_member_mean_by_hand():
    """Members +1 and -1 around a static truth: the mean is exact, each member is not."""
    net = ShiftNet([1.0, -1.0])
    data = static_episode(4)
    mean = multistep_prediction_error(net, data, horizon=2)
    # Each member drifts t+1 away after t+1 steps; their mean stays at the truth.
    assert mean.cumulative == {"agent": 0.0, "objects": 0.0, "all": 0.0}
    member = multistep_prediction_error(net, data, horizon=2, prediction="per_member")
    # Step 1: error 1 per dim, step 2: 4 per dim; 2 agent dims and 3 object dims.
    assert member.per_step["agent"].tolist() == [2.0, 8.0]
    assert member.per_step["objects"].tolist() == [3.0, 12.0]
    assert member.cumulative["all"] == pytest.approx(25.0)
    absolute = multistep_prediction_error(net, data, horizon=2, prediction="per_member",
                                          error="absolute")
    assert absolute.per_step["all"].tolist() == [5.0, 10.0]


def test_ensemble_mean_differs_from_the_fed_back_mean():
    """Members scale by 2 and 0 (mean 1x), truth 1: rolled-out means drift, fed-back do not."""

    class ScaleNet(ShiftNet):
        def forward(self, agent, objects, action):
            k = torch.tensor([2.0, 0.0]).view(-1, 1)
            return agent * k, objects * k.unsqueeze(-1)

    ones = episodes(torch.ones(4, 2), torch.ones(4, 1, 3))
    net = ScaleNet([0.0, 0.0])
    fed = multistep_prediction_error(net, ones, horizon=3, prediction="fed_back_mean")
    assert fed.cumulative["all"] == 0.0  # the mean of 2x and 0x of 1 is 1, fed back: exact
    rolled = multistep_prediction_error(net, ones, horizon=3)
    # Own trajectories: member 1 gives 2, 4, 8, member 2 gives 0: means 1, 2, 4.
    assert rolled.per_step["agent"].tolist() == [0.0, 2.0, 18.0]


def test_horizon_and_windows():
    data = torch.cat([static_episode(10)] * 3)  # 3 episodes of 10 steps
    r = multistep_prediction_error(ShiftNet([0.0]), data, horizon=4)
    assert r.windows == 3 * 2 and r.per_step["all"].shape == (4,)
    assert multistep_prediction_error(ShiftNet([0.0]), data, horizon=4, stride=1).windows == 3 * 7
    with pytest.raises(ValueError, match="fewer than horizon"):
        multistep_prediction_error(ShiftNet([0.0]), data, horizon=11)


def test_no_change_baseline_is_zero_for_a_static_trajectory_and_grows_with_motion():
    r = multistep_prediction_error(ShiftNet([0.5]), static_episode(), horizon=3)
    assert r.baseline_cumulative == {"agent": 0.0, "objects": 0.0, "all": 0.0}
    moving = episodes(torch.arange(7.0)[:, None].expand(-1, 2), torch.zeros(7, 1, 3))
    base = multistep_prediction_error(ShiftNet([0.0]), moving, horizon=3).baseline_per_step
    # The agent moves 1 per step in both dims: (t + 1)^2 per dim, averaged over 2 windows.
    assert base["agent"].tolist() == [2.0, 8.0, 18.0] and base["objects"].tolist() == [0.0] * 3


def test_real_gnn_zero_weights_equal_the_no_change_baseline():
    from ceeus_torchrl.metrics import directed_random_episodes
    from ceeus_torchrl.models import GNNEnsemble

    data = directed_random_episodes(1, seed=3, max_episode_steps=20)
    model = GNNEnsemble(agent_dim=4, object_dim=6, action_dim=2, static_dim=3, hidden=8)
    with torch.no_grad():
        for p in model.module.parameters():
            p.zero_()
    r = multistep_prediction_error(model, data, horizon=10)
    for part in ("agent", "objects", "all"):
        assert r.cumulative[part] == pytest.approx(r.baseline_cumulative[part], rel=1e-5)
    assert json.loads(json.dumps(r.as_dict()))["windows"] == 2


# ------------------------------------------------------------------ held-out state error
def test_heldout_state_error_is_in_raw_units():
    """Scaling the data by 10 scales the MSE by 100 (a normalised loss would not change)."""
    torch.manual_seed(0)
    agent, objects = torch.randn(9, 2), torch.randn(9, 2, 3)
    data = episodes(agent, objects)
    net = ShiftNet([0.0, 0.0], scale=0.5)  # predicts half the state: error = (0.5 x - x')^2
    err = heldout_state_error(net, data)
    assert set(err) == set(HELDOUT_ERROR_KEYS)
    expected = (0.5 * agent[:-1] - agent[1:]).square().mean().item()
    assert err["heldout/error_agent"] == pytest.approx(expected, rel=1e-5)
    scaled = heldout_state_error(net, episodes(10 * agent, 10 * objects))
    for key in HELDOUT_ERROR_KEYS:
        assert scaled[key] == pytest.approx(100 * err[key], rel=1e-5)
    flat = heldout_state_error(net, data.reshape(-1))  # flat transitions too
    assert flat == pytest.approx(err)
    # The ensemble mean: members +1 and -1 on a static truth are exact on average.
    assert heldout_state_error(ShiftNet([1.0, -1.0]), static_episode()) == {
        "heldout/error_agent": 0.0, "heldout/error_objects": 0.0}


# ------------------------------------------------------------------ plots
def history(n: int, one: float, seed_offset: float = 0.0) -> list[dict]:
    return [{"iteration": i, "interaction/rel_one_object_time": one + seed_offset,
             "interaction/rel_two_objects_time": 0.0, "interaction/rel_wall_time": 0.0,
             "train/loss": 1.0 / (i + 1), "heldout/loss": 2.0 / (i + 1),
             "heldout/error_agent": 0.1, "heldout/error_objects": 0.05,
             "time/planning": 3.0, "time/simulation": 1.0, "time/training": 2.0,
             "weights_fingerprint": 123} for i in range(n)]


def _figure_axes(monkeypatch):
    """Capture the figure plot_free_play draws (before it is closed)."""
    import matplotlib.pyplot as plt

    from ceeus_torchrl.analysis import plots

    captured = {}
    real_save = plots._save

    def save(fig, path):
        captured["axes"] = fig.axes
        captured["title"] = fig._suptitle.get_text() if fig._suptitle else ""
        return real_save(fig, path)

    monkeypatch.setattr(plots, "_save", save)
    return plots, captured, plt


def test_free_play_plot_has_human_labels_and_fraction_limits(tmp_path, monkeypatch):
    plots, captured, _ = _figure_axes(monkeypatch)
    out = plots.plot_free_play(history(3, 0.2), tmp_path / "f.png", "run")
    assert out.stat().st_size > 5000
    titles = [ax.get_title(loc="left") for ax in captured["axes"]]
    assert titles == ["interaction", "losses (normalised)", "held-out state error (raw units)",
                      "time per iteration"]
    interaction = captured["axes"][0]
    labels = [t.get_text() for t in interaction.get_legend().get_texts()]
    assert labels == ["1 object moved", "2 objects moved", "agent at a wall"]
    assert interaction.get_ylim() == (0.0, 1.0)
    # Identical lines (two at 0) differ in marker and width, so neither hides the other.
    lines = interaction.get_lines()
    assert len({line.get_marker() for line in lines}) == 3
    assert lines[1].get_linewidth() > lines[2].get_linewidth()
    ticks = captured["axes"][-1].get_xticks()
    assert all(float(t).is_integer() for t in ticks)
    legend = captured["axes"][-1].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["planning", "simulation", "training"]


def test_free_play_plot_groups_seeds_into_a_method_with_spread(tmp_path, monkeypatch):
    plots, captured, _ = _figure_axes(monkeypatch)
    histories = {"CEE-US": [history(3, 0.2), history(3, 0.2, 0.2)], "MLP + iCEM": [history(2, 0.1)]}
    plots.plot_free_play(histories, tmp_path / "f.png", "two methods")
    ax = captured["axes"][0]
    cee_us = next(line for line in ax.get_lines() if line.get_label() == "1 object moved, CEE-US")
    assert cee_us.get_ydata().tolist() == pytest.approx([0.3] * 3)  # the seeds' mean
    assert list(cee_us.get_xdata()) == [1, 2, 3]  # iterations counted from 1
    band = ax.collections[0].get_paths()[0].vertices[:, 1]  # min-max across the seeds
    assert band.min() == pytest.approx(0.2) and band.max() == pytest.approx(0.4)
    styles = {line.get_label().split(", ")[-1]: line.get_linestyle() for line in ax.get_lines()}
    assert styles["CEE-US"] != styles["MLP + iCEM"]
    assert "min-max" in captured["title"] and "CEE-US: 2 seeds" in captured["title"]


def test_metric_labels_cover_the_interaction_metrics():
    from ceeus_torchrl.analysis.plots import METRIC_LABELS
    from ceeus_torchrl.metrics import (
        construction_interaction_metrics,
        playground_interaction_metrics,
    )

    obj = torch.zeros(2, 4, 12)
    td = TensorDict({("objects", "observation"): obj, ("next", "objects", "observation"): obj,
                     ("agent", "observation"): torch.zeros(2, 4)}, [2])
    names = set(construction_interaction_metrics(td))
    td6 = td.clone().set(("objects", "observation"), obj[..., :6])
    td6.set(("next", "objects", "observation"), obj[..., :6])
    names |= set(playground_interaction_metrics(td6))
    assert {f"interaction/{n}" for n in names} <= set(METRIC_LABELS)


def test_multistep_plot(tmp_path):
    from ceeus_torchrl.analysis.plots import plot_multistep_error

    data = torch.cat([static_episode(10)] * 2)
    results = {"A": multistep_prediction_error(ShiftNet([0.1]), data, horizon=5),
               "B": multistep_prediction_error(ShiftNet([0.2]), data, horizon=5)}
    assert plot_multistep_error(results, tmp_path / "m.png").stat().st_size > 5000


# ------------------------------------------------------------------ recipes
@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory) -> list[Path]:
    """A tiny PLAYGROUND free play (seconds) and a copy of it: two runs of one method."""
    import shutil

    parent = tmp_path_factory.mktemp("free_play")
    run = parent / "seed0"
    recipe("cee_us.py", "env=playground", "budget=smoke", "num_threads=1", "model.hidden=16",
           f"output_dir={run}")
    shutil.copytree(run, parent / "seed1", ignore=shutil.ignore_patterns("buffer_storage"))
    return [run, parent / "seed1"]


@pytest.mark.slow
def test_analyse_recipe_end_to_end(tiny_runs, tmp_path):
    out = tmp_path / "analyse"
    proc = recipe("analyse.py", f"checkpoints=[pretrained:playground,{tiny_runs[0]}]",
                  "labels=[shipped,tiny]", "budget=smoke", f"output_dir={out}")
    assert "no change" in proc.stdout
    result = json.loads((out / "multistep_error.json").read_text())
    assert result["settings"]["horizon"] == 10 and result["settings"]["episodes"] == 2
    assert [r["label"] for r in result["results"]] == ["shipped", "tiny"]
    for row in result["results"]:
        assert len(row["per_step"]["all"]) == 10
        assert math.isfinite(row["cumulative"]["all"])
        assert set(row["heldout_state_error"]) == {"heldout/error_agent", "heldout/error_objects"}
    assert (out / "multistep_error.png").stat().st_size > 5000


@pytest.mark.slow
def test_analyse_recipe_refuses_checkpoints_of_two_envs(tmp_path):
    from ceeus_torchrl.models import GNNEnsemble, save_world_model

    other = tmp_path / "construction.pt"
    save_world_model(other, GNNEnsemble.preset("construction"), extra={"env": "construction"})
    out = tmp_path / "analyse"
    proc = recipe("analyse.py", f"checkpoints=[pretrained:playground,{other}]", "budget=smoke",
                  f"output_dir={out}", check=False)
    assert proc.returncode == 1
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    assert lines[-1].startswith("config error: checkpoints: all checkpoints must be of one env")
    assert "playground" in lines[-1] and "construction" in lines[-1]
    assert not out.exists()


@pytest.mark.slow
def test_plots_recipe_groups_the_seeds_of_a_method(tiny_runs, tmp_path):
    out = tmp_path / "plots"
    proc = recipe("plots.py", f"runs=[{tiny_runs[0]},{tiny_runs[1]}]", f"output_dir={out}")
    assert (out / "free_play.png").stat().st_size > 5000
    summary = json.loads((out / "free_play.json").read_text())
    assert list(summary["methods"]) == ["CEE-US"]  # one env: named in the title only
    assert [r["source"] for r in summary["methods"]["CEE-US"]] == ["resume"] * 2
    assert "2 run(s)" in proc.stdout


@pytest.mark.slow
def test_plots_recipe_reads_the_csv_logs_without_a_resume_state(tiny_runs, tmp_path):
    import plots as plots_recipe  # recipes/ is on the path (tests/helpers.py)
    from_state = plots_recipe.state_history(tiny_runs[0])
    from_csv = plots_recipe.csv_history(tiny_runs[0])
    assert [h["iteration"] for h in from_state] == [h["iteration"] for h in from_csv] == [0, 1]
    for key in ("interaction/rel_one_object_time", "train/loss", "time/planning"):
        assert from_csv[1][key] == pytest.approx(from_state[1][key], rel=1e-6)
    history, source = plots_recipe.run_history(tiny_runs[0])
    assert source == "resume" and len(history) == 2
