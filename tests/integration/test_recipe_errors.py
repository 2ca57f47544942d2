"""The recipes' start-up checks, in this process: a bad setting stops the recipe with one
line naming it, before anything is written (the command-line form of the same errors is
checked by tests/e2e)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import run_in_process, start_in_process


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> Path:
    """One small PLAYGROUND free play with checkpoints of iterations 1 to 3."""
    run_dir = tmp_path_factory.mktemp("free_play") / "run"
    assert run_in_process(run_dir, "heldout_episodes=0") is None
    return run_dir


@pytest.mark.parametrize("overrides, message", [
    (["tasks=[stack]"], "unknown playground task 'stack'; known: free_play, push"),
    (["tasks=[push:x]"], "the object count after ':' must be a number"),
    (["tasks=[push:99]"], "the object count must be in 1..8"),
    (["tasks=[push]", "iterations=[7]"], "no checkpoint of iteration(s) [7]"),
    (["tasks=[push]", "forms=mine"], "forms"),
    (["tasks=[push]", "planner.init_std=0"], "init_std must be > 0"),
])
def test_bad_evaluation_settings_fail_in_one_line(smoke_run: Path, tmp_path: Path,
                                                  overrides: list[str], message: str):
    out = start_in_process("evaluate.py", f"runs=[{smoke_run}]", f"output_dir={tmp_path / 'ev'}",
                           *overrides)
    assert isinstance(out, str) and "\n" not in out and message in out, out
    assert not (tmp_path / "ev" / "episodes.jsonl").exists()



@pytest.mark.parametrize("script, overrides, message", [
    ("evaluate.py", ["runs=[ground_truth]", "tasks=[push]"], "name their env with env="),
    ("evaluate.py", ["runs=[ground_truth]", "env=moon", "tasks=[push]"], "EvaluateConfig.env"),
    ("zero_shot.py", ["task=push", "model=ground_truth", "checkpoint=pretrained:playground"],
     "checkpoint must be unset with model=ground_truth"),
    ("zero_shot.py", ["task=push"], "(checkpoint=RUN_DIR, a checkpoint file or pretrained:NAME) or model=ground_truth"),
    ("zero_shot.py", ["task=push", "model=ground_truth", "planner.matmul_dtype=bfloat16"],
     "float32 with model=ground_truth"),
])
def test_bad_simulator_settings_fail_in_one_line(tmp_path: Path, script: str,
                                                 overrides: list[str], message: str):
    out = start_in_process(script, f"output_dir={tmp_path / 'out'}", *overrides)
    assert isinstance(out, str) and "\n" not in out and message in out, out
    assert not (tmp_path / "out").exists()
