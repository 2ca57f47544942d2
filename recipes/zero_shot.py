"""CEE-US zero-shot downstream tasks (the extrinsic phase), top to bottom.

The frozen free-play ensemble and the iCEM planner solve a task from its reward
function alone, with the planner settings of the paper's Table S4, for object
counts that free play never saw. Prints a success-rate table and writes it as
JSON and Markdown into the output directory. The config is
``configs.ZeroShotConfig``; each ``task=`` option holds the task's values
from the library's registry (``--cfg job`` prints them).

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

import configs
import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from ceeus_torchrl.metrics import episode_score
from ceeus_torchrl.models import load_world_model
from ceeus_torchrl.rewards import TaskReward
from ceeus_torchrl.tasks import get_task

# The schema and one task option per registered task, generated from the library.
configs.register_zero_shot()


def checkpoint_file(path: str) -> Path:
    """A run directory means its latest world-model checkpoint."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "model_latest.pt"
    if not path.is_file():
        raise utils.ConfigError(
            f"checkpoint={path} does not exist (give a run directory or a .pt file)"
        )
    return path


@hydra.main(version_base="1.3", config_path="config", config_name="zero_shot")
def main(raw: DictConfig) -> None:
    cfg: configs.ZeroShotConfig = configs.load(raw)  # exits naming the key of a bad value
    task = get_task(cfg.env, cfg.task.name)
    # The planner after planner.profile, resolved once, so config.yaml holds what runs
    # (--cfg job prints the config as composed, before this resolution).
    cfg = configs.resolve_planner(cfg, task, HydraConfig.get().overrides.task)
    if cfg.video:
        utils.require_rendering("video=true")
    out_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    device = utils.resolve_device(cfg.device)
    utils.seed_everything(cfg.seed)
    OmegaConf.save(OmegaConf.structured(cfg), out_dir / "config.yaml")

    path = checkpoint_file(cfg.checkpoint)
    try:  # refuses a corrupt file, a model of the other env, an MLP asked for a new count
        model = load_world_model(path, map_location=device, env=cfg.env,
                                 num_objects=cfg.num_objects)
    except ValueError as err:
        raise utils.ConfigError(f"checkpoint error: {err}") from None
    extra = model.checkpoint_extra
    model.eval()

    steps = cfg.task.episode_length
    if steps is None:  # the task's own length for the object count
        steps = task.episode_length(cfg.num_objects)
    env = utils.make_env(cfg.env, cfg.task.name, device=device, seed=cfg.seed,
                         max_episode_steps=steps, **cfg.env_kwargs())
    # Per-member rewards: the planner reduces each member's trajectory over time
    # before averaging over members (docs/method.md; matters for cost_along_trajectory=best).
    reward = TaskReward.from_env(env, member_mean=False).to(device)
    planner = utils.make_planner(cfg.planner.icem(), env, model, reward,
                                 seed=cfg.seed, compile=cfg.planner.compile,
                                 matmul_dtype=cfg.planner.matmul_dtype)

    scores, frames = [], []
    def record(env_, td) -> None:  # the first video_steps frames of episode 0
        if len(frames) < cfg.video_steps:
            frames.append(env_.base_env.render())

    for episode in tqdm(range(cfg.episodes), desc=f"zero-shot {cfg.task.name}"):
        planner.reset()
        rollout = env.rollout(steps, planner, break_when_any_done=False,
                              callback=record if cfg.video and episode == 0 else None)
        scores.append(episode_score(rollout["next", "success"].cpu(), task.scoring).item())
    if frames:
        utils.save_gif(frames, out_dir / f"{cfg.task.name}.gif")
    env.close()

    mean = sum(scores) / len(scores)
    stderr = (
        math.sqrt(sum((s - mean) ** 2 for s in scores) / (len(scores) - 1) / len(scores))
        if len(scores) > 1 else 0.0
    )
    result = {
        "env": cfg.env, "task": cfg.task.name, "num_objects": cfg.num_objects,
        "episode_length": steps, "reward_form": cfg.task.reward_form,
        "model": model.config["class"], "checkpoint": str(path),
        "checkpoint_iteration": extra.get("iteration"), "episodes": len(scores),
        "scoring": task.scoring, "success_mean": mean, "success_stderr": stderr,
        "scores": scores,
    }
    (out_dir / "results.json").write_text(json.dumps(result, indent=2))
    table = (
        "| env | task | objects | model | episodes | success (mean ± s.e.) |\n"
        "|---|---|---|---|---|---|\n"
        f"| {cfg.env} | {cfg.task.name} | {cfg.num_objects} | {model.config['class']} "
        f"| {len(scores)} | {mean:.3f} ± {stderr:.3f} |\n"
    )
    (out_dir / "results.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
