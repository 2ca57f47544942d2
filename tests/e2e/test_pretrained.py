"""The world models shipped in the package load by name and play zero-shot."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import run_here

from ceeus_torchrl.models import (
    GNNEnsemble,
    checkpoint_path,
    load_world_model,
    pretrained_names,
)


def test_pretrained_playground_loads_by_name():
    assert "playground" in pretrained_names()
    model = load_world_model("pretrained:playground", env="playground", num_objects=6)
    assert isinstance(model, GNNEnsemble)
    extra = model.checkpoint_extra
    assert extra["env"] == "playground" and extra["iteration"] >= 1
    # Small enough to ship: a few MB at most, no replay buffer.
    assert checkpoint_path("pretrained:playground").stat().st_size < 5 * 2**20


@pytest.mark.parametrize("name", pretrained_names())
def test_every_shipped_model_loads_by_name_for_the_env_it_names(name: str):
    """``ENV`` or ``ENV-scripted`` (a model of scripted data, docs/pretrained.md)."""
    env, _, source = name.partition("-")
    assert source in ("", "scripted"), name
    model = load_world_model(f"pretrained:{name}", env=env)
    assert model.checkpoint_extra["env"] == env
    assert checkpoint_path(f"pretrained:{name}").stat().st_size < 5 * 2**20


def test_the_scripted_data_models_are_shipped():
    assert {"playground-scripted", "construction-scripted", "robodesk-scripted"} <= set(pretrained_names())


def test_unknown_pretrained_name_lists_the_shipped_ones():
    with pytest.raises(ValueError, match="no pretrained model 'nope'; shipped: .*playground"):
        checkpoint_path("pretrained:nope")
    with pytest.raises(ValueError, match="playground.pt holds a model trained in 'playground'"):
        load_world_model("pretrained:playground", env="construction")


@pytest.mark.slow
def test_zero_shot_runs_the_pretrained_model(tmp_path: Path):
    # The README's command, shortened (a tiny planner, two short episodes).
    run_here("zero_shot.py", "env=playground", "task=push", "checkpoint=pretrained:playground",
             "episodes=2", "task.episode_length=8", "planner_options.compile=false",
             "planner.num_samples=8", "planner.num_elites=2", "planner.iterations=1",
             f"output_dir={tmp_path}", threads=1)
    result = json.loads((tmp_path / "results.json").read_text())
    assert result["model"] == "GNNEnsemble" and result["episodes"] == 2
    assert result["checkpoint"].endswith("pretrained/playground.pt")
    assert (result["reward_form"], result["success_form"]) == ("original", "original")
