"""``recipes/evaluate.py``: runs x checkpoints x tasks to tables, JSON and curves; resume."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import ENV, run_here

from ceeus_torchrl.tasks import get_task

ROOT = Path(__file__).resolve().parents[2]
from ceeus_torchrl import envs, evaluation  # noqa: E402

# A tiny planner and short episodes: the mechanics, not the success rates.
TINY = ["planner_options.compile=false", "planner.planning_horizon=4", "planner.num_samples=8",
        "planner.num_elites=2", "planner.iterations=1", "episode_length=6", "workers=1"]


recipe = run_here  # in this process; the kill and Ray checks launch it


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two seeds of a smoke CEE-US run and one of the MLP baseline (checkpoints 1 and 2)."""
    base = tmp_path_factory.mktemp("free_play")
    out = {}
    for name, extra in (("gnn0", ["seed=0"]), ("gnn1", ["seed=1"]), ("mlp0", ["model=mlp"])):
        out[name] = base / name
        recipe("cee_us.py", "env=playground", "budget=smoke", "heldout_episodes=0",
               "num_threads=1", f"output_dir={out[name]}", *extra)
    return out


def read_rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_evaluate_writes_table_json_and_curves(runs: dict[str, Path], tmp_path: Path):
    out = tmp_path / "ev"
    proc = recipe("evaluate.py", f"runs=[{runs['gnn0']},{runs['gnn1']},{runs['mlp0']}]",
                  "tasks=[push:4,push:2]", "episodes=2", f"output_dir={out}", *TINY)
    rows = read_rows(out)
    # 2 GNN runs x 2 checkpoints x 2 tasks x 2 episodes, and the MLP's 4-object task only.
    assert len(rows) == 2 * 2 * 2 * 2 + 2 * 1 * 2
    assert {(r["method"], r["num_objects"]) for r in rows} == {
        ("CEE-US", 4), ("CEE-US", 2), ("MLP + iCEM", 4)}
    # The same episodes (seeds) for every checkpoint and method: the task's seed + e.
    base = get_task("playground", "push").eval_seed
    assert {r["seed"] for r in rows} == {base, base + 1}
    assert {r["iteration"] for r in rows} == {1, 2}
    # Push defaults to the published reward and success forms.
    assert {(r["reward_form"], r["success_form"]) for r in rows} == {("original", "original")}
    result = json.loads((out / "results.json").read_text())
    entry = next(e for e in result["entries"] if e["method"] == "CEE-US" and e["iteration"] == 2
                 and e["num_objects"] == 4)
    assert entry["seeds"] == 2 and entry["episodes"] == 4 and entry["stderr_over"] == "seeds"
    per_seed = [sum(r["score"] for r in rows if r["run"] == str(runs[k].resolve())
                    and r["iteration"] == 2 and r["num_objects"] == 4) / 2 for k in ("gnn0", "gnn1")]
    assert entry["success_mean"] == pytest.approx(sum(per_seed) / 2)
    table = (out / "results.md").read_text()
    assert "| task | objects | CEE-US | MLP + iCEM |" in table
    assert "| push | 2 |" in table and "| push | 4 |" in table and table in proc.stdout
    assert (out / "success_curves.png").stat().st_size > 5000
    # The runs' free-play interaction metrics (iterations counted from 1, as checkpoints).
    assert ("| method | seeds | iterations | rel_one_object_time | rel_two_objects_time | "
            "rel_more_than_two_objects_time | rel_wall_time |") in table
    assert "| CEE-US | 2 | 2 |" in table and "| MLP + iCEM | 1 | 2 |" in table
    curve = result["interaction"]["CEE-US"]["rel_wall_time"]["curve"]
    assert [i for i, _ in curve] == [1, 2]
    assert (out / "interaction_metrics.png").stat().st_size > 5000


@pytest.mark.slow
def test_evaluate_scores_match_zero_shot_and_resume_skips_played(runs: dict[str, Path],
                                                                 tmp_path: Path):
    out = tmp_path / "ev"
    args = [f"runs=[{runs['gnn0']}]", "tasks=[push:2]", "iterations=[2]", f"output_dir={out}", *TINY]
    recipe("evaluate.py", "episodes=2", *args)
    first = read_rows(out)
    # zero_shot.py plays the same episodes (seed + e) to the same scores.
    zs = tmp_path / "zs"
    recipe("zero_shot.py", "env=playground", "task=push", "num_objects=2", "episodes=2",
           f"checkpoint={runs['gnn0']}", "task.episode_length=6", f"output_dir={zs}",
           *[o for o in TINY if o.startswith("planner.")])
    assert json.loads((zs / "results.json").read_text())["scores"] == [r["score"] for r in first]
    # More episodes later: only the new ones are played, the old rows are kept as they were.
    proc = recipe("evaluate.py", "episodes=3", *args)
    assert "3 episodes (2 already played)" in proc.stdout
    rows = read_rows(out)
    assert rows[:2] == first and [r["episode"] for r in rows] == [0, 1, 2]
    # Other settings into the same output_dir are refused, in one line.
    proc = recipe("evaluate.py", "episodes=3", *args, "planner.num_samples=9", check=False)
    assert proc.returncode != 0
    assert "holds episodes played with other settings" in proc.stderr.strip().splitlines()[-1]
    # So are episodes of another length (e.g. a task whose default length changed since).
    rows = read_rows(out)
    (out / "episodes.jsonl").write_text("".join(
        json.dumps({**r, "steps": 5}) + "\n" for r in rows))
    proc = recipe("evaluate.py", "episodes=3", *args, check=False)
    assert proc.returncode != 0
    assert "episodes of 5 steps" in proc.stderr.strip().splitlines()[-1]


@pytest.mark.slow
def test_killed_evaluation_resumes_without_replaying(runs: dict[str, Path], tmp_path: Path):
    out = tmp_path / "ev"
    args = [f"runs=[{runs['gnn0']}]", "tasks=[push:3]", "episodes=6", f"output_dir={out}",
            *TINY[:-2], "episode_length=40", "workers=1"]
    proc = subprocess.Popen([sys.executable, str(ROOT / "recipes" / "evaluate.py"), *args],
                            cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    results = out / "episodes.jsonl"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        if results.is_file() and len(results.read_text().splitlines()) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the evaluation ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    played = read_rows(out)
    assert 2 <= len(played) < 12
    with results.open("a") as f:  # a row torn by the kill
        f.write('{"key": "torn')
    recipe("evaluate.py", *args)
    rows = evaluation.read_results(results)
    keys = [r["key"] for r in rows]
    assert len(keys) == len(set(keys)) == 12 and rows[:len(played)] == played


def test_summary_is_mean_and_stderr_across_seeds():
    def row(run, score, iteration=5, method="CEE-US"):
        return {"method": method, "iteration": iteration, "task": "push", "num_objects": 4,
                "run": run, "score": score}
    rows = [row("a", 1.0), row("a", 0.0), row("b", 1.0), row("b", 1.0), row("c", 0.5, method="M")]
    entries = {e["method"]: e for e in evaluation.summarise(rows)["entries"]}
    # Seeds: means 0.5 and 1.0 -> 0.75 ± 0.25 over the two seeds, not over the 4 episodes.
    assert entries["CEE-US"]["success_mean"] == pytest.approx(0.75)
    assert entries["CEE-US"]["success_stderr"] == pytest.approx(0.25)
    assert (entries["CEE-US"]["seeds"], entries["CEE-US"]["episodes"]) == (2, 4)
    assert entries["M"]["stderr_over"] == "episodes"
    table = evaluation.markdown_table(evaluation.summarise(rows))
    assert "0.750 ± 0.250 (2 × 2 ep., it. 5)" in table and "0.500 ± 0.000†" in table
    # The table takes each method's last evaluated iteration.
    later = evaluation.summarise([*rows, row("a", 0.0, iteration=9), row("b", 0.0, iteration=9)])
    assert "0.000 ± 0.000 (2 × 1 ep., it. 9)" in evaluation.markdown_table(later)


def test_missing_run_is_named(tmp_path: Path):
    proc = recipe("evaluate.py", f"runs=[{tmp_path / 'nope'}]", "tasks=[push]",
                  f"output_dir={tmp_path / 'ev'}", check=False)
    assert proc.returncode != 0 and "nope" in proc.stderr.strip().splitlines()[-1]


@pytest.mark.slow
def test_ray_workers_play_the_same_episodes(runs: dict[str, Path], tmp_path: Path):
    """Two Ray actors give the scores of one in-process worker (run without a network)."""
    pytest.importorskip("ray")
    from helpers import loopback_only as _loopback_only

    command = _loopback_only([sys.executable, str(ROOT / "recipes" / "evaluate.py")])
    if command is None:
        pytest.skip("needs a loopback-only network namespace (unshare -n) for Ray's servers")
    common = [f"runs=[{runs['gnn0']}]", "tasks=[push:2]", "episodes=3", *TINY[:-1]]
    recipe("evaluate.py", f"output_dir={tmp_path / 'one'}", *common, "workers=1")
    proc = subprocess.run([*command, f"output_dir={tmp_path / 'ray'}", *common, "workers=2"],
                          cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    key = lambda r: r["key"]  # noqa: E731
    one = sorted(read_rows(tmp_path / "one"), key=key)
    ray = sorted(read_rows(tmp_path / "ray"), key=key)
    assert [r["score"] for r in one] == [r["score"] for r in ray] and len(one) == 6
    shutil.rmtree(tmp_path / "ray", ignore_errors=True)


@pytest.mark.slow
def test_evaluate_construction_two_tasks(tmp_path: Path):
    """CONSTRUCTION: two checkpoints x two tasks with their own object counts."""
    run = tmp_path / "c"
    recipe("cee_us.py", "env=construction", "budget=smoke", "heldout_episodes=0",
           "num_threads=1", f"output_dir={run}")
    out = tmp_path / "ev"
    recipe("evaluate.py", f"runs=[{run}]", "tasks=[stack:2,flip:3]", "episodes=1",
           f"output_dir={out}", *TINY)
    rows = read_rows(out)
    assert sorted((r["iteration"], r["task"], r["num_objects"]) for r in rows) == [
        (1, "flip", 3), (1, "stack", 2), (2, "flip", 3), (2, "stack", 2)]
    # stack's published reward form is the original code's; flip's too.
    assert {r["reward_form"] for r in rows} == {"original"}
    table = (out / "results.md").read_text()
    assert "| flip | 3 |" in table and "| stack | 2 |" in table


@pytest.mark.slow
def test_the_simulator_as_model_beside_a_run_and_in_zero_shot(runs: dict[str, Path],
                                                                tmp_path: Path):
    """``ground_truth`` is a run entry of its own; zero_shot.py model=ground_truth scores alike."""
    out = tmp_path / "ev"
    recipe("evaluate.py", f"runs=[ground_truth,{runs['gnn0']}]", "tasks=[push:2]",
           "iterations=[2]", "episodes=2", f"output_dir={out}", *TINY)
    rows = read_rows(out)
    simulator = [r for r in rows if r["run"] == evaluation.GROUND_TRUTH]
    assert [r["method"] for r in simulator] == [evaluation.GROUND_TRUTH_METHOD] * 2
    assert "| simulator as model |" in (out / "results.md").read_text().replace(
        "| task | objects | CEE-US ", "|")
    zs = tmp_path / "zs"
    recipe("zero_shot.py", "task=push", "num_objects=2", "episodes=2", "model=ground_truth",
           "task.episode_length=6", f"output_dir={zs}",
           *[o for o in TINY if o.startswith("planner.")])
    result = json.loads((zs / "results.json").read_text())
    assert result["scores"] == [r["score"] for r in simulator]
    assert result["model"] == evaluation.GROUND_TRUTH_METHOD


@pytest.mark.slow
def test_an_agent_that_does_nothing_scores_the_start_states(tmp_path: Path):
    """``do_nothing`` plays zero actions: push with the goal drawn over the objects' start."""
    import torch

    out = tmp_path / "ev"
    recipe("evaluate.py", "runs=[do_nothing]", "env=playground", "tasks=[push:6]", "episodes=3",
           "episode_length=5", f"output_dir={out}", "workers=1")
    rows = read_rows(out)
    assert [r["method"] for r in rows] == [evaluation.DO_NOTHING_METHOD] * 3
    # The same episodes with zero actions through the env directly.
    spec = evaluation.parse_task("playground", "push:6", "published")
    for row in rows:
        env = envs.make_env("playground", "push", device=torch.device("cpu"), seed=row["seed"],
                             max_episode_steps=5, **spec.env_kwargs())
        td = env.reset()
        for _ in range(5):
            td = env.step(td.set("action", torch.zeros(2)))["next"]
        assert row["score"] == td["success"].item()


def test_an_episode_whose_score_is_settled_stops_early():
    """Once a score is 1.0 (stacking: the tower held on more than 5 steps), the rest cannot
    change it: the episode stops there."""
    import torch

    from ceeus_torchrl.metrics import score_is_final

    assert score_is_final(torch.tensor([0.0, 1.0, 0.0]), "max")
    assert not score_is_final(torch.tensor([0.0, 0.5]), "max")
    assert not score_is_final(torch.ones(5), "sustained")  # held 5 steps, needs more than 5
    assert score_is_final(torch.ones(6), "sustained")
    assert not score_is_final(torch.ones(6), "tower")  # 5 steps complete with the one before
    assert score_is_final(torch.ones(7), "tower")
    assert not score_is_final(torch.ones(3), "final")
    # A worker that plays a two-block stack stops as soon as the tower counts.
    worker = evaluation.EpisodeWorker({"planning_horizon": 2, "num_samples": 4, "num_elites": 2,
                                       "iterations": 1}, compile=False, matmul_dtype="float32")
    spec = evaluation.parse_task("construction", "stack:2", "published")
    episode = evaluation.Episode(evaluation.GROUND_TRUTH, "sim", evaluation.GROUND_TRUTH, None,
                                 None, spec, 0, 0, 30)
    key = worker._simulator_player(spec, 30)
    env = worker._players[key][1]

    solved = {"n": 0}
    original_step = env.step

    def step_solved(td):  # the env reports success 1.0 from the third step on
        out = original_step(td)
        solved["n"] += 1
        if solved["n"] >= 3:
            out["next", "success"] = torch.ones_like(out["next", "success"])
        return out

    env.step = step_solved
    row = worker.play(episode)
    worker.close()
    # Complete from step 3: steps 4 to 9 are the six complete with the one before.
    assert row["score"] == 1.0 and row["steps_played"] == 9
