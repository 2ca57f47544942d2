"""The free-play figure of finished or stopped runs, top to bottom.

Each run's per-iteration history is read from its resume state
(``resume/state.pt``: written at every checkpoint and when a run is
stopped, with every logger) or, where that holds fewer iterations (a run
killed between checkpoints) or is missing, from its CSV logs (written row by
row, ``logger=csv`` only). Runs of one method (same env, model, policy and
intrinsic reward; named as ``evaluate.py`` names them) are its seeds,
drawn as their mean with the seeds' min-max range shaded (``spread=std``:
±1 std). Writes ``free_play.png`` (interaction metrics, losses, the
held-out state error where logged, time per part) and ``free_play.json``
(which run went into which method, and from which source) into
``output_dir``. The config is ``schema.PlotsConfig``.

    python recipes/plots.py runs=[runs/cee_us/a,runs/cee_us/b]
    python recipes/plots.py runs=[runs/cee_us/a,runs/cee_us/b] spread=std output_dir=runs/plots/x
"""

from __future__ import annotations

# ceeus_torchrl first: it picks the headless MuJoCo GL backend, which mujoco reads
# once when it is imported (torchrl imports it).
import ceeus_torchrl  # noqa: F401

# isort: split

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from schemas import analysis as schema
from schemas import common
from schemas import free_play as free_play_schema

from ceeus_torchrl.analysis.plots import plot_free_play
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.runs import find_resume_state, launch, method_name, one_line_errors

schema.register_plots()


@hydra.main(version_base="1.3", config_path="config/analysis", config_name="plots")
def main(raw: DictConfig) -> None:
    out_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    with one_line_errors(out_dir):  # and an output_dir left empty is removed
        plots(raw, out_dir)


def csv_history(run_dir: Path) -> list[dict[str, Any]]:
    """A run's history from its CSV logs (``logs/scalars/<key>.csv``, rows ``step,value``)."""
    folder = run_dir / "logs" / "scalars"
    rows: dict[int, dict[str, Any]] = defaultdict(dict)
    for csv in sorted(folder.rglob("*.csv")) if folder.is_dir() else ():
        key = csv.relative_to(folder).with_suffix("").as_posix()
        for line in csv.read_text().splitlines():
            step, value, *_ = (line.split(",") + [""])[:2]
            try:
                rows[int(float(step))][key] = float(value)
            except ValueError:  # a torn last row of a killed run
                continue
    return [{"iteration": i, **rows[i]} for i in sorted(rows)]


def state_history(run_dir: Path) -> list[dict[str, Any]]:
    """A run's history from its resume state (finished and stopped runs, any logger)."""
    folder = find_resume_state(run_dir)
    if folder is None:
        return []
    state = torch.load(folder / "state.pt", map_location="cpu", weights_only=True)
    return list(state.get("history") or [])


def run_history(run_dir: Path) -> tuple[list[dict[str, Any]], str]:
    """The run's most complete history and its source (``resume`` or ``csv``)."""
    from_state, from_csv = state_history(run_dir), csv_history(run_dir)
    if len(from_csv) > len(from_state):  # killed after its last checkpoint
        return from_csv, "csv"
    return from_state, "resume"


def run_method(run_dir: Path) -> tuple[tuple, str]:
    """The run's method: a grouping key (env, model, policy, intrinsic reward) and its name."""
    saved = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=False)
    env, model = saved["env"]["name"], saved["model"]["name"]
    policy = saved.get("policy", "icem")
    saved = free_play_schema.saved_free_play_config(saved)  # older runs name no intrinsic reward
    reward = saved["intrinsic_reward"]
    key = (env, model, policy, json.dumps(reward, sort_keys=True))
    return key, method_name(policy, model, reward["name"])


def plots(raw: DictConfig, out_dir: Path) -> None:
    cfg: schema.PlotsConfig = common.load(raw)  # exits naming the key of a bad value
    groups: dict[tuple, list[tuple[Path, list[dict], str]]] = defaultdict(list)
    names: dict[tuple, str] = {}
    for spec in cfg.runs:
        run_dir = Path(spec)
        if not (run_dir / "config.yaml").is_file():
            raise ConfigError(f"config error: runs: {spec} is not a free-play run "
                                    "directory (no config.yaml)")
        history, source = run_history(run_dir)
        if not history:
            raise ConfigError(f"config error: runs: {spec} has no finished iteration yet")
        key, name = run_method(run_dir)
        groups[key].append((run_dir, history, source))
        names[key] = name
    envs = sorted({k[0] for k in groups})
    if len(envs) > 1:  # the env only where runs of several are drawn together
        names = {key: f"{name}, {key[0]}" for key, name in names.items()}
    # Methods that share a name (they differ in the intrinsic reward's settings) name them.
    labels = {}
    for key, name in names.items():
        twins = [k for k, n in names.items() if n == name]
        labels[key] = name if len(twins) == 1 else f"{name}, reward {json.loads(key[3])}"
    histories = {labels[k]: [h for _, h, _ in runs] for k, runs in groups.items()}
    title = cfg.title or f"free play ({', '.join(envs)})"
    OmegaConf.save(OmegaConf.structured(cfg), out_dir / "config.yaml")
    path = plot_free_play(histories, out_dir / "free_play.png", title, spread=cfg.spread)
    summary = {labels[k]: [{"run": str(r.resolve()), "iterations": len(h), "source": s}
                           for r, h, s in runs] for k, runs in groups.items()}
    (out_dir / "free_play.json").write_text(json.dumps(
        {"spread": cfg.spread, "methods": summary}, indent=2))
    for method, runs in summary.items():
        print(f"{method}: {len(runs)} run(s), "
              + ", ".join(f"{Path(r['run']).name} ({r['iterations']} it., {r['source']})"
                          for r in runs))
    print(f"plots: {path}")


if __name__ == "__main__":
    launch(main)  # a command line Hydra cannot compose exits in one line
