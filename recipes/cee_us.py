"""CEE-US free play (the intrinsic phase), top to bottom.

Each iteration: a TorchRL ``Collector`` runs the iCEM planner, which plans
inside the GNN ensemble for the actions its members disagree about most, in
the real MuJoCo env (``env.num_envs`` envs at once, one batched planning call
per step; ``collector=multisync|ray`` spreads the episodes over worker
processes or Ray actors, which receive the new weights after every training
phase); the transitions go to a memory-mapped replay buffer in the
run directory; the ensemble is retrained on all data; interaction metrics,
losses and timings are logged. Checkpoints are atomic and a stopped run
resumes where its last checkpoint left it. The config is
``configs.FreePlayConfig`` with the paper's values from the library
(``--cfg job`` prints it as composed; ``config.yaml`` holds it as run, the
planner after ``planner.profile``).

    python recipes/cee_us.py env=construction               # paper settings
    python recipes/cee_us.py env=playground budget=smoke    # minutes on a CPU
    python recipes/cee_us.py output_dir=runs/x resume=true  # continue a run
    python recipes/cee_us.py env.num_envs=5                 # 5 episodes per planning call
    python recipes/cee_us.py collector=multisync collector.workers=4   # 4 local workers
"""

from __future__ import annotations

# utils first: it picks the headless MuJoCo GL backend, which mujoco reads once
# when it is imported (torchrl imports it).
import utils

# isort: split

import time
from pathlib import Path

import configs
import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from tqdm import tqdm

from ceeus_torchrl.tasks import get_task
from ceeus_torchrl.tasks.base import FreePlayTask

# The schema and the env / model options, generated from the library's registries.
configs.register_free_play()


@hydra.main(version_base="1.3", config_path="config", config_name="cee_us")
def main(raw: DictConfig) -> None:
    # Hydra's job directory: output_dir, or output_dir/<job number> under --multirun.
    run_dir = Path(HydraConfig.get().runtime.output_dir).resolve()
    overrides = HydraConfig.get().overrides.task  # this command line's key=value list
    resume = utils.find_resume_state(run_dir)
    resume_state = None
    if resume is not None:
        if raw.resume is False:
            raise utils.ConfigError(
                f"config value resume=false is invalid: {run_dir} already holds a run; "
                "resume it (resume=auto or true) or choose another output_dir"
            )
        resume_state = utils.read_resume_state(resume)
        # The run's own saved config (its planner as resolved when it started).
        cfg = utils.resumed_config(raw, resume_state["config"], overrides)
    elif raw.resume is True:
        raise utils.ConfigError(f"resume=true but {run_dir} holds no checkpoint to resume from")
    else:
        # Checked (exits naming the key of a bad value), its planner resolved once for
        # planner.profile: config.yaml, the hparams and the resume state hold the planner
        # that runs (--cfg job prints the config as composed, before this resolution).
        cfg = utils.new_run_config(raw, overrides)
    if cfg.video:
        utils.require_rendering("video=true")
    if cfg.collector.name == "ray":
        utils.require_ray()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    device = utils.resolve_device(cfg.device)
    utils.seed_everything(cfg.seed)
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")

    # Environment, world model, intrinsic reward, model env and planner. With
    # collector=single this process collects: env.num_envs envs in one batched env,
    # planned for in one batched iCEM call per step. Scaled-out collectors build their
    # own envs and planners in their workers; here `env` is one env for the specs, the
    # metrics' constants and the video.
    single = cfg.collector.name == "single"
    task: FreePlayTask = get_task(cfg.env.name, "free_play")
    env = utils.make_collection_env(cfg.env.name, device=device, seed=cfg.seed,
                                    num_envs=cfg.env.num_envs if single else 1,
                                    max_episode_steps=cfg.env.episode_length,
                                    **cfg.env.env_kwargs())
    model = utils.make_world_model(cfg.model, env).to(device)
    trainer = utils.make_trainer(cfg.model.train, model, seed=cfg.seed)
    reward = utils.make_disagreement_reward(cfg.intrinsic_reward, model)
    planner = utils.make_planner(cfg.planner.icem(), env, model, reward,
                                 seed=cfg.seed, compile=cfg.planner.compile,
                                 matmul_dtype=cfg.planner.matmul_dtype)

    steps_per_iteration = cfg.env.episodes_per_iteration * cfg.env.episode_length
    total_steps = cfg.env.iterations * steps_per_iteration
    buffer = TensorDictReplayBuffer(
        # existsok: a resumed run refills the live storage from its checkpoint.
        storage=LazyMemmapStorage(
            total_steps, scratch_dir=run_dir / "buffer_storage", existsok=True
        )
    )
    # A fixed held-out set for the model's test loss, collected once per run.
    heldout = None
    if cfg.heldout_episodes > 0:
        heldout = task.heldout_episodes(cfg.heldout_episodes, cfg.heldout_seed,
                                        max_episode_steps=cfg.env.episode_length,
                                        **cfg.env.env_kwargs())

    start_iteration, history, logger_state, planner_state = 0, [], None, None
    if resume_state is not None:
        start_iteration, history, logger_state, planner_state = utils.load_resume_state(
            resume, resume_state, model=model, trainer=trainer,
            env=env if single else None, buffer=buffer,
        )
        utils.truncate_csv_logs(run_dir / "logs", start_iteration)
    # The env and planner streams: the saved ones (an exact resume), else new ones.
    seed = cfg.seed
    if start_iteration > 0 and planner_state is None:
        seed = utils.stream_seed(cfg.seed, start_iteration)
        env.set_seed(seed)
        planner.set_seed(seed)
    logger = utils.make_logger(cfg, run_dir, logger_state)
    if start_iteration == 0:
        logger.log_hparams(utils.hparams(cfg))

    # policy=random is the baseline for the interaction metrics: same loop, no planning.
    policy = utils.PlanningPolicy(planner, model, reward) if cfg.policy == "icem" else None
    specs = None if single else utils.worker_specs(
        cfg, env, model if policy is not None else None, seed=seed, device=device)
    collector = utils.make_collector(
        cfg, env=env if single else None, policy=policy, specs=specs, device=device,
        total_frames=(cfg.env.iterations - start_iteration) * steps_per_iteration,
    )
    if planner_state is not None:  # after the collector, which calls the policy once
        planner.load_planning_state(planner_state)
    progress = tqdm(
        total=cfg.env.iterations, initial=start_iteration, desc=f"CEE-US {cfg.env.name}"
    )
    iteration = start_iteration
    probe = utils.base_envs(env)[0]  # the metrics' env constants
    fingerprint = None if policy is None else utils.weights_fingerprint(model, reward)
    t_collect = time.perf_counter()
    for data in collector:
        collect_time = time.perf_counter() - t_collect
        planner_stats = utils.planning_metrics(data, cfg.collector.workers, fingerprint)
        planned_with = fingerprint
        buffer.extend(utils.flat_transitions(data).cpu())

        t_train = time.perf_counter()
        with utils.torch_threads(cfg.model.train.num_threads):  # the workers wait meanwhile
            losses = utils.train_metrics(trainer.fit(buffer, held_out=heldout))
        train_time = time.perf_counter() - t_train
        # Every worker plans the next iteration with the new weights and normalisers.
        utils.push_weights(collector, policy)
        fingerprint = None if policy is None else utils.weights_fingerprint(model, reward)

        interaction = task.interaction_metrics(probe, data, wall_check=cfg.wall_check)
        metrics = {
            **{f"interaction/{k}": v for k, v in interaction.items()},
            **losses,
            **planner_stats,
            "time/simulation": collect_time - planner_stats["time/planning"],
            "time/training": train_time,
            "buffer_size": len(buffer),
        }
        # The weights this iteration planned with (the resume state keeps the history).
        history.append({"iteration": iteration, **metrics, "weights_fingerprint": planned_with})
        for name, value in metrics.items():
            logger.log_scalar(name, value, step=iteration)
        iteration += 1
        last = iteration == cfg.env.iterations
        if last or iteration % cfg.checkpoint_every == 0:
            utils.save_checkpoint(
                run_dir, iteration, config=cfg, history=history, model=model, trainer=trainer,
                planner=planner if single else None, env=env if single else None,
                buffer=buffer, logger=logger,
            )
        if last or iteration % cfg.plot_every == 0:
            utils.plot_interaction(history, cfg.env.name, run_dir / "interaction_metrics.png")
        progress.update(1)
        progress.set_postfix(utils.short_postfix(metrics))
        t_collect = time.perf_counter()
    progress.close()
    utils.shutdown_collector(collector)

    if cfg.video:
        # One env: the batched env's first, or a fresh one where workers collected.
        video_env = env if env.batch_size == () else utils.make_env(
            cfg.env.name, "free_play", device=device, seed=seed,
            max_episode_steps=cfg.env.episode_length, **cfg.env.env_kwargs())
        utils.record_video(video_env, planner, cfg.video_steps, run_dir / "free_play.gif", logger)
        if video_env is not env:
            video_env.close()
    if not env.is_closed:  # the collector may have closed it
        env.close()


if __name__ == "__main__":
    main()
