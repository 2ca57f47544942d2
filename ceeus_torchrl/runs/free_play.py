"""A free-play run as one object: collect a round, train, log, checkpoint, resume.

:class:`FreePlay` owns everything a CEE-US free play (or one of its
baselines) builds and everything its exact resume needs: the collection env,
the world model and its trainer, the intrinsic reward (and an RND module's
trainer), the planner, the policy, the collector, the replay buffer, the
held-out set, the logger, the counters and the generators' states. The
free-play recipe (``recipes/cee_us.py``) composes it with the progress bar
and the stop signals::

    play = FreePlay(cfg, run_dir, device)
    play.resume(folder, state)              # a stopped or finished run goes on
    play.start(on_env_step=...)
    while not play.done:
        if play.round_pending:
            play.collect_round()
        else:
            play.log(play.train())
            play.checkpoint()               # every cfg.checkpoint_every iterations
"""

from __future__ import annotations

import contextlib
import copy
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from ceeus_torchrl import builders, collection
from ceeus_torchrl.explorers import make_scripted_explorer
from ceeus_torchrl.metrics import (
    heldout_episodes,
    heldout_state_error,
    interaction_metrics,
)
from ceeus_torchrl.runs.metrics import rnd_metrics, train_metrics
from ceeus_torchrl.runs.state import (
    Resumed,
    hparams,
    load_resume_state,
    make_logger,
    rng_snapshot,
    save_checkpoint,
    torch_threads,
    truncate_csv_logs,
)
from ceeus_torchrl.runs.stopping import StopRequested


@dataclass
class Training:
    """One training phase: the world model's result, the RND module's (or ``None``), seconds."""

    result: Any
    rnd_result: Any
    seconds: float

    @property
    def num_steps(self) -> int:
        return self.result.num_steps + (self.rnd_result.num_steps if self.rnd_result else 0)


class FreePlay:
    """A free-play run of ``config`` in ``run_dir`` on ``device``.

    Args:
        config: the run's resolved config, the free-play recipe's
            ``FreePlayConfig`` (its ``env``, ``model``, ``intrinsic_reward``,
            ``planner``, ``collector`` and ``ray`` sections, ``policy``,
            ``seed``, ``logger``, ``heldout_*``, ``wall_check``, ``checkpoint_every``).
        run_dir: the run directory (checkpoints, resume state, logs, buffer storage).
        device: where the model trains and the in-process planner plans.
        stop: the run's :class:`~ceeus_torchrl.runs.StopSignals` (``None``: no
            signals are caught): a stop during training rolls the training back.

    With ``collector.name="single"`` this process collects: ``env.num_envs``
    envs in one batched env, planned for in one batched iCEM call per step.
    Scaled-out collectors build their own envs and planners in their workers;
    here :attr:`env` is one env for the specs, the metrics' constants and the video.
    """

    def __init__(self, config: Any, run_dir: Path, device: torch.device, stop: Any = None) -> None:
        cfg = self.config = config
        self.run_dir, self.device, self.stop = Path(run_dir), device, stop
        # First: a run killed before its first checkpoint is known by this file.
        OmegaConf.save(OmegaConf.structured(cfg), self.run_dir / "config.yaml")
        self.single = cfg.collector.name == "single"
        self.steps_per_iteration = cfg.env.episodes_per_iteration * cfg.env.episode_length
        # A round: one episode of every env (of every worker); a stop keeps the finished rounds.
        self.round_steps = cfg.envs_per_iteration * cfg.env.episode_length
        self.rounds_per_iteration = cfg.env.episodes_per_iteration // cfg.envs_per_iteration
        self.env = collection.make_collection_env(
            cfg.env.name, device=device, seed=cfg.seed,
            num_envs=cfg.env.num_envs if self.single else 1,
            max_episode_steps=cfg.env.episode_length, **cfg.env.env_kwargs())
        self.model = builders.make_world_model(cfg.model, self.env).to(device)
        self.trainer = builders.make_trainer(cfg.model.train, self.model, seed=cfg.seed)
        # The ensemble's disagreement, or (intrinsic_reward=rnd) an RND module with its
        # own trainer, trained after the world model in every iteration.
        self.reward = builders.make_intrinsic_reward(cfg.intrinsic_reward, self.model, self.env)
        self.rnd_trainer = builders.make_rnd_trainer(cfg.intrinsic_reward, self.reward,
                                                     seed=cfg.seed)
        self.planner = builders.make_planner(
            cfg.planner, self.env, self.model, self.reward, seed=cfg.seed,
            compile=cfg.planner_options.compile, matmul_dtype=cfg.planner_options.matmul_dtype)
        # policy=random is the baseline for the interaction metrics, policy=scripted the
        # env's scripted explorer (interaction-rich data): the same loop, no planning.
        if cfg.policy == "icem":
            self.policy = collection.PlanningPolicy(self.planner, self.model, self.reward)
        elif cfg.policy == "scripted":
            self.policy = make_scripted_explorer(cfg.env.name, seed=cfg.seed)
        else:
            self.policy = None
        self.planning = isinstance(self.policy, collection.PlanningPolicy)
        # The live storage starts empty; a resumed run refills it from its checkpoint.
        shutil.rmtree(self.run_dir / "buffer_storage", ignore_errors=True)
        self.buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(
            cfg.env.iterations * self.steps_per_iteration,
            scratch_dir=self.run_dir / "buffer_storage"))
        # A fixed held-out set for the model's test loss, collected once per run.
        self.heldout = None
        if cfg.heldout_episodes > 0:
            self.heldout = heldout_episodes(
                cfg.env.name, cfg.heldout_episodes, cfg.heldout_seed,
                max_episode_steps=cfg.env.episode_length, **cfg.env.env_kwargs())
        self.at = Resumed(iteration=0, rounds=0, stats={}, history=[], logger_state=None,
                          planner_state=None)
        self.resumed = False
        self.collector = None
        self.logger = None

    # ------------------------------------------------------------------ state
    @property
    def iteration(self) -> int:
        """Iterations finished (collected, trained and logged)."""
        return self.at.iteration

    @property
    def rounds(self) -> int:
        """Rounds of episodes of the current iteration collected so far."""
        return self.at.rounds

    @property
    def history(self) -> list[dict]:
        """The logged metrics of every finished iteration."""
        return self.at.history

    @property
    def done(self) -> bool:
        return self.at.iteration >= self.config.env.iterations

    @property
    def round_pending(self) -> bool:
        """Whether the current iteration still has rounds of episodes to collect."""
        return self.at.rounds < self.rounds_per_iteration

    def steps_per_fit(self, transitions: int) -> int:
        """Gradient steps of one training phase on ``transitions``: the world model's and the RND's."""
        rnd = 0 if self.rnd_trainer is None else self.rnd_trainer.steps_per_fit(transitions)
        return self.trainer.steps_per_fit(transitions) + rnd

    def resume(self, folder: Path, state: dict) -> None:
        """Go on from a saved resume ``state`` (read from ``folder``).

        Restores everything but the planner's generators, which :meth:`start`
        restores once the collector is built (building it calls the policy once).
        """
        self.at = load_resume_state(folder, state, model=self.model, trainer=self.trainer,
                                    reward=self.reward, rnd_trainer=self.rnd_trainer,
                                    env=self.env if self.single else None, buffer=self.buffer)
        self.resumed = True
        truncate_csv_logs(self.run_dir / "logs", self.at.iteration)

    def start(self, on_env_step: Callable[[int], None] | None = None) -> None:
        """Open the logger and the collector for the rounds left.

        ``on_env_step(envs)`` runs after every step of the in-process collection
        (a progress bar, a stop check). A new run logs its hparams.
        """
        cfg = self.config
        # The env and planner streams: the saved ones (an exact resume), else new ones.
        self.seed = cfg.seed
        if (self.iteration or self.rounds) and self.at.planner_state is None:
            self.seed = collection.stream_seed(cfg.seed, self.iteration, self.rounds)
            self.env.set_seed(self.seed)
            self.planner.set_seed(self.seed)
        self.logger = make_logger(cfg.logger, self.run_dir, self.at.logger_state, wandb=cfg.wandb)
        if self.iteration == 0 and self.rounds == 0:
            self.logger.log_hparams(hparams(cfg))
        remaining = ((cfg.env.iterations - self.iteration) * self.rounds_per_iteration
                     - self.rounds)
        if remaining > 0:
            if self.single and on_env_step is not None:
                self.env.append_transform(collection.StepHook(on_env_step))
            specs = None if self.single else collection.worker_specs(
                self.env, self.policy, env=cfg.env, workers=cfg.collector.workers,
                threads=cfg.collector.worker_threads, seed=self.seed, device=self.device,
                model=cfg.model, planner=cfg.planner, planner_options=cfg.planner_options,
                intrinsic_reward=cfg.intrinsic_reward)
            self.collector = collection.make_collector(
                cfg.collector, env=self.env if self.single else None, policy=self.policy,
                specs=specs, device=self.device, frames_per_batch=self.round_steps,
                total_frames=remaining * self.round_steps, num_threads=cfg.num_threads,
                ray=cfg.ray)
            self._rounds = iter(self.collector)
        if self.at.planner_state is not None:  # after the collector, which calls the policy once
            self.planner.load_planning_state(self.at.planner_state)
        # What a stop saves: the generators as the next round starts (those of this
        # process's envs and planner; a scaled-out run's live in its workers).
        self._local = (self.env, self.planner) if self.single else (None, None)
        self.boundary = rng_snapshot(*self._local)
        self.stats = collection.CollectionStats(self.at.stats)
        self.saved_at = (self.iteration, self.rounds) if self.resumed else None
        self.probe = collection.base_envs(self.env)[0]  # the metrics' env constants
        self.fingerprint = self._fingerprint()

    def _fingerprint(self) -> int | None:
        return collection.weights_fingerprint(self.model, self.reward) if self.planning else None

    # ------------------------------------------------------------ the loop
    def collect_round(self) -> TensorDictBase:
        """Collect one round of episodes into the buffer; the round's data.

        In-process, a stop ends it after the current env step (``StepHook``);
        the workers' rounds are dropped at once.
        """
        start = time.perf_counter()
        with self._immediate(not self.single):
            data = next(self._rounds)
        seconds = time.perf_counter() - start
        self.stats.add(data, seconds, self.config.collector.workers, self.fingerprint)
        self.buffer.extend(collection.flat_transitions(data).cpu())
        self.at.rounds += 1
        self.boundary = rng_snapshot(*self._local)
        self.last_round_seconds = seconds
        return data

    def train(self) -> Training:
        """Train the world model (and an RND module) on all data so far; push the weights.

        A stop during training rolls it back: the resumed run trains this iteration again.
        """
        learners = [(self.model, self.trainer)]
        if self.rnd_trainer is not None:
            learners.append((self.reward, self.rnd_trainer))
        before = [({k: v.clone() for k, v in module.state_dict().items()},
                   copy.deepcopy(fitter.state_dict())) for module, fitter in learners]
        start = time.perf_counter()
        try:
            with self._immediate(True), torch_threads(self.config.model.train.num_threads):
                result = self.trainer.fit(self.buffer, held_out=self.heldout)  # workers wait
                rnd_result = self.rnd_trainer.fit(self.buffer) if self.rnd_trainer else None
        except StopRequested:
            for (module, fitter), (weights, fitter_state) in zip(learners, before, strict=True):
                module.load_state_dict(weights)
                fitter.load_state_dict(fitter_state)
            raise
        training = Training(result, rnd_result, time.perf_counter() - start)
        # Every worker plans the next iteration with the new weights and normalisers.
        collection.push_weights(self.collector, self.policy)
        self._planned_with, self.fingerprint = self.fingerprint, self._fingerprint()
        return training

    def log(self, training: Training) -> dict[str, float]:
        """Log the iteration's metrics and finish it; the metrics."""
        cfg, it, n = self.config, self.iteration, self.steps_per_iteration
        collected = self.buffer[it * n:(it + 1) * n]
        interaction = interaction_metrics(cfg.env.name, self.probe, collected,
                                          wall_check=cfg.wall_check)
        # Beside the normalised held-out loss: the error in the state's own units, which
        # compares across runs (each run's normalisers are its own).
        heldout = {} if self.heldout is None else heldout_state_error(self.model, self.heldout)
        metrics = {
            **{f"interaction/{k}": v for k, v in interaction.items()},
            **train_metrics(training.result),
            **heldout,
            **rnd_metrics(training.rnd_result),
            **self.stats.metrics(),
            "time/training": training.seconds,
            "buffer_size": len(self.buffer),
        }
        # The weights this iteration planned with (the resume state keeps the history).
        self.history.append({"iteration": it, **metrics,
                             "weights_fingerprint": self._planned_with})
        for name, value in metrics.items():
            self.logger.log_scalar(name, value, step=it)
        self.at.iteration, self.at.rounds = it + 1, 0
        self.stats = collection.CollectionStats()
        self.boundary = rng_snapshot(*self._local)
        return metrics

    def checkpoint_due(self) -> bool:
        """Whether the iteration just finished is checkpointed (every ``checkpoint_every``, and the last)."""
        return self.done or self.iteration % self.config.checkpoint_every == 0

    def checkpoint(self, *, stopped: bool = False) -> bool:
        """Save the run as it is now; whether it saved.

        At an iteration's end: the model checkpoint and the resume state. ``stopped``
        (a stop anywhere): only the resume state, with the rounds of episodes of the
        current iteration collected so far (none is a round count too), unless this
        state is saved already.
        """
        if stopped and self.saved_at == (self.iteration, self.rounds):
            return False
        partial = {"rounds": self.rounds, "stats": self.stats.state_dict()} if stopped else None
        save_checkpoint(self.run_dir, self.iteration, config=self.config, history=self.history,
                        model=self.model, trainer=self.trainer, reward=self.reward,
                        rnd_trainer=self.rnd_trainer, rng=self.boundary, buffer=self.buffer,
                        logger=self.logger, partial=partial)
        self.saved_at = (self.iteration, self.rounds)
        return True

    def close(self) -> None:
        """Stop the collector and its workers."""
        if self.collector is not None:
            collection.shutdown_collector(self.collector)
            self.collector = None

    def _immediate(self, immediate: bool):
        if immediate and self.stop is not None:
            return self.stop.immediate()
        return contextlib.nullcontext()
