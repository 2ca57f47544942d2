"""Uncertainty heatmaps of world-model checkpoints: the paper's Figs. 3, S4 and S5, top to bottom.

For every given checkpoint, the ensemble disagreement (Eq. 6) with the agent
(PLAYGROUND) or the gripper (CONSTRUCTION) put at every cell of a grid, the
objects where the env's reset state with ``seed`` has them
(``ceeus_torchrl.analysis.heatmaps``). The env is the checkpoints' own
(recorded in them). Writes one PNG per checkpoint, ``heatmaps_panel.png``
(all of them side by side, one colour scale) and ``heatmaps.json`` (each
grid's min, max, mean and settings) into ``output_dir``. The config is
``schema.HeatmapConfig``.

    python recipes/heatmaps.py checkpoints=[pretrained:playground]
    python recipes/heatmaps.py checkpoints=[runs/cee_us/x] iterations=[1,25,100]
    python recipes/heatmaps.py checkpoints=[runs/a/checkpoints/model_iter_0002.pt,runs/b] bin_size=0.02
    python recipes/heatmaps.py checkpoints=[pretrained:playground] budget=smoke   # seconds
"""

from __future__ import annotations

# ceeus_torchrl first: it picks the headless MuJoCo GL backend, which mujoco reads
# once when it is imported (torchrl imports it).
import ceeus_torchrl  # noqa: F401

# isort: split

import json
import re
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from schemas import analysis as schema
from schemas import common

from ceeus_torchrl import runs
from ceeus_torchrl.analysis import heatmap_figures, heatmaps
from ceeus_torchrl.envs import object_kwargs
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.models import checkpoint_path, load_world_model

schema.register_heatmaps()


@hydra.main(version_base="1.3", config_path="config/analysis", config_name="heatmaps")
def main(raw: DictConfig) -> None:
    out_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    with runs.one_line_errors(out_dir):  # and an output_dir left empty is removed
        draw(raw, out_dir)


def checkpoint_files(spec: str, iterations: list[int] | None) -> list[tuple[Path, str]]:
    """The checkpoint files ``spec`` names, each with its panel label.

    A run directory gives its ``checkpoints/model_iter_*.pt`` (those of
    ``iterations`` if given); a file or ``pretrained:NAME`` gives itself.
    """
    path = Path(spec)
    if path.is_dir():
        files = {int(f.stem.rsplit("_", 1)[1]): f
                 for f in sorted((path / "checkpoints").glob("model_iter_*.pt"))}
        if not files:
            raise ValueError(f"{path}: no checkpoints/model_iter_*.pt in this run directory")
        if iterations is not None:
            missing = [i for i in iterations if i not in files]
            if missing:
                raise ValueError(f"{path}: no checkpoint of iteration(s) {missing} "
                                 f"(it has {sorted(files)})")
            files = {i: files[i] for i in iterations}
        return [(f, f"{path.name} iteration {i}") for i, f in files.items()]
    return [(checkpoint_path(spec), spec)]  # CheckpointError naming spec when missing


def env_kwargs(env: str, cfg: schema.HeatmapConfig) -> dict[str, Any]:
    """The env's object arguments: ``num_objects``, else the first run's own, else the default."""
    if cfg.num_objects is not None:
        return object_kwargs(env, "free_play", cfg.num_objects)
    for spec in cfg.checkpoints:
        saved = Path(spec) / "config.yaml"
        if Path(spec).is_dir() and saved.is_file():
            section = OmegaConf.load(saved).env
            if env == "playground" and "objects" in section:
                return {"objects": list(section.objects)}
            if env == "construction" and "num_blocks" in section:
                return {"num_blocks": int(section.num_blocks)}
    return {}


def draw(raw: DictConfig, out_dir: Path) -> None:
    cfg: schema.HeatmapConfig = common.load(raw)  # exits naming the key of a bad value
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    device = runs.resolve_device(cfg.device)

    # Every checkpoint loaded and checked (one env) before anything is drawn.
    try:
        files = [f for spec in cfg.checkpoints for f in checkpoint_files(spec, cfg.iterations)]
        models = [load_world_model(f, map_location=device) for f, _ in files]
    except ValueError as err:  # CheckpointError too
        raise ConfigError(f"checkpoint error: {err}") from None
    envs = {m.checkpoint_extra.get("env") for m in models}
    if len(envs) != 1 or None in envs:
        named = ", ".join(f"{f} ({m.checkpoint_extra.get('env')})" for (f, _), m in zip(files, models, strict=True))
        raise ConfigError(f"checkpoint error: checkpoints must all be of one env, got {named}")
    env_name = envs.pop()
    kwargs = env_kwargs(env_name, cfg)
    try:
        env = heatmaps.make_heatmap_env(env_name, seed=cfg.seed, **kwargs)
    except ValueError as err:
        raise ConfigError(f"config error: {err}") from None
    state = heatmaps.recorded_state(env)
    OmegaConf.save(OmegaConf.structured(cfg), out_dir / "config.yaml")

    bin_size = cfg.bin_size
    half = cfg.half_extent
    cells = cfg.resolved("cells")
    if cells is not None:  # cells per side: the bin from the grid's side
        half = half or (heatmaps.CONSTRUCTION_SIDE / 2 if env_name == "construction"
                        else _floor_half_size())
        bin_size = 2 * half / cells
    settings = {"bin_size": bin_size, "num_actions": cfg.resolved("num_actions"), "half_extent": half,
                "velocity": cfg.velocity, "reduction": cfg.reduction,
                "chunk_size": cfg.chunk_size, "seed": cfg.seed, "compile": cfg.resolved("compile")}
    print(f"heatmaps: {len(files)} checkpoint(s) of {env_name} -> {out_dir}")
    results, rows = [], []
    for index, ((file, label), model) in enumerate(zip(files, models, strict=True)):
        try:
            result = heatmaps.disagreement_heatmap(model, state, env=env, **settings)
        except (ValueError, RuntimeError) as err:  # e.g. an MLP of another object count
            raise ConfigError(f"checkpoint error: {file}: {str(err).splitlines()[0]}") from None
        iteration = model.checkpoint_extra.get("iteration")
        result.meta.update({"checkpoint": str(file), "iteration": iteration})
        png = out_dir / f"heatmap_{index:02d}_{_slug(label)}.png"
        heatmap_figures.plot_heatmap(result, png, title=f"{label} ({env_name})")
        results.append(result)
        rows.append({"label": label, "png": png.name, **result.summary()})
        print(f"  {label}: {result.values.shape[1]} x {result.values.shape[0]} cells x "
              f"{result.num_actions} actions in {result.seconds:.1f} s, disagreement "
              f"{result.values.min():.4g} .. {result.values.max():.4g} (mean {result.values.mean():.4g})")
    env.close()
    heatmap_figures.plot_heatmap_panel(results, [r["label"] for r in rows], out_dir / "heatmaps_panel.png",
                                shared_scale=cfg.shared_scale,
                                title=f"ensemble disagreement, {env_name}, seed {cfg.seed}")
    (out_dir / "heatmaps.json").write_text(json.dumps(
        {"env": env_name, "seed": cfg.seed, "env_kwargs": kwargs, "budget": cfg.budget,
         "heatmaps": rows}, indent=2))
    print(f"wrote {len(rows)} heatmap(s), heatmaps_panel.png and heatmaps.json to {out_dir}")


def _floor_half_size() -> float:
    from ceeus_torchrl.envs.playground import ARENA_SIZE

    return ARENA_SIZE


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")[:60]


if __name__ == "__main__":
    runs.launch(main)  # a command line Hydra cannot compose exits in one line
