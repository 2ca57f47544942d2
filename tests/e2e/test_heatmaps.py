"""Uncertainty heatmaps (Figs. 3, S4, S5): the grid, the reduction, chunking, the recipe."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import torch
from helpers import run_here
from tensordict import TensorDict

from ceeus_torchrl.analysis.heatmap_figures import (
    heatmap_for_free_play,
    plot_heatmap,
    plot_heatmap_panel,
)
from ceeus_torchrl.analysis.heatmaps import (
    disagreement_heatmap,
    heatmap_actions,
    make_heatmap_env,
    recorded_state,
)
from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC
from ceeus_torchrl.models import (
    EnsembleTrainer,
    GNNEnsemble,
    MLPEnsemble,
    save_world_model,
)
from ceeus_torchrl.rewards import EnsembleDisagreementReward


@pytest.fixture(scope="module")
def playground():
    env = make_heatmap_env("playground", seed=0)
    yield env, recorded_state(env)
    env.close()


def _tiny(env: str = "playground", seed: int = 0, **kw) -> GNNEnsemble:
    torch.manual_seed(seed)
    return GNNEnsemble.preset(env, hidden=8, ensemble_size=3, **kw)


def _masks(result, objects_xy):
    """Cells just outside the objects, and free cells far from objects and walls."""
    x, y = np.meshgrid(result.x_centres, result.y_centres)
    d = np.min(np.hypot(x[..., None] - objects_xy[:, 0], y[..., None] - objects_xy[:, 1]), -1)
    wall = 1.9 - np.maximum(abs(x), abs(y))
    return (d > 0.1) & (d < 0.35), (d > 0.8) & (wall > 0.5)


def test_disagreement_rises_near_objects_the_agent_pushed(playground):
    """The Done-when check: trained on pushes, the ensemble is least sure next to objects.

    A small GNN ensemble is trained on PLAYGROUND episodes of the directed
    random policy (it drives to objects and pushes them). In its heatmap the
    cells just outside the objects must be clearly above the free space far
    from objects and walls, and an untrained ensemble of the same shape must
    not show it (so the geometry of the grid alone does not make it true).
    """
    from ceeus_torchrl.metrics.eval_data import directed_random_episodes

    env, state = playground
    data = directed_random_episodes(8, seed=1, max_episode_steps=150).reshape(-1)
    torch.manual_seed(1)  # both inits seeded: the result does not depend on the tests before it
    untrained = GNNEnsemble.preset("playground", hidden=32)
    torch.manual_seed(0)
    model = GNNEnsemble.preset("playground", hidden=32)
    EnsembleTrainer(model, lr=3e-3, epochs=60, batch_size=125, seed=0).fit(data)
    xy = state[OBJECTS_OBS][:, :2].numpy()
    ratios = {}
    for name, m in (("trained", model), ("untrained", untrained)):
        result = disagreement_heatmap(m, state, env=env, bin_size=0.05)
        near, free = _masks(result, xy)
        assert near.sum() > 50 and free.sum() > 200
        ratios[name] = result.values[near].mean() / result.values[free].mean()
    # Measured: 1.61 trained, 0.98 untrained.
    assert ratios["trained"] > 1.3, ratios
    assert ratios["untrained"] < 1.1, ratios


def test_grid_follows_bin_extent_and_centre(playground):
    env, state = playground
    model = _tiny()
    r = disagreement_heatmap(model, state, env=env, bin_size=0.5)
    assert r.values.shape == (8, 8) and r.extent == (-2.0, 2.0, -2.0, 2.0) and r.bin_size == 0.5
    assert r.num_actions == 8 and r.walls == pytest.approx(1.9)
    assert [o.label for o in r.objects] == ["cube", "cube_light", "cylinder", "pyramid"]
    r = disagreement_heatmap(model, state, env=env, bin_size=0.25, half_extent=1.0, center=(0.5, 0.0))
    assert r.values.shape == (8, 8) and r.extent == (-0.5, 1.5, -1.0, 1.0)
    np.testing.assert_allclose(r.x_centres[:2], [-0.375, -0.125])
    # The default is the paper's r/10 with r read off the env (0.1).
    assert disagreement_heatmap(model, state, env=env, half_extent=0.02).bin_size == pytest.approx(0.01)


def test_cell_value_is_the_mean_reward_over_the_unit_actions(playground):
    """One cell by hand: agent placed there at rest, the 8 unit actions, Eq. 6, the mean."""
    env, state = playground
    model = _tiny()
    moving = state.clone()
    moving[AGENT_OBS][2:] = torch.tensor([0.7, -0.3])  # a recorded velocity, zeroed by default
    r = disagreement_heatmap(model, moving, env=env, bin_size=1.0)
    i, j = 2, 1  # the cell centred at (-0.5, 0.5)
    assert (r.x_centres[j], r.y_centres[i]) == (-0.5, 0.5)
    actions = heatmap_actions("playground", 8, 2)
    assert torch.allclose(actions.norm(dim=-1), torch.ones(8))
    agent = torch.tensor([-0.5, 0.5, 0.0, 0.0]).expand(8, 3, 4)
    with torch.no_grad():
        nxt_a, nxt_o = model.module(agent, state[OBJECTS_OBS].expand(8, 3, 4, 6),
                                    state[OBJECTS_STATIC].expand(8, 4, 3), actions)
    reward = EnsembleDisagreementReward()(TensorDict({AGENT_OBS: nxt_a, OBJECTS_OBS: nxt_o}, [8]))
    per_action = reward["reward"].squeeze(-1)
    assert r.values[i, j] == pytest.approx(per_action.mean().item(), rel=1e-5)
    assert r.values[i, j] != pytest.approx(per_action[:4].mean().item(), rel=1e-3)
    top = disagreement_heatmap(model, moving, env=env, bin_size=1.0, reduction="max")
    assert top.values[i, j] == pytest.approx(per_action.max().item(), rel=1e-5)
    # The action count is used, and the recorded velocity only when asked for.
    four = disagreement_heatmap(model, moving, env=env, bin_size=1.0, num_actions=4)
    assert four.num_actions == 4 and not np.allclose(four.values, r.values)
    kept = disagreement_heatmap(model, moving, env=env, bin_size=1.0, velocity="recorded")
    assert not np.allclose(kept.values, r.values)


def test_chunking_does_not_change_values(playground):
    env, state = playground
    model = _tiny()
    whole = disagreement_heatmap(model, state, env=env, bin_size=0.4, chunk_size=10**6)
    chunked = disagreement_heatmap(model, state, env=env, bin_size=0.4, chunk_size=7)
    np.testing.assert_allclose(chunked.values, whole.values, rtol=1e-6, atol=1e-8)


def test_mlp_model_and_figures(playground, tmp_path):
    env, state = playground
    torch.manual_seed(0)
    mlp = MLPEnsemble.preset("playground", num_objects=4, hidden=8, ensemble_size=3)
    a = disagreement_heatmap(mlp, state, env=env, bin_size=0.5)
    b = disagreement_heatmap(_tiny(), state, env=env, bin_size=0.5)
    assert a.values.shape == b.values.shape and np.isfinite(a.values).all()
    assert plot_heatmap(a, tmp_path / "a.png", title="MLP").stat().st_size > 1000
    for shared in (True, False):
        out = plot_heatmap_panel([a, b], ["MLP", "GNN"], tmp_path / f"p{shared}.png",
                                 shared_scale=shared)
        assert out.stat().st_size > 1000
    with pytest.raises(ValueError, match="one label per heatmap"):
        plot_heatmap_panel([a, b], ["MLP"], tmp_path / "bad.png")


def test_construction_heatmap_on_a_tiny_grid():
    env = make_heatmap_env("construction", seed=0, num_blocks=2)
    state = recorded_state(env)
    model = _tiny("construction")
    r = disagreement_heatmap(model, state, env=env, bin_size=0.2, num_actions=5, seed=3)
    gx, gy, gz = state[AGENT_OBS][:3].tolist()
    assert r.values.shape == (4, 4) and r.num_actions == 5 and r.height == pytest.approx(gz)
    np.testing.assert_allclose(r.extent, (gx - 0.4, gx + 0.4, gy - 0.4, gy + 0.4), atol=1e-6)
    assert len(r.objects) == 2 and r.objects[0].size == pytest.approx(0.025)
    again = disagreement_heatmap(model, state, env=env, bin_size=0.2, num_actions=5, seed=3)
    np.testing.assert_array_equal(again.values, r.values)  # seeded random actions
    other = disagreement_heatmap(model, state, env=env, bin_size=0.2, num_actions=5, seed=4)
    assert not np.allclose(other.values, r.values)
    env.close()


def test_free_play_hook_writes_png_and_summary(tmp_path):
    model = _tiny()
    before = torch.random.get_rng_state()
    result = heatmap_for_free_play(model, "playground", tmp_path / "h" / "iter_0003.png",
                                   seed=2, env_kwargs={"objects": ["cube", "cylinder"]},
                                   bin_size=0.5, title="iteration 3")
    assert torch.equal(torch.random.get_rng_state(), before)  # no global RNG drawn
    assert (tmp_path / "h" / "iter_0003.png").is_file()
    summary = json.loads((tmp_path / "h" / "iter_0003.json").read_text())
    assert summary["shape"] == [8, 8] and summary["max"] == pytest.approx(result.values.max())
    assert len(result.objects) == 2


def _recipe(*overrides: str) -> subprocess.CompletedProcess:
    return run_here("heatmaps.py", *overrides, check=False)


def test_recipe_smoke_writes_pngs_and_json(tmp_path):
    # A free-play run directory of two tiny checkpoints, beside the shipped model.
    run = tmp_path / "run"
    for iteration in (1, 2):
        save_world_model(run / "checkpoints" / f"model_iter_{iteration:04d}.pt", _tiny(seed=iteration),
                         extra={"env": "playground", "iteration": iteration})
    (run / "config.yaml").write_text("env:\n  name: playground\n  objects: [cube, cylinder]\n")
    out = tmp_path / "out"
    proc = _recipe(f"checkpoints=[pretrained:playground,{run}]", "iterations=[2]",
                   "budget=smoke", f"output_dir={out}")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "heatmaps.json").read_text())
    assert summary["env"] == "playground" and summary["budget"] == "smoke"
    assert summary["env_kwargs"] == {"objects": ["cube", "cylinder"]}
    rows = summary["heatmaps"]
    assert [r["label"] for r in rows] == ["pretrained:playground", "run iteration 2"]
    assert all(r["shape"] == [16, 16] and r["num_actions"] == 2 for r in rows)
    for r in rows:
        assert (out / r["png"]).is_file() and r["min"] <= r["mean"] <= r["max"]
    assert (out / "heatmaps_panel.png").is_file() and (out / "config.yaml").is_file()


def test_recipe_errors_are_one_line(tmp_path):
    save_world_model(tmp_path / "c.pt", _tiny("construction"), extra={"env": "construction"})
    proc = _recipe(f"checkpoints=[pretrained:playground,{tmp_path / 'c.pt'}]", "budget=smoke",
                   f"output_dir={tmp_path / 'o1'}")
    assert proc.returncode == 1 and "must all be of one env" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    proc = _recipe(f"checkpoints=[{tmp_path / 'missing.pt'}]", f"output_dir={tmp_path / 'o2'}")
    assert proc.returncode == 1 and "missing.pt does not exist" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def test_compiled_heatmap_equals_the_eager_one(playground):
    """compile=True pads the last chunk to the others' size; the values stay those of eager code."""
    env, state = playground
    model = GNNEnsemble.preset("playground", hidden=8, ensemble_size=3)
    # 8 x 8 cells x 8 actions = 512 pairs: chunks of 24 leave a partial last one (8 pairs).
    eager = disagreement_heatmap(model, state, env=env, bin_size=0.5, chunk_size=24)
    compiled = disagreement_heatmap(model, state, env=env, bin_size=0.5, chunk_size=24, compile=True)
    assert eager.values.shape == (8, 8)
    np.testing.assert_allclose(compiled.values, eager.values, rtol=1e-5)

