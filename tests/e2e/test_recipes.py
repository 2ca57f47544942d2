"""End-to-end checks of the two recipes with ``budget=smoke`` (run as users run them)."""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import helpers
import pytest
import torch
from helpers import (
    run_here as evaluate,  # no num_threads: evaluate.py has worker_threads
)
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[2]
HAS_GL = os.environ.get("MUJOCO_GL") not in (None, "disable")  # set by conftest
ENV = helpers.ENV


# The recipes run in this process (helpers.run_here) but where the command line itself is
# what a test checks: Hydra's --multirun, exit codes and one-line errors, kills.
run_recipe = functools.partial(helpers.run_here, threads=1)
launch = functools.partial(helpers.run_recipe, threads=1)


def free_play(run_dir: Path, env: str, *extra: str) -> subprocess.CompletedProcess:
    return run_recipe("cee_us.py", f"env={env}", "budget=smoke", f"output_dir={run_dir}", *extra)


def load_state(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def playground_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("pg") / "run"
    free_play(run_dir, "playground", f"video={str(HAS_GL).lower()}")
    return run_dir


@pytest.mark.slow
def test_free_play_playground_writes_run_directory(playground_run: Path):
    run = playground_run
    assert (run / "config.yaml").is_file()
    assert (run / "checkpoints" / "model_latest.pt").is_file()
    assert (run / "checkpoints" / "model_iter_0002.pt").is_file()
    assert (run / "resume" / "state.pt").is_file()
    assert (run / "free_play.png").stat().st_size > 1000
    scalars = run / "logs" / "scalars"
    for name in ("rel_one_object_time", "rel_two_objects_time",
                 "rel_more_than_two_objects_time", "rel_wall_time"):
        rows = (scalars / "interaction" / f"{name}.csv").read_text().splitlines()
        assert [int(r.split(",")[0]) for r in rows] == [0, 1]
    assert (scalars / "train" / "loss.csv").is_file()
    assert (scalars / "heldout" / "loss.csv").is_file()
    if HAS_GL:
        video = next(run.glob("free_play.*"))  # MP4 where TorchRL can write it, else GIF
        assert video.suffix in (".mp4", ".gif") and video.stat().st_size > 1000
    state = load_state(run / "resume" / "state.pt")
    assert state["iteration"] == 2
    assert len(state["history"]) == 2


@pytest.mark.slow
def test_tensorboard_logger_and_multirun(tmp_path: Path):
    pytest.importorskip("tensorboard")
    sweep = tmp_path / "sweep"
    launch("cee_us.py", "--multirun", "env=playground", "budget=smoke", "env.iterations=1",
               "heldout_episodes=0", "logger=tensorboard", "seed=0,1", f"output_dir={sweep}")
    for job in ("0", "1"):
        assert (sweep / job / "config.yaml").is_file()
        assert list((sweep / job / "logs").rglob("events.out.tfevents.*"))
    seeds = {(sweep / job / "config.yaml").read_text().split("seed: ")[1].split()[0]
             for job in ("0", "1")}
    assert seeds == {"0", "1"}


@pytest.mark.slow
def test_zero_shot_push_writes_results(playground_run: Path, tmp_path: Path):
    out = tmp_path / "zs"
    proc = run_recipe("zero_shot.py", "env=playground", "task=push",
                      f"checkpoint={playground_run}", "episodes=2",
                      "task.episode_length=4", "planner.planning_horizon=4",
                      "planner.num_samples=16", "planner.num_elites=4",
                      "num_objects=6", f"output_dir={out}")
    result = json.loads((out / "results.json").read_text())
    assert result["task"] == "push" and result["num_objects"] == 6
    assert result["episode_length"] == 4
    assert result["episodes"] == 2 and len(result["scores"]) == 2
    assert 0.0 <= result["success_mean"] <= 1.0
    assert "| playground | push | 6 |" in (out / "results.md").read_text()
    assert "success" in proc.stdout
    assert proc.stdout.startswith("zero-shot: 2 episode(s) of push (6 objects, 4 steps)")
    assert proc.stdout.splitlines()[0].endswith(str(out))  # where it writes, first


@pytest.mark.slow
def test_free_play_and_zero_shot_construction(tmp_path: Path):
    run = tmp_path / "run"
    free_play(run, "construction", "planner.profile=paper")
    rows = (run / "logs" / "scalars" / "interaction" / "rel_air_time.csv").read_text()
    assert len(rows.splitlines()) == 2
    # config.yaml and the resume state hold the planner that ran (D4: the paper's 0.5, not
    # the default original 0.8), and so does a resumed run of the same command line.
    assert "init_std: 0.5" in (run / "config.yaml").read_text()
    assert "profile: paper" in (run / "config.yaml").read_text()
    assert load_state(run / "resume" / "state.pt")["config"]["planner"]["init_std"] == 0.5
    free_play(run, "construction", "planner.profile=paper")
    assert "init_std: 0.5" in (run / "config.yaml").read_text()
    out = tmp_path / "zs"
    run_recipe("zero_shot.py", "env=construction", "task=stack", f"checkpoint={run}",
               "episodes=1", "task.episode_length=3", "planner.planning_horizon=3",
               "planner.num_samples=8", "planner.num_elites=2", f"output_dir={out}")
    result = json.loads((out / "results.json").read_text())
    assert result["task"] == "stack" and result["num_objects"] == 2
    # a playground task on a construction model is refused
    proc = run_recipe("zero_shot.py", "env=playground", "task=push", f"checkpoint={run}",
                      "episodes=1", f"output_dir={tmp_path / 'zs2'}", check=False)
    assert proc.returncode != 0 and "trained in 'construction'" in proc.stderr


@pytest.mark.slow
def test_free_play_and_zero_shot_robodesk(tmp_path: Path):
    run = tmp_path / "run"
    free_play(run, "robodesk", "env.episode_length=6")
    scalars = run / "logs" / "scalars" / "interaction"
    for kind in ("drawer", "slide", "button", "ball", "upright_block", "flat_block"):
        assert len((scalars / f"rel_{kind}_time.csv").read_text().splitlines()) == 2
    state = load_state(run / "resume" / "state.pt")
    assert state["iteration"] == 2 and state["config"]["planner"]["num_elites"] == 4  # smoke
    # A zero-shot task on the free-play model (the eight entities are fixed) ...
    out = tmp_path / "zs"
    run_recipe("zero_shot.py", "task=push_green", f"checkpoint={run}", "episodes=1",
               "task.episode_length=2", "planner.planning_horizon=3",
               "planner.num_samples=8", "planner.num_elites=2", "planner_options.compile=false",
               f"output_dir={out}")
    result = json.loads((out / "results.json").read_text())
    assert (result["task"], result["num_objects"], result["episodes"]) == ("push_green", 8, 1)
    # ... and all four through the evaluation recipe (one process); other counts are refused.
    tasks = ("open_drawer", "open_slide", "push_green", "flat_block_off_table")
    out = tmp_path / "eval"
    evaluate("evaluate.py", f"runs=[{run}]", f"tasks=[{','.join(tasks)}]", "iterations=[2]",
             "episodes=1", "episode_length=2", "planner.planning_horizon=3",
             "planner.num_samples=8", "planner.num_elites=2", "planner_options.compile=false",
             f"output_dir={out}")
    table = (out / "results.md").read_text()
    assert all(task in table for task in tasks), table
    proc = evaluate("evaluate.py", f"runs=[{run}]", "tasks=[push_green:3]",
                    f"output_dir={tmp_path / 'eval2'}", check=False)
    assert proc.returncode != 0 and "object count must be 8 in robodesk" in proc.stderr
    proc = run_recipe("zero_shot.py", "task=open_drawer", f"checkpoint={run}", "num_objects=4",
                      f"output_dir={tmp_path / 'bad'}", check=False)
    assert proc.returncode != 0 and "num_objects" in proc.stderr and "8 in robodesk" in proc.stderr
    proc = run_recipe("cee_us.py", "env=robodesk", "heatmap_every=1",
                      f"output_dir={tmp_path / 'bad2'}", check=False)
    assert proc.returncode != 0 and "heatmaps exist for playground and construction" in proc.stderr


def kill_after_first_checkpoint(run_dir: Path, *overrides: str,
                                sig: signal.Signals = signal.SIGKILL) -> dict:
    """Start a free-play run, send ``sig`` to its process group once its first checkpoint
    exists (SIGKILL: a crash; SIGINT: a terminal's Ctrl-C); the checkpoint it leaves."""
    log = run_dir.parent / f"{run_dir.name}.out"
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, str(ROOT / "recipes" / "cee_us.py"), "env=playground",
             "budget=smoke", f"output_dir={run_dir}", "num_threads=1", *overrides],
            cwd=ROOT, env=ENV, stdout=out, stderr=subprocess.STDOUT,
            start_new_session=True,  # its workers too
        )
        deadline = time.time() + 600
        while not (run_dir / "resume" / "state.pt").is_file():
            assert proc.poll() is None, "the run ended before its first checkpoint"
            assert time.time() < deadline
            time.sleep(0.05)
        os.killpg(proc.pid, sig)
        proc.wait(timeout=300)
    if sig == signal.SIGINT:  # a clean stop: one line per event, the resume command
        text = log.read_text()
        assert proc.returncode == 128 + signal.SIGINT, text
        assert "Traceback" not in text and "resume with:" in text, text
    return load_state(run_dir / "resume" / "state.pt")


@pytest.mark.slow
@pytest.mark.parametrize("num_envs", [1, 2])
def test_killed_run_resumes_exactly(tmp_path: Path, num_envs: int):
    """A run killed after its first checkpoint and resumed ends like an uninterrupted run.

    With K=2 envs per planning call (two episodes of each env per iteration) too:
    every env's generator and the planner's per-env streams are restored.
    """
    extra = ("env.iterations=3", f"env.num_envs={num_envs}",
             f"env.episodes_per_iteration={2 * num_envs}")
    full = tmp_path / "full"
    free_play(full, "playground", *extra)

    killed = tmp_path / "killed"
    first = kill_after_first_checkpoint(killed, *extra)
    assert first["iteration"] < 3
    assert len(first["rng"]["env"]) == num_envs

    free_play(killed, "playground", *extra, "resume=true")
    a = load_state(full / "resume" / "state.pt")
    b = load_state(killed / "resume" / "state.pt")
    assert a["iteration"] == b["iteration"] == 3
    assert [h["buffer_size"] for h in a["history"]] == [h["buffer_size"] for h in b["history"]]
    for key, value in a["model"].items():
        assert torch.equal(b["model"][key], value), f"model entry {key} differs"
    buffers = [TensorDict.load_memmap(run / "resume" / "buffer" / "storage")
               for run in (full, killed)]
    for key in (("agent", "observation"), ("objects", "observation"), "action"):
        assert torch.equal(buffers[0][key], buffers[1][key]), key
    # the CSV logs hold each iteration once
    rows = (killed / "logs" / "scalars" / "train" / "loss.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == [0, 1, 2]


@pytest.mark.slow
def test_multisync_run_plans_with_current_weights_and_resumes_without_losing_data(tmp_path: Path):
    """Two local workers: every step planned with the iteration's weights; a stopped run goes on.

    Stopped with Ctrl-C, which reaches the workers too (they leave it to the recipe).
    """
    extra = ("env.iterations=3", "collector=multisync", "collector.workers=2",
             "intrinsic_reward.space=normalized")
    run = tmp_path / "run"
    first = kill_after_first_checkpoint(run, *extra, sig=signal.SIGINT)
    done = first["iteration"]
    assert 1 <= done < 3 and first["rng"]["env"] is None  # the workers' streams are not saved
    free_play(run, "playground", *extra)
    state = load_state(run / "resume" / "state.pt")
    steps = 2 * 10  # smoke: 2 episodes of 10 steps per iteration
    assert state["iteration"] == 3
    assert [h["iteration"] for h in state["history"]] == [0, 1, 2]
    assert [h["buffer_size"] for h in state["history"]] == [steps, 2 * steps, 3 * steps]
    assert all(h["collector/stale_weight_steps"] == 0 for h in state["history"])
    # The weights each iteration planned with are the trainer's after the previous one.
    from ceeus_torchrl import builders, collection  # noqa: PLC0415
    from ceeus_torchrl.models import load_world_model  # noqa: PLC0415
    from ceeus_torchrl.sections import DisagreementSection  # noqa: PLC0415

    for i in (1, 2):
        model = load_world_model(run / "checkpoints" / f"model_iter_{i:04d}.pt")
        reward = builders.make_intrinsic_reward(
            DisagreementSection(space="normalized"), model, env=None)
        assert state["history"][i]["weights_fingerprint"] == collection.weights_fingerprint(
            model, reward), i
    assert len({h["weights_fingerprint"] for h in state["history"]}) == 3
    # The resumed workers drew new streams (the resumed iteration does not replay iteration 0).
    buffer = TensorDict.load_memmap(run / "resume" / "buffer" / "storage")
    obs = buffer["objects", "observation"]
    assert not torch.equal(obs[done * steps], obs[0])
    rows = (run / "logs" / "scalars" / "train" / "loss.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == [0, 1, 2]


def test_command_line_errors_are_one_line(tmp_path: Path):
    """What Hydra cannot compose exits 1 with one line and leaves nothing behind (the
    recipes' own refusals, the same one line, are checked in process by
    tests/integration/test_recipe_errors.py)."""
    proc = launch("cee_us.py", "env=playgrond", f"output_dir={tmp_path / 'a'}", check=False)
    assert proc.returncode == 1 and proc.stderr.strip().splitlines() == [
        "config error: env=playgrond: no such option (did you mean playground?)"], proc.stderr
    assert not (tmp_path / "a").exists()


@pytest.mark.slow
def test_free_play_with_compiled_bfloat16_planner(tmp_path: Path):
    """The compiled planner (smoke turns it off) with bf16 GEMMs runs through the Collector."""
    run = tmp_path / "run"
    free_play(run, "playground", "env.iterations=1", "planner_options.compile=true",
              "planner_options.matmul_dtype=bfloat16")
    assert (run / "checkpoints" / "model_latest.pt").is_file()


if __name__ == "__main__":
    pytest.main([__file__])
