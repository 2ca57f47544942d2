"""The recipes' start-up checks, in this process: a bad setting stops the recipe with one
line naming it, before anything is written (the command-line form of the same errors is
checked by tests/e2e)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import SMALL, run_in_process, start_in_process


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
    ("evaluate.py", ["runs=[ground_truth]", "env=moon", "tasks=[push]"], "env: Invalid value 'moon'"),
    ("zero_shot.py", ["task=push", "model=ground_truth", "checkpoint=pretrained:playground"],
     "checkpoint must be unset with model=ground_truth"),
    ("zero_shot.py", ["task=push"], "(checkpoint=RUN_DIR, a checkpoint file or pretrained:NAME) or model=ground_truth"),
    ("zero_shot.py", ["task=push", "model=ground_truth", "planner_options.matmul_dtype=bfloat16"],
     "float32 with model=ground_truth"),
])
def test_bad_simulator_settings_fail_in_one_line(tmp_path: Path, script: str,
                                                 overrides: list[str], message: str):
    out = start_in_process(script, f"output_dir={tmp_path / 'out'}", *overrides)
    assert isinstance(out, str) and "\n" not in out and message in out, out
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("overrides, named", [
    (["+planner.typo=1"], "planner.typo"),  # Hydra's +key= adds keys even to typed nodes
    (["planner.init_std=abc"], "planner.init_std"),  # refused by OmegaConf while composing
    (["planner.horizon=10"], "planner.horizon"),  # a misspelled key, refused by Hydra
    (["planner.num_elites=500"], "planner.num_elites"),  # ICEMConfig.__post_init__
    (["policy=randm"], "policy"),  # not among the Enum's choices
    (["model.ensemble_size=1"], "model.ensemble_size"),
    (["env.num_envs=3"], "env.num_envs"),  # smoke: 2 episodes per iteration
    (["collector=multisync", "collector.workers=4"], "collector.workers"),
    (["env=playgrond"], "env=playgrond: no such option (did you mean playground?)"),
    (["env=moon"], "env=moon: no such option (options: construction, playground, robodesk)"),
])
def test_bad_free_play_values_fail_in_one_line_before_anything_is_written(
        tmp_path: Path, overrides: list[str], named: str):
    out = start_in_process("cee_us.py", "env=playground", "budget=smoke",
                           f"output_dir={tmp_path / 'bad'}", *overrides)
    assert isinstance(out, str) and out.startswith("config error: ") and "\n" not in out, out
    assert named in out, out
    assert not (tmp_path / "bad").exists()


def test_a_resumed_run_keeps_its_settings(smoke_run: Path):
    args = (*SMALL, "heldout_episodes=0", f"output_dir={smoke_run}")
    # No need to retype the run's overrides: the finished run is simply complete.
    assert start_in_process("cee_us.py", f"output_dir={smoke_run}") is None
    # Re-running the run's own command line (group options included) resumes it too...
    assert start_in_process("cee_us.py", *args) is None
    # ...but a group option that changes the run's settings is refused, naming them.
    out = start_in_process("cee_us.py", *args, "budget=paper")
    assert isinstance(out, str) and "env.episode_length: the run has 10" in out, out
    # Changing a setting of the run is refused, naming it.
    out = start_in_process("cee_us.py", f"output_dir={smoke_run}", "seed=3", "planner.num_samples=8")
    assert isinstance(out, str) and "seed" in out and "planner.num_samples" in out, out
    out = start_in_process("cee_us.py", f"output_dir={smoke_run}", "resume=false")
    assert isinstance(out, str) and "already holds a run" in out, out


def test_a_corrupt_checkpoint_or_resume_state_is_named_in_one_line(tmp_path: Path):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not a checkpoint")
    out = start_in_process("zero_shot.py", "task=push", f"checkpoint={bad}",
                           f"output_dir={tmp_path / 'zs'}")
    assert isinstance(out, str) and "is truncated or corrupt" in out and "\n" not in out, out
    run = tmp_path / "run"
    (run / "resume" / "buffer").mkdir(parents=True)
    (run / "resume" / "state.pt").write_bytes(b"\x00garbage")
    out = start_in_process("cee_us.py", "env=playground", "budget=smoke", f"output_dir={run}")
    assert isinstance(out, str) and "corrupt" in out and "\n" not in out, out


def test_a_run_saved_with_the_planner_options_in_planner_resumes():
    """Runs of earlier versions saved ``planner.compile``/``matmul_dtype`` in ``planner``."""
    from schemas.free_play import saved_free_play_config

    old = {"env": {"name": "playground"}, "model": {"name": "gnn"},
           "planner": {"num_samples": 8, "compile": False, "matmul_dtype": "bfloat16"}}
    new = saved_free_play_config(old)
    assert new["planner"] == {"num_samples": 8}
    assert new["planner_options"] == {"compile": False, "matmul_dtype": "bfloat16"}
    assert new["intrinsic_reward"] == {"name": "disagreement"}


@pytest.mark.parametrize("script, overrides, message", [
    ("cee_us.py", ["planner.horizn=5"], "(did you mean planner.planning_horizon?)"),
    ("cee_us.py", ["+planner.horizn=5"], "(did you mean planner.planning_horizon?)"),
    ("cee_us.py", ["planner.init_std=abc"],
     "planner.init_std: Value 'abc' of type 'str' could not be converted to Float"),
    ("zero_shot.py", ["task=pushh"], "task=pushh: no such option (did you mean push?)"),
    ("evaluate.py", ["runs=[x]", "tasks=[push]", "episodes=abc"],
     "episodes: Value 'abc' of type 'str' could not be converted to Integer"),
    ("evaluate.py", ["runs=[x]", "tasks=[push]", "episode=3"], "(did you mean episodes?)"),
    ("offline_rl.py", ["env=playground", "tasks=[reach_agent]", "dataset=[x]"],
     "(did you mean datasets?)"),
    ("heatmaps.py", ["checkpoints=[x]", "+bins=3"], "bins is not a key of the config"),
])
def test_a_mistyped_command_line_fails_in_one_line_with_a_suggestion(tmp_path: Path, script: str,
                                                                     overrides: list[str],
                                                                     message: str):
    """Hydra's own errors (unknown keys and options, wrong types), in one line naming the key."""
    out = start_in_process(script, f"output_dir={tmp_path / 'out'}", *overrides)
    assert isinstance(out, str) and out.startswith("config error: ") and "\n" not in out, out
    assert message in out, out
    assert not (tmp_path / "out").exists()
