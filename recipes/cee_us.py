"""CEE-US free play (the intrinsic phase), top to bottom.

Each iteration: a TorchRL ``Collector`` runs the iCEM planner, which plans
inside the GNN ensemble for the actions its members disagree about most, in
the real MuJoCo env (``env.num_envs`` envs at once, one batched planning call
per step; ``collector=multisync|ray`` spreads the episodes over worker
processes or Ray actors, which receive the new weights after every training
phase), one round of episodes (an episode of every env) at a time; the
transitions go to a memory-mapped replay buffer in the run directory; the
ensemble is retrained on all data; interaction metrics, losses and timings
are logged, one line per iteration, under a progress bar over env steps
whose ETA counts the training time growing with the data. Checkpoints are
atomic. The first Ctrl-C (or SIGTERM) stops after the current env step and
saves everything but the unfinished episodes; a stopped run resumes exactly
where it stopped, and a finished one can be extended. The config is
``schema.FreePlayConfig`` with the paper's values from the library
(``--cfg job`` prints it as composed; ``config.yaml`` holds it as run, the
planner after ``planner.profile``).

    python recipes/cee_us.py env=construction               # paper settings
    python recipes/cee_us.py env=playground budget=smoke    # seconds on a CPU
    python recipes/cee_us.py output_dir=runs/x              # continue (or extend: env.iterations=N) a run
    python recipes/cee_us.py env=playground resume=latest   # continue the newest PLAYGROUND GNN run
    python recipes/cee_us.py env.num_envs=5                 # 5 episodes per planning call
    python recipes/cee_us.py collector=multisync collector.workers=4   # 4 local workers
"""

from __future__ import annotations

# ceeus_torchrl first: it picks the headless MuJoCo GL backend, which mujoco reads
# once when it is imported (torchrl imports it).
import ceeus_torchrl  # noqa: F401

# isort: split

import logging
import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig
from schemas import common
from schemas import free_play as schema
from tqdm.contrib.logging import logging_redirect_tqdm

from ceeus_torchrl import collection, runs, video
from ceeus_torchrl.analysis import heatmap_figures
from ceeus_torchrl.analysis.plots import plot_free_play
from ceeus_torchrl.envs import make_env
from ceeus_torchrl.errors import ConfigError

# The schema and the env / model options, generated from the library's registries.
schema.register_free_play()
log = logging.getLogger("cee_us")


@hydra.main(version_base="1.3", config_path="config", config_name="cee_us")
def main(raw: DictConfig) -> None:
    # Hydra's job directory: output_dir, or output_dir/<job number> under --multirun.
    # Hydra has created it; it is removed again if the run fails before writing to it.
    run_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    overrides = list(HydraConfig.get().overrides.task)  # this command line's key=value list
    with runs.one_line_errors(run_dir), runs.StopSignals() as stop:
        free_play(raw, run_dir, overrides, stop)


def latest_run_dir(raw: DictConfig, run_dir: Path, overrides: list[str]) -> tuple[Path, list[str]]:
    """``resume=latest``: the newest run of this env and model next to ``output_dir``, and
    the overrides that still apply to it (``env=``, ``model=``, ``intrinsic_reward=``
    picked the run; its own settings are kept)."""
    if HydraConfig.get().mode == RunMode.MULTIRUN:
        raise ConfigError("config value resume=latest is invalid with --multirun: "
                          "give each job's output_dir")
    reward = raw.intrinsic_reward.name
    found = runs.latest_run(run_dir.parent, raw.env.name, raw.model.name, reward)
    if found is None:
        which = "" if reward == "disagreement" else f" intrinsic_reward={reward}"
        raise ConfigError(
            f"resume=latest: {run_dir.parent} holds no {raw.env.name} {raw.model.name}"
            f"{which} run with a checkpoint")
    runs.remove_if_empty(run_dir)
    return found, [o for o in overrides
                   if not common.named_keys([o]) & {"env", "model", "intrinsic_reward"}]


def free_play(raw: DictConfig, run_dir: Path, overrides: list[str],
              stop: runs.StopSignals) -> None:
    if raw.resume == "latest":
        run_dir, overrides = latest_run_dir(raw, run_dir, overrides)
    resume = runs.find_resume_state(run_dir)
    resume_state, restarted = None, False
    if resume is not None:
        if raw.resume is False:
            raise ConfigError(
                f"config value resume=false is invalid: {run_dir} already holds a run; "
                "resume it (resume=auto or true) or choose another output_dir"
            )
        resume_state = runs.read_resume_state(resume)
        # The run's own saved config (its planner as resolved when it started).
        cfg = schema.resumed_config(raw, resume_state["config"], overrides)
        done = resume_state["iteration"] + bool((resume_state.get("partial") or {}).get("rounds"))
        if cfg.env.iterations < done:
            raise ConfigError(
                f"config value env.iterations={cfg.env.iterations} is invalid: the run in "
                f"{run_dir} has done {done} iterations (more extend it)")
    elif raw.resume is True:
        raise ConfigError(f"resume=true but {run_dir} holds no checkpoint to resume from")
    else:
        # Checked (exits naming the key of a bad value), its planner resolved once for
        # planner.profile: config.yaml, the hparams and the resume state hold the planner
        # that runs (--cfg job prints the config as composed, before this resolution).
        cfg = schema.new_run_config(raw, overrides)
        restarted = (run_dir / "config.yaml").is_file()  # killed before its first checkpoint
    if cfg.video:
        video.require_rendering("video=true")
    if cfg.collector.name == "ray":
        collection.require_ray()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    device = runs.resolve_device(cfg.device)

    # Valid: only now does the run write to disk.
    run_dir.mkdir(parents=True, exist_ok=True)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its storage notices are not ours
    with runs.log_file(run_dir / "cee_us.log"), logging_redirect_tqdm():
        log.info("run directory: %s", run_dir)
        if restarted:
            log.warning("%s holds a run that stopped before its first checkpoint: "
                        "starting it again from the beginning", run_dir)
            runs.truncate_csv_logs(run_dir / "logs", 0)
        try:
            run(cfg, run_dir, resume, resume_state, device, stop)
        except runs.StopRequested:  # during set-up (run saves a stop of its loop itself)
            log.info("stopped during set-up: nothing new to save")
            raise SystemExit(stop.exit_status) from None


def run(cfg: schema.FreePlayConfig, run_dir: Path, resume: Path | None, resume_state: dict | None,
        device: torch.device, stop: runs.StopSignals) -> None:
    runs.seed_everything(cfg.seed)
    with stop.immediate():  # a stop during set-up has nothing to save
        play = runs.FreePlay(cfg, run_dir, device, stop)
        if resume_state is not None:
            play.resume(resume, resume_state)
            log.info("resuming after %d iterations%s", play.iteration,
                     f" and {play.rounds} of {play.rounds_per_iteration} rounds of episodes"
                     if play.rounds else "")
        eta = runs.EtaModel(play.steps_per_iteration, cfg.env.iterations, play.steps_per_fit)
        bar = runs.RunProgress(eta, f"{cfg.method} {cfg.env.name}", steps_done=len(play.buffer),
                               trained=play.iteration)

        def after_env_step(envs: int) -> None:  # in-process collection: every step
            bar.step(envs)
            stop.check()

        play.start(on_env_step=after_env_step)
    try:
        while not play.done:
            if play.round_pending:  # ----------------------------------- collect a round
                data = play.collect_round()
                bar.collected(len(play.buffer), data.numel(), play.last_round_seconds)
                continue
            bar.training()  # ------------------------------- train on all data so far
            training = play.train()
            bar.trained_iteration(training.num_steps, training.seconds)
            metrics = play.log(training)  # ----------------------------------- log
            log.info(runs.iteration_line(play.iteration - 1, cfg.env.iterations, metrics,
                                         bar.remaining()))
            if play.checkpoint_due():
                play.checkpoint()
            if play.done or play.iteration % cfg.plot_every == 0:
                plot_free_play(play.history, run_dir / "free_play.png",
                               f"{cfg.method} free play ({cfg.env.name})")
            if cfg.heatmap_every and (play.done or play.iteration % cfg.heatmap_every == 0):
                with stop.immediate():  # minutes at the paper's bins: Ctrl-C stops it at once
                    save_heatmap(play)
    except runs.StopRequested:
        bar.close()
        play.close()
        if play.iteration == 0 and play.rounds == 0:
            log.info("stopped before the first round of episodes finished: nothing to save")
        else:
            play.checkpoint(stopped=True)  # the state the next round starts from
            log.info(stop_report(play.iteration, play.rounds, play.rounds_per_iteration,
                                 dropped=bar.bar.n - len(play.buffer) if play.single else None))
            log.info("resume with: python %s output_dir=%s", sys.argv[0], run_dir)
        raise SystemExit(stop.exit_status) from None
    bar.close()
    play.close()
    log.info("finished %d iterations (%d env steps) in %s; env.iterations=N with this "
             "output_dir extends the run", play.iteration, len(play.buffer), run_dir)
    if cfg.video and not stop.requested:
        record_free_play_video(play, stop)
    if not play.env.is_closed:  # the collector may have closed it
        play.env.close()


def save_heatmap(play: runs.FreePlay) -> None:
    """The model's uncertainty heatmap after the iteration just finished."""
    cfg, it = play.config, play.iteration
    heatmap_figures.heatmap_for_free_play(
        play.model, cfg.env.name, play.run_dir / "heatmaps" / f"heatmap_iter_{it:04d}.png",
        seed=cfg.heldout_seed, env_kwargs=cfg.env.env_kwargs(),
        title=f"{cfg.method}, {cfg.env.name}, after iteration {it}", bin_size=cfg.heatmap_bin_size)


def record_free_play_video(play: runs.FreePlay, stop: runs.StopSignals) -> None:
    """A video of the final planner in one env: the batched env's first, or a fresh one."""
    cfg = play.config
    env = play.env if play.env.batch_size == () else make_env(
        cfg.env.name, "free_play", device=play.device, seed=play.seed,
        max_episode_steps=cfg.env.episode_length, **cfg.env.env_kwargs())
    try:
        written = video.record_video(env, play.planner, cfg.video_steps,
                                     play.run_dir / "free_play", play.logger)
    except runs.StopRequested:  # the run itself is complete and saved
        log.info("stopped while recording the video: no video written")
        raise SystemExit(stop.exit_status) from None
    log.info("video: %s", written)
    if env is not play.env:
        env.close()


def stop_report(iteration: int, rounds: int, rounds_per_iteration: int,
                dropped: int | None) -> str:
    """What a stopped run saved and what it dropped, in one line."""
    text = f"stopped: saved {iteration} finished iterations"
    if rounds == rounds_per_iteration:
        text += f" and all episodes of iteration {iteration + 1}, whose training runs on resume"
    elif rounds:
        text += (f" and {rounds} of {rounds_per_iteration} rounds of episodes of iteration "
                 f"{iteration + 1}")
    if dropped is None:
        text += "; the workers' unfinished episodes are dropped (collected anew on resume)"
    elif dropped:
        text += f"; dropped the {dropped} env steps of the unfinished episodes (collected again on resume)"
    return text


if __name__ == "__main__":
    runs.launch(main)  # a command line Hydra cannot compose exits in one line
