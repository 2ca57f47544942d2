"""Zero-shot episodes: what to play, the player, and the per-episode results (the recipes
``zero_shot.py`` and ``evaluate.py`` run them).

One *episode* of a zero-shot evaluation is fixed by the checkpoint, the task,
the object count and the episode's seed: episode ``e`` of an evaluation with
seed ``s`` seeds the env and the planner with ``s + e``, so the same episodes
(start states and goals) are played by every checkpoint and every method, and
an episode gives the same score wherever it runs (in the recipe's process or
on any Ray worker). :class:`EpisodeWorker` plays episodes and keeps what it
built: each checkpoint is read once and each task's env and planner are built
once per worker. :func:`summarise` turns the per-episode scores into the
tables and curves of the paper's Tables S5/S6 and Fig. S10.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torchrl.envs.utils import step_mdp

from ceeus_torchrl.builders import make_planner
from ceeus_torchrl.envs.factory import make_env, object_kwargs, object_range
from ceeus_torchrl.metrics import episode_score, score_is_final
from ceeus_torchrl.planners import ICEMConfig
from ceeus_torchrl.runs.methods import method_name
from ceeus_torchrl.tasks import Task, get_task


@dataclass(frozen=True)
class TaskSpec:
    """A zero-shot task to play: its env, name, object count, reward and success forms,
    and how often a success must occur to count (``counting``: ``total``, the
    original's evaluation, or ``consecutive``; :func:`~ceeus_torchrl.metrics.episode_score`)."""

    env: str
    task: str
    num_objects: int
    reward_form: str
    success_form: str
    counting: str = "total"

    @property
    def definition(self) -> Task:
        """The registry's :class:`~ceeus_torchrl.tasks.Task` of this spec."""
        return get_task(self.env, self.task)

    def env_kwargs(self) -> dict[str, Any]:
        """The env constructor's object, reward and success arguments."""
        return {**object_kwargs(self.env, self.task, self.num_objects),
                "reward_form": self.reward_form, "success_form": self.success_form}


GROUND_TRUTH = "ground_truth"
"""The run entry (and zero_shot.py's ``model=``) that plans with the simulator as the model."""
GROUND_TRUTH_METHOD = "simulator as model"
"""Its method name in the tables."""
DO_NOTHING = "do_nothing"
"""The run entry whose agent does nothing (zero actions): what the start states score."""
DO_NOTHING_METHOD = "agent does nothing"
"""Its method name in the tables."""
MODEL_FREE_RUNS = {GROUND_TRUTH: GROUND_TRUTH_METHOD, DO_NOTHING: DO_NOTHING_METHOD}
"""The run entries without a checkpoint, and their method names."""


class _ZeroActions:
    """The do-nothing policy: writes a zero action."""

    def __init__(self, action_spec) -> None:
        self.spec = action_spec

    def __call__(self, td):
        return td.set("action", self.spec.zero())


@dataclass(frozen=True)
class Episode:
    """One zero-shot episode: a checkpoint's model on a task, with the episode's seed."""

    checkpoint: str  # the checkpoint file
    method: str  # the free-play method that trained it (CEE-US, MLP + iCEM, ...)
    run: str  # the free-play run (a directory, or the file)
    run_seed: int | None  # the free-play run's seed (None: unknown)
    iteration: int | None  # the free-play iteration of the checkpoint
    spec: TaskSpec
    episode: int
    seed: int  # env and planner seed of this episode
    steps: int  # episode length

    @property
    def key(self) -> str:
        """Identifies the episode among the results of one evaluation."""
        s = self.spec
        return f"{self.checkpoint}|{s.task}|{s.num_objects}|{self.episode}"


def mean_stderr(values: Sequence[float]) -> tuple[float, float]:
    """The mean and its standard error (sample std / sqrt(n); 0 for one value).

    Examples:
        >>> mean_stderr([0.0, 1.0])
        (0.5, 0.5)
    """
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, 0.0
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1) / n)


def settings_fingerprint(settings: Mapping[str, Any]) -> str:
    """A short hash of the settings that change an episode's score (resume checks it)."""
    return hashlib.blake2b(json.dumps(settings, sort_keys=True).encode(), digest_size=6).hexdigest()


# ------------------------------------------------------------------ playing
class EpisodeWorker:
    """Plays zero-shot episodes; keeps loaded checkpoints and built planners.

    A planner (and its env) is built once per model architecture and task spec
    and compiled once; a new checkpoint's weights are copied into its model.
    Run it in the recipe's process or as a Ray actor (``ray.remote(EpisodeWorker)``).

    Args:
        planner: per-task planner settings: ``{"profile": ..., field: value}``
            (any :class:`ICEMConfig` field; the task's values otherwise).
        compile: ``torch.compile`` the planner's imagined step.
        matmul_dtype: the planner's GEMM dtype.
        device: ``cpu``, ``cuda``, ...
        threads: torch threads of this worker (``None``: leave as is).
    """

    def __init__(self, planner: Mapping[str, Any], *, compile: bool, matmul_dtype: str,
                 device: str = "cpu", threads: int | None = 1) -> None:
        if threads is not None:
            torch.set_num_threads(threads)
        self.planner = dict(planner)
        self.compile, self.matmul_dtype = compile, matmul_dtype
        self.device = torch.device(device)
        self.threads = threads
        self._models: dict[str, torch.nn.Module] = {}
        self._players: dict[tuple, tuple] = {}

    def model(self, checkpoint: str, spec: TaskSpec) -> torch.nn.Module:
        """The checkpoint's world model, read once."""
        from ceeus_torchrl.models import load_world_model

        if checkpoint not in self._models:
            self._models[checkpoint] = load_world_model(
                checkpoint, map_location=self.device, env=spec.env, num_objects=spec.num_objects)
        return self._models[checkpoint]

    def _simulator_player(self, spec: TaskSpec, steps: int):
        """The env and a planner whose world model is the env's own simulator."""
        from ceeus_torchrl.envs import GroundTruthModelEnv
        from ceeus_torchrl.planners import ICEMPlanner
        from ceeus_torchrl.rewards import TaskReward


        key = (GROUND_TRUTH, spec, steps)
        if key not in self._players:
            env = make_env(spec.env, spec.task, device=torch.device("cpu"), seed=0,
                                 max_episode_steps=steps, observe_sim_state=True,
                                 **spec.env_kwargs())
            reward = TaskReward.from_env(env, member_mean=False)
            model_env = GroundTruthModelEnv(env, reward, threads=self.threads or 1)
            planner = ICEMPlanner(model_env, task_planner(spec, self.planner), seed=0,
                                  compile=False)
            self._players[key] = (None, env, planner, GROUND_TRUTH)
        return key

    def _idle_player(self, spec: TaskSpec, steps: int):
        """The env and the do-nothing policy."""

        key = (DO_NOTHING, spec, steps)
        if key not in self._players:
            env = make_env(spec.env, spec.task, device=torch.device("cpu"), seed=0,
                                 max_episode_steps=steps, **spec.env_kwargs())
            self._players[key] = (None, env, _ZeroActions(env.action_spec), DO_NOTHING)
        return key

    def _player(self, model: torch.nn.Module, spec: TaskSpec, steps: int):
        from ceeus_torchrl.models import build_world_model
        from ceeus_torchrl.rewards import TaskReward


        key = (json.dumps(model.config, sort_keys=True), spec, steps)
        if key not in self._players:
            net = build_world_model(model.config).to(self.device).eval()
            env = make_env(spec.env, spec.task, device=self.device, seed=0,
                                 max_episode_steps=steps, **spec.env_kwargs())
            # Per-member rewards: the planner reduces each member's trajectory over time
            # before averaging over members (docs/method.md).
            reward = TaskReward.from_env(env, member_mean=False).to(self.device)
            planner = make_planner(task_planner(spec, self.planner), env, net, reward,
                                         seed=0, compile=self.compile,
                                         matmul_dtype=self.matmul_dtype)
            self._players[key] = (net, env, planner, None)
        return key

    def play(self, episode: Episode, callback=None) -> dict[str, Any]:
        """Play one episode; its result row (``score`` and the episode's identity)."""
        if episode.checkpoint == GROUND_TRUTH:
            key = self._simulator_player(episode.spec, episode.steps)
        elif episode.checkpoint == DO_NOTHING:
            key = self._idle_player(episode.spec, episode.steps)
        else:
            key = self._player(self.model(episode.checkpoint, episode.spec), episode.spec,
                               episode.steps)
        net, env, planner, loaded = self._players[key]
        if loaded != episode.checkpoint:  # this planner's model gets the checkpoint's weights
            model = self.model(episode.checkpoint, episode.spec)
            net.load_state_dict(model.state_dict())
            self._players[key] = (net, env, planner, episode.checkpoint)
        env.set_seed(episode.seed)
        if isinstance(planner, torch.nn.Module):  # not the do-nothing policy
            planner.set_seed(episode.seed)
            planner.reset_plan()
        scoring, counting = episode.spec.definition.scoring, episode.spec.counting
        successes = []
        with torch.no_grad():
            td = env.reset()
            for _ in range(episode.steps):
                td = env.step(planner(td))
                successes.append(td["next", "success"].reshape(()).cpu())
                if callback is not None:
                    callback(env, td)
                # A max or sustained score of 1.0 is the episode's score whatever follows:
                # the rest of the episode is not played (the same score, sooner).
                if score_is_final(torch.stack(successes), scoring, counting=counting):
                    break
                td = step_mdp(td)
        score = episode_score(torch.stack(successes), scoring, counting=counting).item()
        return {**result_identity(episode), "score": score, "steps_played": len(successes)}

    def play_many(self, episodes: Sequence[Episode]) -> list[dict[str, Any]]:
        """Play several episodes in order (one Ray task for a chunk of them)."""
        return [self.play(e) for e in episodes]

    def close(self) -> None:
        for _, env, _, _ in self._players.values():
            if not env.is_closed:
                env.close()
        self._players.clear()


def task_planner(spec: TaskSpec, settings: Mapping[str, Any]) -> ICEMConfig:
    """The task's planner (the original configs / Table S4) with ``settings`` applied.

    ``settings["profile"]``, if given, picks the task's values (see
    ``Task.planner_config``); the other entries override single fields.
    Raises ``ValueError`` naming a bad field.
    """
    return spec.definition.planner_config(**settings)


def result_identity(episode: Episode) -> dict[str, Any]:
    """The fields of an episode's result row other than its score."""
    return {
        "key": episode.key, "checkpoint": episode.checkpoint, "method": episode.method,
        "run": episode.run, "run_seed": episode.run_seed, "iteration": episode.iteration,
        **asdict(episode.spec), "episode": episode.episode, "seed": episode.seed,
        "steps": episode.steps,
    }


# ------------------------------------------------------------------ what to play
def describe_run(spec: str) -> dict[str, Any]:
    """A free-play run's method, seed and checkpoints, read from its directory.

    ``spec`` may also be a checkpoint file or ``pretrained:NAME``: one
    checkpoint, the method named after it; or ``ground_truth`` (the simulator
    itself as the model) or ``do_nothing`` (zero actions): no checkpoint, no env
    of their own. ``fixed_objects`` is the one
    object count a model handles (the MLP baseline's), else ``None``.
    """
    from ceeus_torchrl.models import checkpoint, checkpoint_path, read_checkpoint

    if spec in MODEL_FREE_RUNS:  # in whichever env the other runs (or env=) name
        return {"run": spec, "seed": None, "method": MODEL_FREE_RUNS[spec],
                "checkpoints": {None: spec}, "env": None, "fixed_objects": None}
    path = Path(spec)
    if path.is_dir() and (path / "config.yaml").is_file():
        from omegaconf import OmegaConf

        saved = OmegaConf.load(path / "config.yaml")
        files = sorted((path / "checkpoints").glob("model_iter_*.pt"))
        if not files:
            raise ValueError(f"{path}: the run has no checkpoint yet (checkpoints/model_iter_*.pt)")
        run = {"run": str(path.resolve()), "seed": int(saved.seed),
               "method": method_name(saved.policy, saved.model.name, OmegaConf.select(
                   saved, "intrinsic_reward.name", default="disagreement")),
               "checkpoints": {int(f.stem.rsplit("_", 1)[1]): str(f.resolve()) for f in files}}
    else:
        file = checkpoint_path(spec)  # CheckpointError (a ValueError) naming the problem
        run = {"run": str(spec), "seed": None, "method": str(spec), "checkpoints": None,
               "file": str(file.resolve())}
    first = run.get("file") or next(iter(run["checkpoints"].values()))
    # CheckpointError (a ValueError) naming the file and its problem.
    payload = read_checkpoint(first, checkpoint.FORMAT, checkpoint.WHAT, keys=("config",))
    extra, config = payload.get("extra", {}), payload["config"]
    if run["checkpoints"] is None:
        run["checkpoints"] = {extra.get("iteration"): run.pop("file")}
    return {**run, "env": extra.get("env"), "fixed_objects": config.get("num_objects")}


def parse_task(env: str, text: str, forms: str, counting: str = "total") -> TaskSpec:
    """``push`` or ``push:6`` as a :class:`TaskSpec` (``forms``: ``published`` or ``paper``)."""
    name, _, count = text.partition(":")
    task = get_task(env, name)  # ValueError naming the task and the valid ones
    if count and not count.isdigit():
        raise ValueError(f"tasks entry {text!r}: the object count after ':' must be a number")
    n = int(count) if count else task.num_objects
    low, high = object_range(env)
    if not low <= n <= high:
        expected = f"in {low}..{high}" if low < high else f"{low} in {env}"
        raise ValueError(f"tasks entry {text!r}: the object count must be {expected}")
    published = forms == "published"
    return TaskSpec(env, name, n,
                    task.published_reward_form if published else "paper",
                    task.published_success_form if published else "paper", counting)


def episodes_for(runs: Iterable[Mapping[str, Any]], specs: Sequence[TaskSpec], *,
                 iterations: Sequence[int] | None, episodes: int, seed: int | None,
                 episode_length: int | None = None) -> list[Episode]:
    """Every episode of the evaluation, checkpoint by checkpoint (workers load each once)."""
    out = []
    for run in runs:
        if run["fixed_objects"] is not None:  # the MLP baseline: its free-play count only
            specs_run = [s for s in specs if s.num_objects == run["fixed_objects"]]
        else:
            specs_run = list(specs)
        chosen = run["checkpoints"]
        if iterations is not None and run["run"] not in MODEL_FREE_RUNS:  # they have none
            missing = sorted(set(iterations) - set(chosen))
            if missing:
                raise ValueError(f"{run['run']}: no checkpoint of iteration(s) {missing} "
                                 f"(it has {sorted(k for k in chosen if k is not None)})")
            chosen = {i: chosen[i] for i in iterations}
        for iteration, file in sorted(chosen.items(), key=lambda kv: kv[0] or 0):
            for spec in specs_run:
                task = spec.definition
                base = task.eval_seed if seed is None else seed
                steps = episode_length or task.episode_length(spec.num_objects)
                out += [Episode(file, run["method"], run["run"], run["seed"], iteration, spec,
                                e, base + e, steps) for e in range(episodes)]
    return out


# ------------------------------------------------------------------ results
def read_results(path: Path) -> list[dict[str, Any]]:
    """The result rows saved so far (a torn last line, from a kill mid-write, is dropped)."""
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def append_result(path: Path, row: Mapping[str, Any]) -> None:
    """Append one result row and flush it to disk (nothing finished is lost on a kill)."""
    torn = False
    if path.is_file() and path.stat().st_size > 0:
        with path.open("rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
    with path.open("a") as f:
        # A kill mid-write left a partial last row: the new row starts on a line of its own.
        f.write(("\n" if torn else "") + json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())
