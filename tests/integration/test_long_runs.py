"""Long free-play runs: stopped at any point and resumed, they end as an uninterrupted run.

The stops are real signals (``os.kill`` of this process) sent at chosen points of an
in-process run of the recipe, so each phase is hit deterministically: inside a round of
episodes, inside a training phase (mid optimiser step), while a checkpoint is written;
a subprocess test checks the command-line behaviour (one line, the resume command, the
exit status, a second Ctrl-C).
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import (
    ENV,
    SMALL,
    assert_same_run,
    final_state,
    run_in_process,
    sigint_on_call,
)

from ceeus_torchrl import runs
from ceeus_torchrl.runs import free_play

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("full") / "run"
    assert run_in_process(run_dir) is None
    return run_dir


@pytest.mark.slow
@pytest.mark.parametrize("where", ["mid_episode", "mid_training", "while_checkpointing",
                                   "last_round_then_training", "first_round_between_checkpoints"])
def test_a_stop_anywhere_resumes_into_the_uninterrupted_run(uninterrupted, tmp_path, monkeypatch,
                                                            where):
    # smoke: 3 rounds of one 10-step episode per iteration, 2 epochs of training.
    point = {
        "mid_episode": (runs.RunProgress, "step", 45),  # iteration 2, round 2, step 5
        "mid_training": (torch.optim.Adam, "step", 3),  # iteration 2's training
        "while_checkpointing": (free_play, "save_checkpoint", 1),  # after iteration 1
        "last_round_then_training": (runs.RunProgress, "training", 2),
        # iteration 2, round 1, step 5, with iteration 1 not checkpointed: a partial state
        # of 0 rounds, and no model checkpoint of iteration 1.
        "first_round_between_checkpoints": (runs.RunProgress, "step", 35),
    }[where]
    extra = ("checkpoint_every=2",) if where == "first_round_between_checkpoints" else ()
    run_dir = tmp_path / "run"
    with monkeypatch.context() as patch:
        calls = sigint_on_call(patch, *point)
        status = run_in_process(run_dir, *extra)
    assert calls[0] >= point[2] and status == 128 + signal.SIGINT
    stopped, _ = final_state(run_dir)
    assert stopped["iteration"] < 3
    # Stopped right after a checkpoint, the checkpoint is the state to resume from.
    assert (stopped["partial"] is None) == (where == "while_checkpointing")
    if extra:
        assert stopped["iteration"] == 1 and stopped["partial"]["rounds"] == 0
        assert not (run_dir / "checkpoints" / "model_iter_0001.pt").exists()
    assert run_in_process(run_dir) is None  # resumes (output_dir holds the run)
    assert_same_run(uninterrupted, run_dir)


@pytest.mark.slow
def test_a_finished_run_extends_into_the_longer_run(uninterrupted, tmp_path):
    run_dir = tmp_path / "run"
    assert run_in_process(run_dir, "env.iterations=2") is None
    assert final_state(run_dir)[0]["iteration"] == 2
    assert run_in_process(run_dir, "env.iterations=3") is None
    assert_same_run(uninterrupted, run_dir)
    # Fewer iterations than done is refused, naming the key.
    with pytest.raises(SystemExit, match="env.iterations=1 is invalid"):
        run_in_process(run_dir, "env.iterations=1")


@pytest.mark.slow
def test_ctrl_c_on_the_command_line_saves_and_says_how_to_resume(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "recipes" / "cee_us.py"), *SMALL, "env.iterations=50",
           f"output_dir={run_dir}"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:  # the per-iteration log line, as it happens
        lines.append(line)
        if "iteration 2/50:" in line:
            proc.send_signal(signal.SIGINT)
            break
    out = "".join(lines) + proc.communicate(timeout=300)[0]
    assert proc.returncode == 128 + signal.SIGINT, out
    assert "Traceback" not in out and f"run directory: {run_dir}" in out
    assert f"output_dir={run_dir}" in out.split("resume with:")[1]
    log = (run_dir / "cee_us.log").read_text()
    assert "iteration 1/50:" in log and "ETA" in log and "stopped: saved" in log
    state, _ = final_state(run_dir)
    assert state["iteration"] >= 2




def test_a_second_signal_exits_at_once():
    code = ("import os, signal, time\nfrom ceeus_torchrl.runs import StopSignals\n"
            "with StopSignals():\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    print('asked', flush=True)\n"
            "    os.kill(os.getpid(), signal.SIGINT)\n"
            "    time.sleep(30)\n"
            "    print('not reached')\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 128 + signal.SIGINT
    assert proc.stdout == "asked\n" and "SIGINT again: exiting at once" in proc.stderr


@pytest.mark.slow
def test_resume_latest_finds_the_newest_run_of_the_env_and_model(tmp_path):
    older, newer = tmp_path / "runs" / "playground_gnn_1", tmp_path / "runs" / "playground_gnn_2"
    for run_dir in (older, newer):
        assert run_in_process(run_dir, "env.iterations=1") is None
    fresh = tmp_path / "runs" / "playground_gnn_3"
    fresh.mkdir()  # Hydra's new, empty run directory: removed again
    assert run_in_process(fresh, "resume=latest", "env.iterations=2") is None
    assert not fresh.exists()
    assert final_state(newer)[0]["iteration"] == 2 and final_state(older)[0]["iteration"] == 1
    with pytest.raises(SystemExit, match="holds no construction gnn run"):
        run_in_process(tmp_path / "runs" / "x", "env=construction", "resume=latest")
    # The intrinsic reward selects too: no RND run is there, only CEE-US ones.
    with pytest.raises(SystemExit, match="holds no playground gnn intrinsic_reward=rnd run"):
        run_in_process(tmp_path / "runs" / "y", "intrinsic_reward=rnd", "resume=latest")


@pytest.mark.slow
def test_free_play_writes_heatmaps_at_its_interval_and_plays_the_same(uninterrupted, tmp_path):
    import json

    run_dir = tmp_path / "run"
    assert run_in_process(run_dir, "heatmap_every=2") is None  # 3 iterations: after 2 and 3
    assert sorted(p.name for p in (run_dir / "heatmaps").iterdir()) == [
        "heatmap_iter_0002.json", "heatmap_iter_0002.png",
        "heatmap_iter_0003.json", "heatmap_iter_0003.png"]
    summary = json.loads((run_dir / "heatmaps" / "heatmap_iter_0002.json").read_text())
    assert summary["bin_size"] == 0.5  # budget=smoke's heatmap_bin_size
    assert_same_run(uninterrupted, run_dir)  # the heatmaps touch none of the run's generators
    # A model without an ensemble has no disagreement to map: refused at start-up.
    with pytest.raises(SystemExit, match="heatmap_every needs an ensemble"):
        run_in_process(tmp_path / "rnd", "intrinsic_reward=rnd", "heatmap_every=1")


def test_a_bad_config_leaves_nothing_on_disk(tmp_path):
    """In this process (the command line's one line: tests/e2e/test_recipes.py)."""
    from helpers import start_in_process

    out = start_in_process("cee_us.py", "env=construction", "env.num_blocks=-1",
                           f"output_dir={tmp_path / 'run'}")
    assert out == "config error: env.num_blocks: ConstructionSection.num_blocks must be in 1..8, got -1"
    assert not (tmp_path / "run").exists()


def test_the_held_out_set_follows_heldout_seed_and_heldout_episodes(tmp_path: Path):
    """FreePlay collects its held-out set with the run's heldout_seed and heldout_episodes."""
    from helpers import load_config

    from ceeus_torchrl.metrics import heldout_episodes

    sets = []
    for seed in (3, 4):
        cfg = load_config("cee_us", *SMALL, "heldout_episodes=2", f"heldout_seed={seed}")
        (tmp_path / f"run{seed}").mkdir()  # the recipe's run directory, made by Hydra
        play = runs.FreePlay(cfg, tmp_path / f"run{seed}", torch.device("cpu"))
        sets.append(play.heldout)
        expected = heldout_episodes("playground", 2, seed, max_episode_steps=cfg.env.episode_length,
                                    **cfg.env.env_kwargs())
        assert play.heldout.shape == expected.shape and play.heldout.shape[0] == 2
        assert torch.equal(play.heldout["next", "agent", "observation"],
                           expected["next", "agent", "observation"])
        play.close()
    assert not torch.equal(sets[0]["next", "agent", "observation"],
                           sets[1]["next", "agent", "observation"])
