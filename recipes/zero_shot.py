"""CEE-US zero-shot downstream tasks (the extrinsic phase), top to bottom.

The frozen free-play ensemble and the iCEM planner solve a task from its reward
function alone, with the planner settings of the paper's Table S4, for object
counts that free play never saw. Prints a success-rate table and writes it as
JSON and Markdown into the output directory. The config is
``schema.ZeroShotConfig``; each ``task=`` option holds the task's values
from the library's registry (``--cfg job`` prints them).

    python recipes/zero_shot.py env=construction task=stack checkpoint=RUN_DIR
    python recipes/zero_shot.py env=playground task=push checkpoint=RUN_DIR num_objects=6
    python recipes/zero_shot.py env=playground task=push checkpoint=pretrained:playground
    python recipes/zero_shot.py task=stack model=ground_truth episodes=5  # the simulator plans
"""

from __future__ import annotations

# ceeus_torchrl first: it picks the headless MuJoCo GL backend, which mujoco reads
# once when it is imported (torchrl imports it).
import ceeus_torchrl  # noqa: F401

# isort: split

import dataclasses
import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from schemas import common
from schemas import zero_shot as schema
from tqdm import tqdm

from ceeus_torchrl import evaluation, runs, video
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.models import checkpoint_path

# The schema and one task option per registered task, generated from the library.
schema.register_zero_shot()


@hydra.main(version_base="1.3", config_path="config", config_name="zero_shot")
def main(raw: DictConfig) -> None:
    out_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    with runs.one_line_errors(out_dir):  # and an output_dir left empty is removed
        zero_shot(raw, out_dir)


def zero_shot(raw: DictConfig, out_dir: Path) -> None:
    cfg: schema.ZeroShotConfig = common.load(raw)  # exits naming the key of a bad value
    task = cfg.task.definition
    # The planner after planner.profile, resolved once, so config.yaml holds what runs
    # (--cfg job prints the config as composed, before this resolution).
    cfg = common.resolve_planner(cfg, task, HydraConfig.get().overrides.task)
    if cfg.video:
        video.require_rendering("video=true")
    device = runs.resolve_device(cfg.device)
    runs.seed_everything(cfg.seed)

    # The episodes: episode e has seed cfg.seed + e, as in evaluate.py.
    spec = cfg.task_spec()
    steps = cfg.task.episode_length or task.episode_length(cfg.num_objects)
    worker = evaluation.EpisodeWorker(
        dataclasses.asdict(cfg.planner), compile=cfg.planner_options.compile,
        matmul_dtype=cfg.planner_options.matmul_dtype,
        device=str(device), threads=cfg.num_threads)
    if cfg.model == "ground_truth":  # the simulator itself plans (threads: cfg.num_threads)
        checkpoint, method, iteration = (evaluation.GROUND_TRUTH,
                                         evaluation.GROUND_TRUTH_METHOD, None)
    else:
        try:  # a missing or corrupt file, a model of the other env, an MLP asked for a new count
            checkpoint = str(checkpoint_path(cfg.checkpoint))
            model = worker.model(checkpoint, spec)
        except ValueError as err:
            raise ConfigError(f"checkpoint error: {err}") from None
        method, iteration = model.config["class"], model.checkpoint_extra.get("iteration")
    OmegaConf.save(OmegaConf.structured(cfg), out_dir / "config.yaml")
    episodes = [evaluation.Episode(checkpoint, method, checkpoint, None, iteration, spec, e,
                                   cfg.seed + e, steps) for e in range(cfg.episodes)]

    print(f"zero-shot: {len(episodes)} episode(s) of {cfg.task.name} ({cfg.num_objects} objects, "
          f"{steps} steps), {method} -> {out_dir}")
    # A bar over env steps (an episode takes minutes), with the scores so far.
    bar = tqdm(total=len(episodes) * steps, desc=f"zero-shot {cfg.task.name}", unit="step")
    frames, scores = [], []

    def on_step(env_, td) -> None:
        bar.update(1)
        if cfg.video and len(scores) == 0 and len(frames) < cfg.video_steps:
            frames.append(env_.base_env.render())  # the first video_steps frames of episode 0

    for e in episodes:
        scores.append(worker.play(e, callback=on_step)["score"])
        bar.update(len(scores) * steps - bar.n)  # an episode whose score is settled stops early
        bar.set_postfix_str(f"episode {len(scores)}/{len(episodes)}, "
                            f"mean success {sum(scores) / len(scores):.3f}")
    bar.close()
    worker.close()
    if frames:
        video.save_video(frames, out_dir / cfg.task.name)  # MP4 where TorchRL can, else GIF

    write_results(cfg, task, method, checkpoint, iteration, episodes, scores, out_dir)

def write_results(cfg: schema.ZeroShotConfig, task, method: str, checkpoint: str,
                  iteration: int | None, episodes: list, scores: list[float], out_dir: Path) -> None:
    """``results.json`` (every score and seed) and ``results.md`` (the one-row table)."""
    mean, stderr = evaluation.mean_stderr(scores)
    steps = episodes[0].steps
    result = {
        "env": cfg.env, "task": cfg.task.name, "num_objects": cfg.num_objects,
        "episode_length": steps, "reward_form": cfg.task.reward_form,
        "success_form": cfg.task.success_form, "planner_profile": cfg.planner.profile,
        "model": method, "checkpoint": checkpoint, "checkpoint_iteration": iteration,
        "episodes": len(scores), "seeds": [e.seed for e in episodes],
        "scoring": task.scoring, "counting": cfg.task.counting, "success_mean": mean, "success_stderr": stderr,
        "scores": scores,
    }
    (out_dir / "results.json").write_text(json.dumps(result, indent=2))
    table = (
        "| env | task | objects | model | episodes | success (mean ± s.e.) |\n"
        "|---|---|---|---|---|---|\n"
        f"| {cfg.env} | {cfg.task.name} | {cfg.num_objects} | {method} "
        f"| {len(scores)} | {mean:.3f} ± {stderr:.3f} |\n"
        f"\nScoring: {task.scoring}; {evaluation.COUNTING_RULES[cfg.task.counting]}.\n"
    )
    (out_dir / "results.md").write_text(table)
    print(table)
    print(f"wrote {out_dir / 'results.json'} and {out_dir / 'results.md'}")


if __name__ == "__main__":
    runs.launch(main)  # a command line Hydra cannot compose exits in one line
