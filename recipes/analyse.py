"""Multi-step prediction error of world-model checkpoints (supplementary §D, Fig. S6), top to bottom.

Every checkpoint predicts the same held-out episodes open loop under their
real actions, ``horizon`` steps from the start of every window, and the
mean prediction across its ensemble members is compared with the real
states (``multistep_prediction_error``). The held-out set is the env's
own, that free play tests its model on (PLAYGROUND: the directed random
policy that pushes objects; CONSTRUCTION: uniform random actions), with
env seed ``seed`` (10); by default the paper's 50 episodes and horizon 50.
Writes ``multistep_error.json`` (per checkpoint: the cumulative error per
part, the per-step curves, the no-change baseline and the one-step
held-out state error), ``multistep_error.md`` and ``multistep_error.png``
(the cumulative error over the horizon, a line per checkpoint, a panel per
part) into ``output_dir``. The config is ``schema.AnalyseConfig``.

    python recipes/analyse.py checkpoints=[runs/cee_us/gnn,runs/cee_us/mlp] labels=[GNN,MLP]
    python recipes/analyse.py checkpoints=[pretrained:playground] budget=smoke
    python recipes/analyse.py checkpoints=[RUN/checkpoints/model_iter_0100.pt] prediction=fed_back_mean
"""

from __future__ import annotations

# ceeus_torchrl first: it picks the headless MuJoCo GL backend, which mujoco reads
# once when it is imported (torchrl imports it).
import ceeus_torchrl  # noqa: F401

# isort: split

import json
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from schemas import analysis as schema
from schemas import common

from ceeus_torchrl import runs
from ceeus_torchrl.analysis.plots import plot_multistep_error
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.metrics import (
    error_table,
    heldout_episodes,
    heldout_state_error,
    multistep_prediction_error,
)
from ceeus_torchrl.models import checkpoint_path, load_world_model
from ceeus_torchrl.models.presets import ENV_DIMS
from ceeus_torchrl.tasks import get_task

schema.register_analyse()


@hydra.main(version_base="1.3", config_path="config/analysis", config_name="analyse")
def main(raw: DictConfig) -> None:
    out_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    with runs.one_line_errors(out_dir):  # and an output_dir left empty is removed
        analyse(raw, out_dir)


def model_env(model: torch.nn.Module) -> str | None:
    """The env a checkpoint's model was trained in: its record, else its state sizes."""
    env = model.checkpoint_extra.get("env")
    if env is not None:
        return str(env)
    dims = {k: model.config.get(k) for k in ("agent_dim", "object_dim", "action_dim")}
    return next((name for name, d in ENV_DIMS.items()
                 if all(d[k] == v for k, v in dims.items())), None)


def checked_models(cfg: schema.AnalyseConfig, device) -> tuple[list, str, dict]:
    """The checkpoints' models, all of one env, checked before anything is computed; their
    env, and the held-out env's arguments (CONSTRUCTION: the MLP's block count)."""
    models, envs = [], {}
    for spec in cfg.checkpoints:
        try:
            path = checkpoint_path(spec)
            model = load_world_model(path, map_location=device).eval()
        except ValueError as err:  # CheckpointError: missing, corrupt, another kind of file
            raise ConfigError(f"checkpoint error: {err}") from None
        models.append((spec, path, model))
        envs[spec] = model_env(model)
    if len(set(envs.values())) != 1 or None in envs.values():
        listed = ", ".join(f"{spec}: {env or 'unknown env'}" for spec, env in envs.items())
        raise ConfigError(f"config error: checkpoints: all checkpoints must be of one env "
                                f"(the same held-out set), got {listed}")
    env = next(iter(envs.values()))
    task = get_task(env, "free_play")
    env_kwargs = {}
    fixed = {m.config.get("num_objects") for _, _, m in models} - {None}
    if len(fixed) > 1 or (fixed and next(iter(fixed)) != task.num_objects and env != "construction"):
        raise ConfigError(
            f"config error: checkpoints: MLP models of {sorted(fixed)} objects; the {env} "
            f"held-out set has {task.num_objects}")
    if fixed and next(iter(fixed)) != task.num_objects:  # CONSTRUCTION: the MLP's block count
        env_kwargs["num_blocks"] = next(iter(fixed))
    return models, env, env_kwargs


def analyse(raw: DictConfig, out_dir: Path) -> None:
    cfg: schema.AnalyseConfig = common.load(raw)  # exits naming the key of a bad value
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    device = runs.resolve_device(cfg.device)

    models, env, env_kwargs = checked_models(cfg, device)
    labels = cfg.labels or [f"{'MLP' if 'MLP' in m.config.get('class', '') else 'GNN'}: {spec}"
                            for spec, _, m in models]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"config error: labels: must be distinct, got {labels}")

    episodes, horizon = cfg.resolved("episodes"), cfg.resolved("horizon")
    length = cfg.resolved("episode_length")
    if length is not None:
        env_kwargs["max_episode_steps"] = length
    print(f"analyse: {len(models)} checkpoint(s) of {env} on {episodes} held-out episodes "
          f"(seed {cfg.seed}), horizon {horizon} -> {out_dir}")
    start = time.perf_counter()
    heldout = heldout_episodes(env, episodes, cfg.seed, **env_kwargs)
    data_seconds = time.perf_counter() - start
    if heldout.batch_size[-1] < horizon:
        raise ConfigError(f"config error: horizon: {horizon} is longer than the held-out "
                                f"episodes ({heldout.batch_size[-1]} steps)")
    OmegaConf.save(OmegaConf.structured(cfg), out_dir / "config.yaml")

    results, rows = {}, []
    for label, (spec, path, model) in zip(labels, models, strict=True):
        start = time.perf_counter()
        result = multistep_prediction_error(model, heldout, horizon, prediction=cfg.prediction,
                                            error=cfg.error, stride=cfg.stride)
        one_step = heldout_state_error(model, heldout)
        seconds = time.perf_counter() - start
        results[label] = result
        rows.append({"label": label, "checkpoint": str(spec), "file": str(path),
                     "model": model.config.get("class"),
                     "iteration": model.checkpoint_extra.get("iteration"),
                     **result.as_dict(), "heldout_state_error": one_step, "seconds": seconds})
    settings = {"env": env, "episodes": episodes, "episode_length": int(heldout.batch_size[-1]),
                "horizon": horizon, "stride": cfg.stride or horizon, "seed": cfg.seed,
                "prediction": cfg.prediction, "error": cfg.error, "budget": cfg.budget,
                "data_seconds": data_seconds}
    (out_dir / "multistep_error.json").write_text(json.dumps(
        {"settings": settings, "results": rows}, indent=2))
    table = error_table(results) + (
        f"\nCumulative {cfg.error} error of the ensemble-mean prediction ({cfg.prediction}), "
        f"summed over {horizon} open-loop steps and the state dims of each part, mean over "
        f"{rows[0]['windows']} windows of {episodes} held-out {env} episodes (seed {cfg.seed}); "
        "raw state units.\n")
    (out_dir / "multistep_error.md").write_text(table)
    plot_multistep_error(results, out_dir / "multistep_error.png",
                         title=f"{env}: {horizon}-step open-loop prediction error "
                               f"({rows[0]['windows']} windows)")
    print(table)


if __name__ == "__main__":
    runs.launch(main)  # a command line Hydra cannot compose exits in one line
