"""CEE-US zero-shot downstream tasks (the extrinsic phase), top to bottom.

The frozen free-play ensemble and the iCEM planner solve a task from its reward
function alone, with the planner settings of the paper's Table S4, for object
counts that free play never saw. Prints a success-rate table and writes it as
JSON and Markdown into the output directory.

    python recipes/zero_shot.py env=construction task=stack checkpoint=RUN_DIR
    python recipes/zero_shot.py env=playground task=push checkpoint=RUN_DIR num_objects=6
"""

from __future__ import annotations

# utils first: it picks the headless MuJoCo GL backend, which mujoco reads once
# when it is imported (torchrl imports it).
import utils

# isort: split

import json
import math
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from ceeus_torchrl.metrics import TASK_SCORING, episode_score
from ceeus_torchrl.models import load_world_model
from ceeus_torchrl.rewards import task_reward


def validate(cfg: DictConfig) -> None:
    utils.validate_common(cfg)
    utils.validate_env(cfg.env)
    utils.check(cfg.task.env == cfg.env.name, "task", cfg.task.name,
                f"a {cfg.env.name} task (task={cfg.task.name} runs in env={cfg.task.env})")
    utils.check(not OmegaConf.is_missing(cfg, "checkpoint"), "checkpoint", "???",
                "a free-play run directory or a checkpoint file: checkpoint=RUN_DIR")
    utils.positive_int(cfg, "episodes", "")
    utils.positive_int(cfg, "video_steps", "")
    if cfg.task.episode_length is not None:
        utils.positive_int(cfg.task, "episode_length", "task.")
    utils.check(cfg.task.reward_form in ("paper", "original"), "task.reward_form",
                cfg.task.reward_form, "'paper' or 'original'")
    utils.check(isinstance(cfg.video, bool), "video", cfg.video, "true or false")
    if cfg.num_objects is not None:
        utils.check(isinstance(cfg.num_objects, int) and 1 <= cfg.num_objects <= 8,
                    "num_objects", cfg.num_objects, "an integer in 1..8")


def checkpoint_file(path: str) -> Path:
    """A run directory means its latest world-model checkpoint."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "model_latest.pt"
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint={path} does not exist (give a run directory or a .pt file)")
    return path


@hydra.main(version_base="1.3", config_path="config", config_name="zero_shot")
def main(cfg: DictConfig) -> None:
    validate(cfg)
    if cfg.video:
        utils.require_rendering("video=true")
    out_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    device = utils.resolve_device(cfg.device)
    utils.seed_everything(cfg.seed)
    OmegaConf.save(cfg, out_dir / "config.yaml", resolve=True)

    path = checkpoint_file(cfg.checkpoint)
    try:
        model = load_world_model(path, map_location=device)
    except Exception as err:  # noqa: BLE001 - report any unreadable file the same way
        raise RuntimeError(f"checkpoint {path} cannot be loaded (corrupt or not a "
                           f"ceeus_torchrl world model): {err}") from err
    extra = getattr(model, "checkpoint_extra", {}) or {}
    if extra.get("env") != cfg.env.name:
        raise ValueError(
            f"checkpoint {path} holds a model trained in {extra.get('env')!r}, "
            f"but env={cfg.env.name}"
        )
    num_objects = cfg.num_objects if cfg.num_objects is not None else cfg.task.num_objects
    trained_objects = model.config.get("num_objects")
    if trained_objects is not None and trained_objects != num_objects:
        raise ValueError(
            f"the {model.config['class']} in {path} handles exactly {trained_objects} objects "
            f"(the free-play count); num_objects={num_objects} needs the GNN model"
        )
    model.eval()

    steps = utils.task_episode_length(cfg.task, num_objects)
    env = utils.make_env(cfg.env, task=cfg.task.name, device=device, seed=cfg.seed,
                         num_objects=num_objects, max_episode_steps=steps,
                         **utils.task_env_forms(cfg.task))
    # Paper §B: each member's trajectory cost is reduced over time first, then the
    # costs are averaged over members (matters for cost_along_trajectory=best).
    reward = task_reward(cfg.task.name, member_mean=False,
                         **utils.task_reward_context(cfg.task, env)).to(device)
    planner = utils.make_planner(cfg.planner, env, model, reward, seed=cfg.seed,
                                 phase=cfg.task.name, ensemble_reduction="trajectory")

    scoring = TASK_SCORING[cfg.task.name]
    scores, frames = [], []
    def record(env_, td) -> None:  # the first video_steps frames of episode 0
        if len(frames) < cfg.video_steps:
            frames.append(env_.base_env.render())

    for episode in tqdm(range(cfg.episodes), desc=f"zero-shot {cfg.task.name}"):
        planner.reset()
        rollout = env.rollout(steps, planner, break_when_any_done=False,
                              callback=record if cfg.video and episode == 0 else None)
        scores.append(episode_score(rollout["next", "success"].cpu(), scoring).item())
    if frames:
        utils.save_gif(frames, out_dir / f"{cfg.task.name}.gif")
    env.close()

    mean = sum(scores) / len(scores)
    stderr = (
        math.sqrt(sum((s - mean) ** 2 for s in scores) / (len(scores) - 1) / len(scores))
        if len(scores) > 1 else 0.0
    )
    result = {
        "env": cfg.env.name, "task": cfg.task.name, "num_objects": num_objects,
        "episode_length": steps, "reward_form": cfg.task.reward_form,
        "model": model.config["class"], "checkpoint": str(path),
        "checkpoint_iteration": extra.get("iteration"), "episodes": len(scores),
        "scoring": scoring, "success_mean": mean, "success_stderr": stderr,
        "scores": scores,
    }
    (out_dir / "results.json").write_text(json.dumps(result, indent=2))
    table = (
        "| env | task | objects | model | episodes | success (mean ± s.e.) |\n"
        "|---|---|---|---|---|---|\n"
        f"| {cfg.env.name} | {cfg.task.name} | {num_objects} | {model.config['class']} "
        f"| {len(scores)} | {mean:.3f} ± {stderr:.3f} |\n"
    )
    (out_dir / "results.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
