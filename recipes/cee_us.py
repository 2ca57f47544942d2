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
``configs.FreePlayConfig`` with the paper's values from the library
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

import contextlib
import copy
import logging
import shutil
import sys
import time
from pathlib import Path

import configs
import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from tqdm.contrib.logging import logging_redirect_tqdm

from ceeus_torchrl import builders, collection, runs, video
from ceeus_torchrl.analysis import heatmaps
from ceeus_torchrl.analysis.plots import plot_free_play
from ceeus_torchrl.envs import make_env
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.explorers import make_scripted_explorer
from ceeus_torchrl.metrics import heldout_state_error
from ceeus_torchrl.tasks import get_task
from ceeus_torchrl.tasks.base import FreePlayTask

import utils

# The schema and the env / model options, generated from the library's registries.
configs.register_free_play()
log = logging.getLogger("cee_us")


@hydra.main(version_base="1.3", config_path="config", config_name="cee_us")
def main(raw: DictConfig) -> None:
    # Hydra's job directory: output_dir, or output_dir/<job number> under --multirun.
    # Hydra has created it; it is removed again if the run fails before writing to it.
    run_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    overrides = list(HydraConfig.get().overrides.task)  # this command line's key=value list
    with utils.one_line_errors(run_dir), runs.StopSignals() as stop:
        free_play(raw, run_dir, overrides, stop)


def free_play(raw: DictConfig, run_dir: Path, overrides: list[str],
              stop: runs.StopSignals) -> None:
    # ---------------------------------------------------------------- which run
    if raw.resume == "latest":  # the newest run of this env and model next to output_dir
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            raise ConfigError("config value resume=latest is invalid with --multirun: "
                                    "give each job's output_dir")
        reward = raw.intrinsic_reward.name
        found = utils.latest_run(run_dir.parent, raw.env.name, raw.model.name, reward)
        if found is None:
            which = "" if reward == "disagreement" else f" intrinsic_reward={reward}"
            raise ConfigError(
                f"resume=latest: {run_dir.parent} holds no {raw.env.name} {raw.model.name}"
                f"{which} run with a checkpoint")
        utils.remove_if_empty(run_dir)
        run_dir = found
        # env=, model= and intrinsic_reward= picked the run; its own settings are kept.
        overrides = [o for o in overrides
                     if not configs.named_keys([o]) & {"env", "model", "intrinsic_reward"}]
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
        cfg = utils.resumed_config(raw, resume_state["config"], overrides)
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
        cfg = utils.new_run_config(raw, overrides)
        restarted = (run_dir / "config.yaml").is_file()  # killed before its first checkpoint
    if cfg.video:
        video.require_rendering("video=true")
    if cfg.collector.name == "ray":
        collection.require_ray()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    device = utils.resolve_device(cfg.device)

    # Valid: only now does the run write to disk.
    run_dir.mkdir(parents=True, exist_ok=True)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its storage notices are not ours
    with utils.log_file(run_dir / "cee_us.log"), logging_redirect_tqdm():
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


def run(cfg: configs.FreePlayConfig, run_dir: Path, resume: Path | None, resume_state: dict | None,
        device: torch.device, stop: runs.StopSignals) -> None:
    utils.seed_everything(cfg.seed)
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
    single = cfg.collector.name == "single"
    episode_length = cfg.env.episode_length
    steps_per_iteration = cfg.env.episodes_per_iteration * episode_length
    # A round: one episode of every env (of every worker); a stop keeps the finished rounds.
    round_steps = cfg.envs_per_iteration * episode_length
    rounds_per_iteration = cfg.env.episodes_per_iteration // cfg.envs_per_iteration

    with stop.immediate():  # a stop during set-up has nothing to save
        # Environment, world model, intrinsic reward, model env and planner. With
        # collector=single this process collects: env.num_envs envs in one batched env,
        # planned for in one batched iCEM call per step. Scaled-out collectors build their
        # own envs and planners in their workers; here `env` is one env for the specs, the
        # metrics' constants and the video.
        task: FreePlayTask = get_task(cfg.env.name, "free_play")
        env = collection.make_collection_env(cfg.env.name, device=device, seed=cfg.seed,
                                             num_envs=cfg.env.num_envs if single else 1,
                                             max_episode_steps=episode_length, **cfg.env.env_kwargs())
        model = builders.make_world_model(cfg.model, env).to(device)
        trainer = builders.make_trainer(cfg.model.train, model, seed=cfg.seed)
        # The ensemble's disagreement, or (intrinsic_reward=rnd) an RND module with its
        # own trainer, trained after the world model in every iteration.
        reward = builders.make_intrinsic_reward(cfg.intrinsic_reward, model, env)
        rnd_trainer = builders.make_rnd_trainer(cfg.intrinsic_reward, reward, seed=cfg.seed)
        planner = builders.make_planner(cfg.planner.icem(), env, model, reward,
                                     seed=cfg.seed, compile=cfg.planner.compile,
                                     matmul_dtype=cfg.planner.matmul_dtype)
        # The live storage starts empty; a resumed run refills it from its checkpoint.
        shutil.rmtree(run_dir / "buffer_storage", ignore_errors=True)
        buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(
            cfg.env.iterations * steps_per_iteration, scratch_dir=run_dir / "buffer_storage"))
        # A fixed held-out set for the model's test loss, collected once per run.
        heldout = None
        if cfg.heldout_episodes > 0:
            heldout = task.heldout_episodes(cfg.heldout_episodes, cfg.heldout_seed,
                                            max_episode_steps=episode_length,
                                            **cfg.env.env_kwargs())

        at = runs.Resumed(iteration=0, rounds=0, stats={}, history=[], logger_state=None,
                           planner_state=None)
        if resume_state is not None:
            at = runs.load_resume_state(resume, resume_state, model=model, trainer=trainer,
                                         reward=reward, rnd_trainer=rnd_trainer,
                                         env=env if single else None, buffer=buffer)
            runs.truncate_csv_logs(run_dir / "logs", at.iteration)
            log.info("resuming after %d iterations%s", at.iteration,
                     f" and {at.rounds} of {rounds_per_iteration} rounds of episodes"
                     if at.rounds else "")
        iteration, rounds, history = at.iteration, at.rounds, at.history
        # The env and planner streams: the saved ones (an exact resume), else new ones.
        seed = cfg.seed
        if (iteration or rounds) and at.planner_state is None:
            seed = collection.stream_seed(cfg.seed, iteration, rounds)
            env.set_seed(seed)
            planner.set_seed(seed)
        logger = runs.make_logger(cfg.logger, run_dir, at.logger_state, wandb=cfg.wandb)
        if iteration == 0 and rounds == 0:
            logger.log_hparams(utils.hparams(cfg))

        def steps_per_fit(transitions: int) -> int:  # the world model's and the RND's
            rnd_steps = 0 if rnd_trainer is None else rnd_trainer.steps_per_fit(transitions)
            return trainer.steps_per_fit(transitions) + rnd_steps

        eta = runs.EtaModel(steps_per_iteration, cfg.env.iterations, steps_per_fit)
        bar = runs.RunProgress(eta, f"{cfg.method} {cfg.env.name}", steps_done=len(buffer),
                                   trained=iteration)

        def after_env_step(envs: int) -> None:  # in-process collection: every step
            bar.step(envs)
            stop.check()

        # policy=random is the baseline for the interaction metrics, policy=scripted the
        # env's scripted explorer (interaction-rich data): the same loop, no planning.
        if cfg.policy == "icem":
            policy = collection.PlanningPolicy(planner, model, reward)
        elif cfg.policy == "scripted":
            policy = make_scripted_explorer(cfg.env.name, seed=cfg.seed)
        else:
            policy = None
        planning = isinstance(policy, collection.PlanningPolicy)
        remaining_rounds = (cfg.env.iterations - iteration) * rounds_per_iteration - rounds
        collector = None
        if remaining_rounds > 0:
            if single:
                env.append_transform(collection.StepHook(after_env_step))
            specs = None if single else collection.worker_specs(
                env, policy, env=cfg.env, workers=cfg.collector.workers,
                threads=cfg.collector.worker_threads, seed=seed, device=device,
                model=cfg.model, planner=cfg.planner, intrinsic_reward=cfg.intrinsic_reward)
            collector = collection.make_collector(
                cfg.collector, env=env if single else None, policy=policy, specs=specs,
                device=device, frames_per_batch=round_steps,
                total_frames=remaining_rounds * round_steps, num_threads=cfg.num_threads,
                ray=cfg.ray)
        if at.planner_state is not None:  # after the collector, which calls the policy once
            planner.load_planning_state(at.planner_state)

    # What a stop saves: the generators as the next round starts (those of this process's
    # envs and planner; a scaled-out run's live in its workers), the finished rounds.
    local = (env, planner) if single else (None, None)
    boundary = runs.rng_snapshot(*local)
    stats = collection.CollectionStats(at.stats)
    saved_at = (iteration, rounds) if resume_state is not None else None
    probe = collection.base_envs(env)[0]  # the metrics' env constants
    fingerprint = collection.weights_fingerprint(model, reward) if planning else None
    rounds_iter = iter(collector) if collector is not None else None
    try:
        while iteration < cfg.env.iterations:
            if rounds < rounds_per_iteration:  # ------------------------ collect a round
                start = time.perf_counter()
                # In-process, the env stops after the step (StepHook); workers' rounds are
                # dropped at once.
                with contextlib.nullcontext() if single else stop.immediate():
                    data = next(rounds_iter)
                seconds = time.perf_counter() - start
                stats.add(data, seconds, cfg.collector.workers, fingerprint)
                buffer.extend(collection.flat_transitions(data).cpu())
                rounds += 1
                bar.collected(len(buffer), data.numel(), seconds)
                boundary = runs.rng_snapshot(*local)
                continue

            # ---------------------------------------------- train on all data so far
            bar.training()
            learners = [(model, trainer)] + ([(reward, rnd_trainer)] if rnd_trainer else [])
            before = [({k: v.clone() for k, v in module.state_dict().items()},
                       copy.deepcopy(fitter.state_dict())) for module, fitter in learners]
            start = time.perf_counter()
            try:
                # A stop rolls the training back; the resumed run trains this iteration again.
                with stop.immediate(), utils.torch_threads(cfg.model.train.num_threads):
                    result = trainer.fit(buffer, held_out=heldout)  # the workers wait meanwhile
                    rnd_result = rnd_trainer.fit(buffer) if rnd_trainer else None
            except runs.StopRequested:
                for (module, fitter), (weights, fitter_state) in zip(learners, before, strict=True):
                    module.load_state_dict(weights)
                    fitter.load_state_dict(fitter_state)
                raise
            train_time = time.perf_counter() - start
            bar.trained_iteration(result.num_steps + (rnd_result.num_steps if rnd_result else 0),
                                  train_time)
            # Every worker plans the next iteration with the new weights and normalisers.
            collection.push_weights(collector, policy)
            planned_with = fingerprint
            fingerprint = collection.weights_fingerprint(model, reward) if planning else None

            # ------------------------------------------------------------- log
            collected = buffer[iteration * steps_per_iteration:(iteration + 1) * steps_per_iteration]
            interaction = task.interaction_metrics(probe, collected, wall_check=cfg.wall_check)
            # Beside the normalised held-out loss: the error in the state's own units, which
            # compares across runs (each run's normalisers are its own).
            heldout_error = {} if heldout is None else heldout_state_error(model, heldout)
            metrics = {
                **{f"interaction/{k}": v for k, v in interaction.items()},
                **runs.train_metrics(result),
                **heldout_error,
                **runs.rnd_metrics(rnd_result),
                **stats.metrics(),
                "time/training": train_time,
                "buffer_size": len(buffer),
            }
            # The weights this iteration planned with (the resume state keeps the history).
            history.append({"iteration": iteration, **metrics, "weights_fingerprint": planned_with})
            for name, value in metrics.items():
                logger.log_scalar(name, value, step=iteration)
            log.info(runs.iteration_line(iteration, cfg.env.iterations, metrics,
                                             bar.remaining()))
            iteration, rounds, stats = iteration + 1, 0, collection.CollectionStats()
            boundary = runs.rng_snapshot(*local)
            last = iteration == cfg.env.iterations
            if last or iteration % cfg.checkpoint_every == 0:
                runs.save_checkpoint(run_dir, iteration, config=cfg, history=history, model=model,
                                      trainer=trainer, reward=reward, rnd_trainer=rnd_trainer,
                                      rng=boundary, buffer=buffer, logger=logger)
                saved_at = (iteration, 0)
            if last or iteration % cfg.plot_every == 0:
                plot_free_play(history, run_dir / "free_play.png",
                               f"{cfg.method} free play ({cfg.env.name})")
            if cfg.heatmap_every and (last or iteration % cfg.heatmap_every == 0):
                with stop.immediate():  # minutes at the paper's bins: Ctrl-C stops it at once
                    heatmaps.heatmap_for_free_play(
                        model, cfg.env.name, run_dir / "heatmaps" / f"heatmap_iter_{iteration:04d}.png",
                        seed=cfg.heldout_seed, env_kwargs=cfg.env.env_kwargs(),
                        title=f"{cfg.method}, {cfg.env.name}, after iteration {iteration}",
                        bin_size=cfg.heatmap_bin_size)
    except runs.StopRequested:
        bar.close()
        if collector is not None:
            collection.shutdown_collector(collector)
        if iteration == 0 and rounds == 0:
            log.info("stopped before the first round of episodes finished: nothing to save")
        else:
            if saved_at != (iteration, rounds):  # the state the next round starts from
                runs.save_checkpoint(
                    run_dir, iteration, config=cfg, history=history, model=model, trainer=trainer,
                    reward=reward, rnd_trainer=rnd_trainer, rng=boundary, buffer=buffer,
                    logger=logger,
                    partial={"rounds": rounds, "stats": stats.state_dict()})
            log.info(stop_report(iteration, rounds, rounds_per_iteration,
                                 dropped=bar.bar.n - len(buffer) if single else None))
            log.info("resume with: python %s output_dir=%s", sys.argv[0], run_dir)
        raise SystemExit(stop.exit_status) from None
    bar.close()
    if collector is not None:
        collection.shutdown_collector(collector)
    log.info("finished %d iterations (%d env steps) in %s; env.iterations=N with this "
             "output_dir extends the run", iteration, len(buffer), run_dir)

    if cfg.video and not stop.requested:
        # One env: the batched env's first, or a fresh one where workers collected.
        video_env = env if env.batch_size == () else make_env(
            cfg.env.name, "free_play", device=device, seed=seed,
            max_episode_steps=episode_length, **cfg.env.env_kwargs())
        try:
            written = video.record_video(video_env, planner, cfg.video_steps,
                                         run_dir / "free_play", logger)
        except runs.StopRequested:  # the run itself is complete and saved
            log.info("stopped while recording the video: no video written")
            raise SystemExit(stop.exit_status) from None
        log.info("video: %s", written)
        if video_env is not env:
            video_env.close()
    if not env.is_closed:  # the collector may have closed it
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
    main()
