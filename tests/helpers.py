"""What several test modules share: the recipe runners (a command line in a fresh
interpreter, or a recipe in this process), the recipes' configs, and the checks of an
exact resume. Importable as ``helpers`` from every test (``tests/conftest.py`` makes
``tests/`` importable); ``recipes/`` is put on the path here, once, for the recipes'
own modules (``schemas``, ``utils``, ``cee_us``), which are scripts, not a package."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

from schemas import analysis, common, evaluate, offline_rl, zero_shot  # noqa: E402
from schemas import free_play as free_play_schema  # noqa: E402

from ceeus_torchrl import collection, runs  # noqa: E402

ENV = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
"""A recipe's environment: one OpenMP thread, Hydra's one-line errors."""
CPU = torch.device("cpu")
SMALL = ("env=playground", "budget=smoke", "env.iterations=3", "env.episodes_per_iteration=3",
         "num_threads=1")
"""The small PLAYGROUND free play the in-process runs use (3 iterations of 3 rounds)."""


def run_here(script: str, *overrides: str, check: bool = True,
             threads: int | None = None) -> subprocess.CompletedProcess:
    """:func:`run_recipe` in this process (:func:`start_in_process`): the same composition,
    checks and outputs without a fresh interpreter's imports. Its result has the exit
    status (1 with a one-line message, which ends ``stderr``) and what the recipe printed."""
    import io

    overrides = (*overrides, *([f"num_threads={threads}"] if threads else []))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        result = start_in_process(script, *overrides)
    message = "" if result is None or isinstance(result, int) else f"{result}\n"
    code = 0 if result is None else result if isinstance(result, int) else 1
    proc = subprocess.CompletedProcess([script, *overrides], code, out.getvalue(),
                                       err.getvalue() + message)
    if check and code != 0:
        raise AssertionError(f"{script} {overrides} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def run_recipe(script: str, *overrides: str, check: bool = True, timeout: float = 900,
               cwd: Path = ROOT, threads: int | None = None) -> subprocess.CompletedProcess:
    """``python recipes/<script> overrides...`` in a fresh interpreter, as a user runs it
    (``threads``: adds ``num_threads=threads``; evaluate.py has ``worker_threads`` instead)."""
    overrides = (*overrides, *([f"num_threads={threads}"] if threads else []))
    proc = subprocess.run([sys.executable, str(RECIPES / script), *overrides], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} {overrides} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


REGISTER = {"cee_us": free_play_schema.register_free_play, "zero_shot": zero_shot.register_zero_shot,
             "evaluate": evaluate.register_evaluate, "heatmaps": analysis.register_heatmaps,
             "analyse": analysis.register_analyse, "plots": analysis.register_plots,
             "offline_rl": offline_rl.register_offline_rl}
ANALYSIS_RECIPES = ("heatmaps", "analyse", "plots")  # their configs are in config/analysis/


def register_recipe(recipe: str) -> None:
    """Store ``recipe``'s schema and groups alone, as in its own process (cee_us's env
    group would turn zero_shot's ``env=`` into a group override)."""
    for group in ("env", "model", "model_preset", "intrinsic_reward", "task"):
        ConfigStore.instance().repo.pop(group, None)
    REGISTER[recipe]()


def config_folder(recipe: str) -> Path:
    """The folder of ``recipe``'s YAML config."""
    return RECIPES / "config" / ("analysis" if recipe in ANALYSIS_RECIPES
                                 else "offline" if recipe == "offline_rl" else "")


def compose_recipe(recipe: str, *overrides: str):
    """The composed DictConfig, as the recipe's ``@hydra.main`` would get it."""
    register_recipe(recipe)
    with initialize_config_dir(config_dir=str(config_folder(recipe)), version_base="1.3"):
        return compose(config_name=recipe, overrides=list(overrides))


@contextlib.contextmanager
def hydra_job(recipe: str, *overrides: str) -> Iterator:
    """The composed config of a recipe run in this process, with Hydra's job state set
    (``HydraConfig.get()``: the overrides, ``runtime.output_dir``) as its command line has it."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    register_recipe(recipe)  # another test may have stored another recipe's groups
    with initialize_config_dir(str(config_folder(recipe)), version_base="1.3"):
        cfg = compose(recipe, overrides=list(overrides), return_hydra_config=True)
        with open_dict(cfg):
            cfg.hydra.runtime.output_dir = str(cfg.output_dir)
        HydraConfig.instance().set_config(cfg)
        with open_dict(cfg):
            del cfg["hydra"]
        yield cfg


def load_config(recipe: str, *overrides: str):
    """A recipe's checked config; a bad one exits in one line, as on its command line."""
    with runs.one_line_config_errors():
        return common.load(compose_recipe(recipe, *overrides))


def run_in_process(run_dir: Path, *overrides: str) -> int | None:
    """Run ``cee_us.py`` in this process as the command line would; its exit status (None: 0)."""
    import cee_us

    args = [*SMALL, f"output_dir={run_dir}", *overrides]
    with hydra_job("cee_us", *args) as cfg:
        try:
            with runs.StopSignals() as stop:
                cee_us.free_play(cfg, run_dir, args, stop)
        except SystemExit as exit_:
            if not isinstance(exit_.code, int):  # an error message: the caller checks it
                raise
            return exit_.code
    return None


def final_state(run_dir: Path) -> tuple[dict, TensorDict]:
    state = torch.load(run_dir / "resume" / "state.pt", map_location="cpu", weights_only=True)
    return state, TensorDict.load_memmap(run_dir / "resume" / "buffer" / "storage")


def assert_same_run(a_dir: Path, b_dir: Path) -> None:
    (a, buf_a), (b, buf_b) = final_state(a_dir), final_state(b_dir)
    assert a["iteration"] == b["iteration"] and b["partial"] is None
    for key, value in a["model"].items():
        assert torch.equal(b["model"][key], value), f"model entry {key} differs"
    assert len(buf_a) == len(buf_b)
    for key in (("agent", "observation"), ("objects", "observation"), "action"):
        assert torch.equal(buf_a[key], buf_b[key]), key
    keys = ("iteration", "buffer_size", "train/loss", "interaction/rel_one_object_time")
    assert [[h[k] for k in keys] for h in a["history"]] == [[h[k] for k in keys]
                                                            for h in b["history"]]
    rows = (b_dir / "logs" / "scalars" / "train" / "loss.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == list(range(a["iteration"]))


def sigint_on_call(monkeypatch, owner: object, name: str, call: int) -> list[int]:
    """Send SIGINT to this process during the ``call``-th call of ``owner.name``."""
    original, calls = getattr(owner, name), [0]

    def wrapped(*args, **kwargs):
        calls[0] += 1
        out = original(*args, **kwargs)
        if calls[0] == call:
            os.kill(os.getpid(), signal.SIGINT)
        return out

    monkeypatch.setattr(owner, name, wrapped)
    return calls


def loopback_only(command: list[str]) -> list[str] | None:
    """``command`` inside a new network namespace with only the loopback (``unshare -n``).

    Ray's own servers listen on every interface (Ray has no option to bind
    them to 127.0.0.1), so the test keeps them on a network of one machine.
    """
    unshare, ip = shutil.which("unshare"), shutil.which("ip")
    if unshare is None or ip is None:
        return None
    probe = subprocess.run([unshare, "-n", ip, "link", "set", "lo", "up"], capture_output=True)
    if probe.returncode != 0:
        return None
    return [unshare, "-n", "sh", "-c", f'{ip} link set lo up && exec "$0" "$@"', *command]


def worker_specs_of(cfg, env, policy, seed: int):
    """The workers' specs of a free-play config, as the recipe builds them."""
    return collection.worker_specs(
        env, policy, env=cfg.env, workers=cfg.collector.workers,
        threads=cfg.collector.worker_threads, seed=seed, device=CPU, model=cfg.model,
        planner=cfg.planner, planner_options=cfg.planner_options, intrinsic_reward=cfg.intrinsic_reward)


def start_in_process(script: str, *overrides: str) -> str | int | None:
    """Run ``recipes/<script>``'s ``main`` in this process as its command line would;
    ``None`` on success, else the exit status or the one-line message it exits with.

    The in-process twin of :func:`run_recipe` for the recipes' start-up checks: the
    same composition, the same ``main`` (Hydra's decorator calls it with the composed
    config), none of a fresh interpreter's 9 s of imports.
    """
    import importlib

    name = Path(script).stem
    try:
        with runs.one_line_config_errors(), hydra_job(name, *overrides) as cfg:
            # Hydra's job directory, created before the recipe runs (a failed start removes it).
            Path(cfg.output_dir).mkdir(parents=True, exist_ok=True)
            importlib.import_module(name).main(cfg)
    except SystemExit as exit_:
        return exit_.code
    return None
