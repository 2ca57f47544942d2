"""The recipes' Hydra configs hold the paper's settings (Tables S1-S4, S7)."""

from __future__ import annotations

import inspect
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from ceeus_torchrl.planners import ICEMPlanner, icem_settings

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "recipes" / "config")
PLANNER_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(ICEMPlanner.__init__).parameters.items()
    if p.default is not inspect.Parameter.empty
}


def _compose(name: str, overrides: list[str]):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


def _expected_planner(phase: str) -> dict:
    # The recipes compile the planner by default (a speed setting, not the paper's).
    return {**PLANNER_DEFAULTS, **icem_settings(phase), "compile": True}


@pytest.mark.parametrize("env", ["playground", "construction"])
def test_free_play_planner_is_table_s3(env):
    cfg = _compose("cee_us", [f"env={env}"])
    expected = _expected_planner(f"{env}_free_play")
    for key, value in cfg.planner.items():
        assert value == expected[key], (env, key)


@pytest.mark.parametrize(
    "env,task", [("playground", "push"), ("construction", "stack"),
                 ("construction", "multitower"), ("construction", "pick_and_place"),
                 ("construction", "throw"), ("construction", "flip")],
)
def test_zero_shot_planner_is_table_s4(env, task):
    cfg = _compose("zero_shot", [f"env={env}", f"task={task}", "checkpoint=x"])
    expected = _expected_planner(task)
    for key, value in cfg.planner.items():
        assert value == expected[key], (task, key)
    assert cfg.task.env == env


@pytest.mark.parametrize(
    "env,steps,episodes,iterations,hidden,lr,wd",
    [("playground", 200, 10, 250, 64, 1e-4, 5e-5),
     ("construction", 100, 20, 300, 128, 1e-5, 1e-3)],
)
def test_free_play_budget_and_model_are_paper(env, steps, episodes, iterations, hidden, lr, wd):
    cfg = _compose("cee_us", [f"env={env}"])
    assert cfg.env.episode_length * cfg.env.episodes_per_iteration == 2000
    assert (cfg.env.episode_length, cfg.env.iterations) == (steps, iterations)
    assert cfg.env.episodes_per_iteration == episodes
    m = cfg.model
    assert (m.hidden, m.num_layers, m.ensemble_size, m.message_passing_rounds) == (hidden, 2, 5, 1)
    assert (m.train.lr, m.train.weight_decay, m.train.batch_size, m.train.epochs) == (lr, wd, 125, 25)
    assert m.train.adam_eps == 1e-4
    assert cfg.checkpoint_every == 25


def test_mlp_baseline_is_table_s7():
    cfg = _compose("cee_us", ["env=construction", "model=mlp"])
    assert (cfg.model.hidden, cfg.model.num_layers) == (256, 3)
    assert (cfg.model.train.batch_size, cfg.model.train.epochs) == (256, 50)
    cfg = _compose("cee_us", ["env=playground", "model=mlp"])
    assert (cfg.model.hidden, cfg.model.train.batch_size) == (128, 128)


def test_smoke_budget_shrinks_every_loop():
    cfg = _compose("cee_us", ["env=playground", "budget=smoke"])
    assert cfg.env.iterations <= 2 and cfg.env.episode_length <= 10
    assert cfg.planner.num_samples <= 16 and cfg.model.train.epochs <= 2


if __name__ == "__main__":
    pytest.main([__file__])
