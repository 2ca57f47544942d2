"""The README's quick start runs as written, the library examples of docs/library.md run,
and every recipe command line of the README and docs/recipes.md is a valid config."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import load_config

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
LIBRARY = ROOT / "docs" / "library.md"
MANUAL = ROOT / "docs" / "recipes.md"
QUICK = re.findall(r"^(python recipes/\w+\.py [^#\n]*?)\s+# quick$", README.read_text(), flags=re.M)
COMMANDS = [
    (match[1], " ".join(match[2].split()))
    for doc in (README, MANUAL)
    for match in re.finditer(r"python recipes/(cee_us|zero_shot|evaluate|heatmaps|analyse|plots|offline_rl)\.py([^`#\n]*)",
                             doc.read_text().replace("\\\n", " "))  # joins continued lines
]


def test_library_planning_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", LIBRARY.read_text(), flags=re.S)
    assert blocks, "docs/library.md has no python example"
    exec(compile(blocks[0], str(LIBRARY), "exec"), {})
    assert "torch.Size([5, 4, 6])" in capsys.readouterr().out


def test_library_add_your_own_task_example_runs(capsys):
    """The "Add your own task" example registers a task that an env and TaskReward use."""
    from ceeus_torchrl.tasks import get_task, unregister_task

    text = LIBRARY.read_text()
    section = text[text.index("## Add your own task"):]
    block = re.search(r"```python\n(.*?)```", section, flags=re.S)[1]
    namespace: dict = {}
    try:
        exec(compile(block, str(LIBRARY), "exec"), namespace)
        assert "torch.Size([3, 1]) 300" in capsys.readouterr().out
        task = get_task("playground", "spread")
        assert task.planner_config().planning_horizon == 40
        assert namespace["reward"].task is task
    finally:
        unregister_task("playground", "spread")


def test_library_world_model_loop_trains_from_a_replay_buffer(capsys):
    """The "Training the world model from your own TorchRL loop" example runs and trains."""
    text = LIBRARY.read_text()
    section = text[text.index("## Training the world model from your own TorchRL loop"):]
    block = re.search(r"```python\n(.*?)```", section, flags=re.S)[1]
    namespace: dict = {}
    exec(compile(block, str(LIBRARY), "exec"), namespace)
    member_loss = namespace["out"]["member_loss"]
    assert member_loss.shape == (5,) and bool(member_loss.isfinite().all())
    assert "tensor(" in capsys.readouterr().out


@pytest.mark.parametrize("recipe,args", COMMANDS, ids=[f"{r} {a}".strip() for r, a in COMMANDS])
def test_readme_recipe_command_lines_are_valid(recipe, args):
    # Hydra's flags aside; a --multirun sweep is checked at its first value (a list is one value).
    overrides = [a if "=[" in a else a.split(",")[0]
                 for a in shlex.split(args) if not a.startswith("-") and a != "job"]
    load_config(recipe, *overrides)


def test_the_docs_list_the_recipe_commands():
    assert len([c for c in COMMANDS if c[0] == "cee_us"]) >= 11
    assert len([c for c in COMMANDS if c[0] == "zero_shot"]) >= 4
    assert len([c for c in COMMANDS if c[0] == "evaluate"]) >= 6
    for recipe in ("heatmaps", "analyse", "plots", "offline_rl"):
        assert any(c[0] == recipe for c in COMMANDS), recipe


@pytest.mark.slow
def test_readme_quick_commands_work_when_copied(tmp_path):
    """The README's commands marked ``# quick`` run, in order, as a user copies them.

    In a fresh folder with this checkout's ``recipes/`` (a user runs them from
    the checkout's root; the copy keeps ``runs/`` out of it), each one's
    outputs feeding the next.
    """
    assert len(QUICK) >= 3, QUICK
    (tmp_path / "recipes").symlink_to(ROOT / "recipes")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    for line in QUICK:
        args = shlex.split(line)
        proc = subprocess.run([sys.executable, *args[1:]], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, f"{line}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    assert (tmp_path / "runs" / "evaluate" / "smoke" / "results.md").is_file()
    assert (tmp_path / "runs" / "offline_rl" / "smoke" / "results.md").is_file()


if __name__ == "__main__":
    pytest.main([__file__])
