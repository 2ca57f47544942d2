"""Zero-shot evaluation of free-play runs: the paper's Tables S5/S6 and Fig. S10, top to bottom.

Every checkpoint of every given free-play run (or a chosen subset of
iterations) plays every given task and object count with its planner (the
original configs by default, Table S4 with ``planner.profile=paper``).
Episodes are independent; with more than one worker they run on Ray actors
(a local cluster on 127.0.0.1 unless ``ray.address`` names one), each of
which reads every checkpoint once. Each finished episode is appended to
``episodes.jsonl`` at once, so a killed evaluation, run again with the same
``output_dir``, plays only the episodes it had not finished. Writes
``results.json``, ``results.md`` (a row per task, a column per method: mean
± standard error across seeds; then the runs' free-play interaction
metrics), ``success_curves.png`` (success against free-play iteration, a
line per method) and ``interaction_metrics.png``. The config is
``schema.EvaluateConfig``.

    python recipes/evaluate.py runs=[runs/cee_us/a,runs/cee_us/b] tasks=[push,push:6]
    python recipes/evaluate.py runs=[RUN] tasks=[stack:2,stack:3] iterations=[100,300] episodes=20
    python recipes/evaluate.py output_dir=runs/evaluate/x runs=[RUN] tasks=[push]  # resumes x
    python recipes/evaluate.py runs=[ground_truth,RUN] tasks=[push]  # the simulator as the model too
    python recipes/evaluate.py runs=[ground_truth,do_nothing] env=construction tasks=[stack:2] episodes=5
"""

from __future__ import annotations

# ceeus_torchrl first: it picks the headless MuJoCo GL backend, which mujoco reads
# once when it is imported (torchrl imports it).
import ceeus_torchrl  # noqa: F401

# isort: split

import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from schemas import common
from schemas import evaluate as schema
from tqdm import tqdm

from ceeus_torchrl import collection, evaluation, runs
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.runs import one_line_errors

schema.register_evaluate()


def play(episodes: Sequence[evaluation.Episode], cfg: schema.EvaluateConfig,
         on_step=None) -> Iterator[dict]:
    """Each episode's result row, as it finishes: in this process (``on_step(env, td)``
    after every env step) or on Ray actors."""
    worker_args = {"planner": cfg.planner_settings, "compile": cfg.planner_options.compile,
                   "matmul_dtype": cfg.planner_options.matmul_dtype, "device": cfg.device,
                   "threads": cfg.worker_threads}
    workers = min(cfg.workers, len(episodes))
    if workers <= 1 and cfg.ray.address is None:
        worker = evaluation.EpisodeWorker(**worker_args)
        try:
            for episode in episodes:
                yield worker.play(episode, callback=on_step)
        finally:
            worker.close()
        return
    collection.require_ray("evaluate.py with workers > 1")
    import ray
    from ray.util import ActorPool

    threads = cfg.worker_threads
    ray.init(**collection.ray_init_config(cfg.ray, workers * threads, threads))
    try:
        actor = ray.remote(num_cpus=cfg.worker_threads)(evaluation.EpisodeWorker)
        pool = ActorPool([actor.remote(**worker_args) for _ in range(max(workers, 1))])
        # Episodes come checkpoint by checkpoint: each actor reads a checkpoint once.
        yield from pool.map_unordered(lambda a, e: a.play.remote(e), episodes)
    finally:
        ray.shutdown()


@hydra.main(version_base="1.3", config_path="config", config_name="evaluate")
def main(raw: DictConfig) -> None:
    out_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    with one_line_errors(out_dir):  # and an output_dir left empty is removed
        evaluate(raw, out_dir)


def episodes_to_play(cfg: schema.EvaluateConfig) -> tuple[list, list, list]:
    """The runs, task specs and episodes of the evaluation, all checked before any plays."""
    try:
        runs = [evaluation.describe_run(r) for r in cfg.runs]
        # ground_truth and do_nothing take the env of the other runs or env=.
        envs = sorted({str(r["env"]) for r in runs if r["env"] is not None}
                      | ({cfg.env} if cfg.env else set()))
        if not envs:
            raise ValueError("runs of ground_truth or do_nothing alone: name their env with "
                             "env=playground, env=construction or env=robodesk")
        if len(envs) != 1:
            raise ValueError(f"runs: all runs (and env=) must be of one env, got {envs}")
        specs = [evaluation.parse_task(envs[0], t, cfg.forms, cfg.counting) for t in cfg.tasks]
        for spec in specs:
            evaluation.task_planner(spec, cfg.planner_settings)
        episodes = evaluation.episodes_for(runs, specs, iterations=cfg.iterations,
                                           episodes=cfg.episodes, seed=cfg.seed,
                                           episode_length=cfg.episode_length)
    except ValueError as err:
        raise ConfigError(f"config error: {err}") from None
    if not episodes:
        raise ConfigError("config error: tasks: no run can play these object counts "
                                "(the MLP baseline plays only its free-play count)")

    return runs, specs, episodes


def check_rows_fit(played: dict, episodes: list, results_file: Path) -> None:
    """Refuse rows of the same episodes played with another length, other forms or
    scored under another counting rule."""
    # A task's own defaults may have changed since (its episode length, its published
    # forms): the rows record what they played. Rows without a counting rule are older
    # than the option and were scored in a row (consecutive).
    for e in episodes:
        row = played.get(e.key)
        if row is None:
            continue
        had = (row.get("steps"), row.get("reward_form"), row.get("success_form"),
               row.get("counting", "consecutive"))
        now = (e.steps, e.spec.reward_form, e.spec.success_form, e.spec.counting)
        if had != now:
            raise ConfigError(
                f"config error: {results_file} holds {e.spec.task}:{e.spec.num_objects} episodes "
                f"of {had[0]} steps, {had[1]}/{had[2]} forms, counting={had[3]}, not {now[0]} "
                f"steps, {now[1]}/{now[2]}, counting={now[3]}; choose another output_dir")


def evaluate(raw: DictConfig, out_dir: Path) -> None:
    cfg: schema.EvaluateConfig = common.load(raw)  # exits naming the key of a bad value
    torch.set_num_threads(cfg.worker_threads)

    runs, specs, episodes = episodes_to_play(cfg)

    # Resume: the episodes already in episodes.jsonl, if played with these settings.
    settings = {"forms": cfg.forms, "planner": cfg.planner_settings, "seed": cfg.seed,
                "episode_length": cfg.episode_length, "matmul_dtype": cfg.planner_options.matmul_dtype}
    fingerprint = evaluation.settings_fingerprint(settings)
    results_file = out_dir / "episodes.jsonl"
    done = evaluation.read_results(results_file)
    if any(r.get("settings") != fingerprint for r in done):
        raise ConfigError(
            f"config error: {results_file} holds episodes played with other settings "
            "(forms, planner, seed, episode_length or matmul_dtype); choose another output_dir")
    played = {r["key"]: r for r in done}
    check_rows_fit(played, episodes, results_file)
    OmegaConf.save(OmegaConf.structured(cfg), out_dir / "config.yaml")
    finished = set(played)
    todo = [e for e in episodes if e.key not in finished]
    print(f"evaluate: {len(episodes)} episodes ({len(episodes) - len(todo)} already played) "
          f"of {len(runs)} run(s) x {len(specs)} task(s) -> {out_dir}")

    # A bar over env steps (an episode takes minutes); in-process it moves every step.
    total = sum(e.steps for e in episodes)
    progress = tqdm(total=total, initial=total - sum(e.steps for e in todo),
                    desc="zero-shot episodes", unit="step")
    steps_of = {e.key: e.steps for e in todo}
    count, finished_steps = 0, progress.n
    try:
        for row in play(todo, cfg, on_step=lambda env_, td: progress.update(1)):
            evaluation.append_result(results_file, {**row, "settings": fingerprint})
            count += 1
            finished_steps += steps_of[row["key"]]
            progress.update(finished_steps - progress.n)  # settled episodes stop early
            progress.set_postfix_str(f"{count}/{len(todo)} episodes played")
    except KeyboardInterrupt:
        progress.close()
        raise ConfigError(f"stopped: the finished episodes are in {results_file}; "
                                "the same command resumes") from None
    progress.close()

    # The tables and curves of the episodes asked for.
    wanted = {e.key for e in episodes}
    rows = [r for r in evaluation.read_results(results_file) if r["key"] in wanted]
    summary = evaluation.summarise(rows)
    interaction = evaluation.interaction_summary(runs)
    (out_dir / "results.json").write_text(json.dumps(
        {"settings": settings, "runs": runs, "tasks": [vars(s) for s in specs], **summary,
         "interaction": interaction}, indent=2))
    table = evaluation.markdown_table(summary, cfg.counting)
    evaluation.plot_curves(summary, out_dir / "success_curves.png")
    if interaction:  # the runs' own free-play interaction metrics, beside their success
        table += "\n" + evaluation.interaction_table(interaction)
        evaluation.plot_interaction(interaction, out_dir / "interaction_metrics.png")
    (out_dir / "results.md").write_text(table)
    print(table)
    print(f"wrote {out_dir / 'results.md'}, results.json and episodes.jsonl")


if __name__ == "__main__":
    runs.launch(main)  # a command line Hydra cannot compose exits in one line
