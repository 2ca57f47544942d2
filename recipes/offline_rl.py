"""Offline RL on free-play data (paper §C.5, Table S8), top to bottom.

For every task and every dataset (a free-play run of ``cee_us.py``): the
run's transitions become goal-conditioned transitions (the flat state, in
CONSTRUCTION with the blocks' positions relative to the end effector; one
desired goal per episode from the task's sampler; Eq. S9's sparse reward),
put in TorchRL's ``HERReplayBuffer`` (PLAYGROUND: strategy ``future``,
``replay_k`` 4) or a plain replay buffer; TorchRL's ``CQLLoss`` trains a
goal-conditioned actor and twin critics with Table S8a's settings. Every
``eval_every`` gradient steps the policy plays fixed episodes in the real
env; the best evaluation selects the policy (early stopping), and training
stops after ``patience`` evaluations without improvement. The selected
policy and random actions then play other, fixed episodes: their success is
the comparison table (``results.json``, ``results.md``): tasks x datasets.

Each task x dataset trains in ``output_dir/<task>/<label>/``, with its
TorchRL logger's scalars, atomic checkpoints (every evaluation) and, once
done, ``policy.pt`` (the selected actor) and ``result.json``. The first
Ctrl-C (or SIGTERM) saves the current step and stops; the same command with
that ``output_dir=`` resumes exactly where it stopped (on the same device)
and skips what is done.

    python recipes/offline_rl.py env=playground tasks=[reach_agent,move_object] \\
        datasets=[runs/cee_us/pg_cee_us,runs/cee_us/pg_random]
    python recipes/offline_rl.py env=construction tasks=[reach_ee] datasets=[runs/x] budget=smoke
"""

from __future__ import annotations

# ceeus_torchrl first: it picks the headless MuJoCo GL backend, which mujoco reads
# once when it is imported (torchrl imports it).
import ceeus_torchrl  # noqa: F401

# isort: split

import dataclasses
import json
import logging
import re
import sys
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from schemas import common
from schemas import offline_rl as schema
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from ceeus_torchrl import runs
from ceeus_torchrl.envs import ENV_CLASSES
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.evaluation import mean_stderr
from ceeus_torchrl.models import CheckpointError, atomic_torch_save, read_checkpoint
from ceeus_torchrl.offline import (
    CQLTrainer,
    GoalObservation,
    goal_transitions,
    make_cql_loss,
)
from ceeus_torchrl.offline.data import DESIRED_GOAL, OBSERVATION, make_goal_buffer
from ceeus_torchrl.offline.evaluation import episode_seeds, evaluate_policy
from ceeus_torchrl.sections import EnvSection
from ceeus_torchrl.tasks import get_task

schema.register_offline_rl()
log = logging.getLogger("cee_us")

CHECKPOINT_FORMAT = "ceeus_torchrl/offline_rl_resume/1"
POLICY_FORMAT = "ceeus_torchrl/offline_policy/1"
TEST_SEED_OFFSET = 1_000_000  # the test episodes' seeds lie far from the selection episodes'
SETTINGS_KEPT_ON_RESUME = ("device", "num_threads", "logger", "wandb", "output_dir")


@hydra.main(version_base="1.3", config_path="config/offline", config_name="offline_rl")
def main(raw: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    with runs.one_line_errors(run_dir), runs.StopSignals() as stop:
        offline_rl(common.load(raw), run_dir, stop)


def offline_rl(cfg: schema.OfflineRLConfig, run_dir: Path, stop: runs.StopSignals) -> None:
    # ------------------------------------------------------------ the datasets
    datasets = [load_dataset(Path(d), cfg.env) for d in cfg.datasets]
    if len({json.dumps(d["env_kwargs"], sort_keys=True) for d in datasets}) > 1:
        raise ConfigError("config value datasets is invalid: the runs hold different "
                                "objects (" + "; ".join(f"{d['path']}: {d['env_kwargs']}"
                                                        for d in datasets) + ")")
    size = cfg.transitions or min(len(d["transitions"]) for d in datasets)
    for d in datasets:
        if len(d["transitions"]) < size:
            raise ConfigError(
                f"config value transitions={size} is invalid: {d['path']} holds only "
                f"{len(d['transitions'])} transitions")
    for d, label in zip(datasets, cfg.labels or dataset_labels(datasets), strict=True):
        d["label"] = label
    if len({safe_name(d["label"]) for d in datasets}) < len(datasets):
        raise ConfigError("config value labels is invalid: two labels give the same "
                                "folder name; give labels that differ in letters or digits")
    check_resumable(cfg, run_dir)
    check_same_data(run_dir, size, datasets)
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    device = runs.resolve_device(cfg.device)

    run_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    write_atomic(run_dir / "datasets.json", json.dumps(data_record(size, datasets), indent=1))
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    with runs.log_file(run_dir / "offline_rl.log"), logging_redirect_tqdm():
        log.info("offline RL in %s: %d transitions of each of %s", run_dir, size,
                 ", ".join(f"{d['label']} ({d['path']})" for d in datasets))
        results = []
        try:
            for task in cfg.tasks:
                for dataset in datasets:
                    results.append(train_and_test(cfg, task, dataset, size, device, run_dir, stop))
        except runs.StopRequested:
            log.info("stopped; resume with: python %s output_dir=%s", sys.argv[0], run_dir)
            raise SystemExit(stop.exit_status) from None
        write_table(results, cfg, run_dir)


def load_dataset(path: Path, env: str) -> dict[str, Any]:
    """A free-play run's transitions, env objects and method name."""
    saved, transitions = runs.free_play_data(path)
    if saved["env"]["name"] != env:
        raise ConfigError(f"config value datasets is invalid: {path} is a "
                                f"{saved['env']['name']} run, not env={env}")
    kwargs = {k: v for k, v in saved["env"].items()
              if k not in {f.name for f in dataclasses.fields(EnvSection)}}
    method = runs.method_name(saved["policy"], saved["model"]["name"],
                                 saved.get("intrinsic_reward", {}).get("name", "disagreement"))
    return {"path": str(path), "transitions": transitions, "env_kwargs": kwargs,
            "method": method, "seed": saved["seed"]}


def dataset_labels(datasets: list[dict[str, Any]]) -> list[str]:
    """The method of each dataset, with its free-play seed where methods repeat."""
    methods = [d["method"] for d in datasets]
    labels = [m if methods.count(m) == 1 else f"{m}, seed {d['seed']}"
              for m, d in zip(methods, datasets, strict=True)]
    if len(set(labels)) < len(labels):
        raise ConfigError("config value labels is needed: two datasets share a method and "
                                "a seed; give labels=[...]")
    return labels


def check_resumable(cfg: schema.OfflineRLConfig, run_dir: Path) -> None:
    """A run directory continues only the same settings (devices and loggers aside)."""
    saved_file = run_dir / "config.yaml"
    if not saved_file.is_file():
        return
    saved = runs.flat_config(OmegaConf.to_container(OmegaConf.load(saved_file)))
    now = runs.flat_config(OmegaConf.to_container(OmegaConf.structured(cfg)))
    differ = [f"{k}: the run has {saved.get(k)!r}, the command line gives {now.get(k)!r}"
              for k in sorted(saved.keys() | now.keys())
              if k.split(".")[0] not in SETTINGS_KEPT_ON_RESUME and saved.get(k) != now.get(k)]
    if differ:
        raise ConfigError("cannot resume the run in output_dir with different settings "
                                "(start a new output_dir instead):\n  " + "\n  ".join(differ))


def data_record(size: int, datasets: list[dict[str, Any]]) -> dict[str, Any]:
    """What the run trains on: the transitions per dataset and each run's size."""
    return {"transitions": size,
            "datasets": {d["path"]: len(d["transitions"]) for d in datasets}}


def check_same_data(run_dir: Path, size: int, datasets: list[dict[str, Any]]) -> None:
    """A resumed run trains on the data it started with (a free-play run may have grown)."""
    saved_file = run_dir / "datasets.json"
    if saved_file.is_file() and json.loads(saved_file.read_text()) != data_record(size, datasets):
        raise ConfigError(
            f"cannot resume the run in output_dir: its datasets have changed since it started "
            f"(it recorded {saved_file.read_text().strip()}); start a new output_dir or give "
            "transitions= as the run had it")


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def train_and_test(cfg: schema.OfflineRLConfig, task_name: str, dataset: dict[str, Any], size: int,
                   device: torch.device, run_dir: Path, stop: runs.StopSignals) -> dict[str, Any]:
    """Train CQL for one task on one dataset (or resume, or read the finished result)."""
    out = run_dir / task_name / safe_name(dataset["label"])
    if (out / "result.json").is_file():
        log.info("%s on %s: done before, %s", task_name, dataset["label"], out / "result.json")
        return json.loads((out / "result.json").read_text())
    stop.check()
    out.mkdir(parents=True, exist_ok=True)
    task = get_task(cfg.env, task_name)
    steps, eval_every = cfg.resolved("steps"), cfg.resolved("eval_every")
    runs.seed_everything(cfg.seed)

    # --------------------------------------------------- data, agent, real env
    data, buffer, trainer, env = agent_and_data(cfg, task, dataset, size, device)
    actor, length = trainer.loss.actor_network, env.base_env.max_episode_steps
    selection = episode_seeds(cfg.eval_seed, cfg.resolved("eval_episodes"))

    # What a checkpoint holds besides the trainer: the losses summed since the last evaluation
    # (their means are logged there), the evaluations, the best one and its actor's weights.
    state = {"step": 0, "loss_sums": {}, "loss_steps": 0, "history": [], "best": None,
             "best_actor": None, "stale": 0, "stopped_early": False}
    checkpoint = out / "checkpoint.pt"
    logger_state = None
    if checkpoint.is_file():
        state = load_checkpoint(checkpoint, trainer)
        logger_state = state.pop("logger", None)  # the same logger goes on (a W&B run too)
        runs.truncate_csv_logs(out / "logs", state["step"] + 1)
        log.info("%s on %s: resuming at gradient step %d", task_name, dataset["label"], state["step"])
    logger = runs.make_logger(cfg.logger, out, logger_state, wandb=cfg.wandb)

    # ------------------------------------------------------------- train
    bar = tqdm(total=steps, initial=state["step"], desc=f"CQL {task_name} / {dataset['label']}",
               unit="step", dynamic_ncols=True)
    sums = state["loss_sums"]
    try:
        while state["step"] < steps and not state["stopped_early"]:
            for key, value in trainer.step(batch_on(buffer.sample(), device)).items():
                sums[key] = sums.get(key, 0) + value
            state["step"] += 1
            state["loss_steps"] += 1
            bar.update()
            if state["step"] % eval_every == 0 or state["step"] == steps:
                success = float(np.mean(evaluate_policy(env, actor, selection, length)))
                select(state, success, actor, logger, patience=cfg.patience, steps=steps)
                bar.set_postfix(success=f"{success:.2f}", best=f"{state['best']['success']:.2f}")
                save_checkpoint(checkpoint, trainer, state, runs.logger_state(logger, cfg.logger))
            stop.check()
    except runs.StopRequested:
        bar.close()
        env.close()
        save_checkpoint(checkpoint, trainer, state, runs.logger_state(logger, cfg.logger))
        log.info("%s on %s: saved gradient step %d", task_name, dataset["label"], state["step"])
        raise
    bar.close()

    # ------------------------------------------- the selected policy, tested
    return test_selected(cfg, task_name, dataset, size, env, actor, state, data, out)


def agent_and_data(cfg: schema.OfflineRLConfig, task, dataset: dict[str, Any], size: int,
                   device: torch.device) -> tuple:
    """The goal-relabelled transitions, their HER buffer, the CQL trainer and the real env
    with goal observations (whose set-up constants the goal sampler also reads)."""
    relative = cfg.with_relative_positions
    base = ENV_CLASSES[cfg.env](task=task, device=device, **dataset["env_kwargs"])
    data = goal_transitions(dataset["transitions"][:size], task, probe=base,
                            relative_positions=relative, rng=np.random.default_rng(cfg.seed))
    buffer = make_goal_buffer(data, task, strategy=cfg.her_strategy, replay_k=cfg.her.replay_k,
                              batch_size=cfg.cql.batch_size)
    loss = make_cql_loss(data[OBSERVATION].shape[-1], data[DESIRED_GOAL].shape[-1],
                         data["action"].shape[-1], cfg.cql, device=device)
    return data, buffer, CQLTrainer(loss, cfg.cql), TransformedEnv(base, GoalObservation(task, relative))


def select(state: dict[str, Any], success: float, actor: torch.nn.Module, logger, *,
           patience: int | None, steps: int) -> None:
    """Record an evaluation: log it with the mean losses since the last one, keep the best
    actor, and stop early after ``patience`` evaluations without improvement."""
    sums = state["loss_sums"]
    record = {"step": state["step"], "success": success,
              **{k: float(v) / state["loss_steps"] for k, v in sums.items()}}
    sums.clear()
    state["loss_steps"] = 0
    state["history"].append(record)
    for key, value in record.items():
        if key != "step":
            logger.log_scalar(key if key == "success" else f"train/{key}", value, step=state["step"])
    if state["best"] is None or success > state["best"]["success"]:
        state["best"], state["stale"] = record, 0
        state["best_actor"] = {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()}
    else:
        state["stale"] += 1
    state["stopped_early"] = (patience is not None and state["stale"] >= patience
                              and state["step"] < steps)


def test_selected(cfg: schema.OfflineRLConfig, task_name: str, dataset: dict[str, Any], size: int,
                  env, actor: torch.nn.Module, state: dict[str, Any], data, out: Path) -> dict[str, Any]:
    """The selected policy and random actions on the test episodes; the saved result."""
    relative, length = cfg.with_relative_positions, env.base_env.max_episode_steps
    actor.load_state_dict(state["best_actor"])
    test = episode_seeds(cfg.eval_seed + TEST_SEED_OFFSET, cfg.resolved("test_episodes"))
    scores = evaluate_policy(env, actor, test, length)
    random_scores = evaluate_policy(env, None, test, length)
    env.close()
    atomic_torch_save({"format": POLICY_FORMAT, "actor": state["best_actor"],
                       "observation_dim": data[OBSERVATION].shape[-1],
                       "goal_dim": data[DESIRED_GOAL].shape[-1],
                       "action_dim": data["action"].shape[-1],
                       "cql": dataclasses.asdict(cfg.cql), "relative_positions": relative,
                       "env": cfg.env, "task": task_name, "step": state["best"]["step"]},
                      out / "policy.pt")
    mean, stderr = mean_stderr(scores)
    random_mean, random_stderr = mean_stderr(random_scores)
    result = {
        "task": task_name, "dataset": dataset["label"], "run": dataset["path"],
        "method": dataset["method"], "transitions": size, "her": cfg.her_strategy,
        "gradient_steps": state["step"], "stopped_early": state["stopped_early"],
        "selected_step": state["best"]["step"], "selection_success": state["best"]["success"],
        "success": mean, "success_stderr": stderr, "test_episodes": len(test),
        "random_success": random_mean, "random_success_stderr": random_stderr,
        "history": state["history"],
    }
    write_atomic(out / "result.json", json.dumps(result, indent=1))
    log.info("%s on %s: success %.2f ± %.2f (random actions %.2f), policy of step %d%s",
             task_name, dataset["label"], mean, stderr, random_mean, state["best"]["step"],
             ", stopped early" if state["stopped_early"] else "")
    return result


def batch_on(batch: TensorDictBase, device: torch.device) -> TensorDictBase:
    return batch if batch.device == device else batch.to(device, non_blocking=True)


def safe_name(label: str) -> str:
    """A label as a folder name (``random exploration (GNN)``: ``random_exploration_GNN``)."""
    return re.sub(r"[^\w.-]+", "_", label).strip("_") or "dataset"


def save_checkpoint(path: Path, trainer: CQLTrainer, state: dict[str, Any],
                    logger_state: dict[str, Any] | None) -> None:
    """Everything an exact resume needs (and the logger's state), written atomically."""
    # CQLLoss samples on the loss's device: on CUDA the CUDA generators matter too.
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None
    atomic_torch_save({"format": CHECKPOINT_FORMAT, **state, "trainer": trainer.state_dict(),
                       "torch_rng": torch.get_rng_state(), "cuda_rng": cuda,
                       "logger": logger_state}, path)


def load_checkpoint(path: Path, trainer: CQLTrainer) -> dict[str, Any]:
    try:
        saved = read_checkpoint(path, CHECKPOINT_FORMAT, "ceeus_torchrl offline-RL checkpoint",
                                keys=("step", "trainer", "torch_rng"))
    except CheckpointError as err:
        raise ConfigError(f"cannot resume: {err}") from None
    trainer.load_state_dict(saved.pop("trainer"))
    torch.set_rng_state(saved.pop("torch_rng"))
    cuda = saved.pop("cuda_rng", None)
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)  # exact on the same device (a CPU resume is not)
    saved.pop("format")
    return saved


def write_table(results: list[dict[str, Any]], cfg: schema.OfflineRLConfig, run_dir: Path) -> None:
    """``results.json`` and ``results.md``: test success per task (rows) and dataset (columns)."""
    labels = list(dict.fromkeys(r["dataset"] for r in results))
    summary = [{k: v for k, v in r.items() if k != "history"} for r in results]
    write_atomic(run_dir / "results.json", json.dumps(summary, indent=1))
    lines = [f"Offline RL (CQL) on {cfg.env} free-play data: test success of the selected "
             f"policy, mean ± standard error over {summary[0]['test_episodes']} episodes; "
             f"{summary[0]['transitions']} transitions per dataset, relabelling "
             f"{cfg.her_strategy}.", "",
             "| task | " + " | ".join(labels) + " | random actions |",
             "|---" * (len(labels) + 2) + "|"]
    for task in cfg.tasks:
        rows = {r["dataset"]: r for r in summary if r["task"] == task}
        first = next(iter(rows.values()))
        cells = [f"{rows[label]['success']:.2f} ± {rows[label]['success_stderr']:.2f}"
                 for label in labels]
        cells.append(f"{first['random_success']:.2f} ± {first['random_success_stderr']:.2f}")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    write_atomic(run_dir / "results.md", "\n".join(lines) + "\n")
    log.info("results: %s\n%s", run_dir / "results.md", "\n".join(lines[2:]))


if __name__ == "__main__":
    runs.launch(main)  # a command line Hydra cannot compose exits in one line
