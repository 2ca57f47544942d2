"""Factories and helpers shared by the two recipes (``cee_us.py`` and ``zero_shot.py``).

Everything here composes library pieces; nothing of the library imports it.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import dataclasses
import functools
import hashlib
import math
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

# Headless MuJoCo rendering (videos only): EGL where the library exists. mujoco
# imports the named backend at import time, so never name a missing one.
os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "disable")
import configs  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from tensordict.nn import TensorDictModuleBase  # noqa: E402
from torchrl.envs import Transform  # noqa: E402

from ceeus_torchrl.tasks import get_task  # noqa: E402

if TYPE_CHECKING:
    from torchrl.collectors import BaseCollector
    from torchrl.envs import EnvBase, TransformedEnv

    from ceeus_torchrl.models import EnsembleTrainer, EnsembleWorldModel
    from ceeus_torchrl.planners import ICEMConfig, ICEMPlanner
    from ceeus_torchrl.rewards import EnsembleDisagreementReward, RNDReward, RNDTrainer


class ConfigError(SystemExit):
    """A run that cannot start (a resume conflict, no CUDA, no rendering, a bad checkpoint).

    A ``SystemExit``: the recipe stops with this one line and exit status 1,
    without a traceback.
    """


def remove_if_empty(folder: Path) -> None:
    """Remove ``folder`` when it holds nothing (Hydra creates the run directory before the recipe starts)."""
    with contextlib.suppress(OSError):
        folder.rmdir()


@contextlib.contextmanager
def one_line_errors(run_dir: Path) -> Iterator[None]:
    """Report any error of the block as one line; remove ``run_dir`` if it is still empty.

    The recipes' own errors (:class:`ConfigError`, ``SystemExit``) already
    are one line. Any other exception becomes ``error: Type: message`` with
    exit status 1; ``HYDRA_FULL_ERROR=1`` shows the full traceback instead.
    """
    try:
        yield
    except BaseException as err:
        remove_if_empty(run_dir)
        if isinstance(err, SystemExit) or os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        if isinstance(err, KeyboardInterrupt):
            raise ConfigError("interrupted") from None
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ConfigError(f"error: {type(err).__name__}: {first} "
                          "(HYDRA_FULL_ERROR=1 shows the traceback)") from None


@contextlib.contextmanager
def log_file(path: Path) -> Iterator[None]:
    """Also write the recipe's log lines (logger ``cee_us``, INFO) to ``path``, as they happen."""
    import logging

    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("[%(asctime)s] %(message)s", "%Y-%m-%d %H:%M:%S"))
    logger = logging.getLogger("cee_us")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        handler.close()


def latest_run(parent: Path, env: str, model: str,
               intrinsic_reward: str = "disagreement") -> Path | None:
    """The run in ``parent`` of ``env``, ``model`` and ``intrinsic_reward`` whose
    checkpoint is newest (``resume=latest``)."""
    found = []
    for run_dir in parent.iterdir() if parent.is_dir() else ():
        folder = find_resume_state(run_dir) if run_dir.is_dir() else None
        if folder is None or not (run_dir / "config.yaml").is_file():
            continue
        saved = OmegaConf.load(run_dir / "config.yaml")
        names = (OmegaConf.select(saved, "env.name"), OmegaConf.select(saved, "model.name"),
                 OmegaConf.select(saved, "intrinsic_reward.name", default="disagreement"))
        if names == (env, model, intrinsic_reward):
            found.append(((folder / "state.pt").stat().st_mtime, run_dir))
    return max(found)[1] if found else None


def hparams(cfg: configs.RecipeConfig) -> dict[str, object]:
    """The config as flat scalar hparams (TensorBoard accepts no nesting, lists or None)."""
    return {k: v if isinstance(v, (int, float, str, bool)) else str(v)
            for k, v in flat_config(cfg).items()}


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when available, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config value device={name!r} is invalid: CUDA is not available")
    return device


def require_rendering(what: str) -> None:
    """Fail at start-up, not at the end of a run, when no GL backend is available."""
    if os.environ.get("MUJOCO_GL") == "disable":
        raise ConfigError(
            f"{what} needs MuJoCo rendering, but no GL backend is available: install "
            "Mesa's EGL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri) or set MUJOCO_GL=osmesa"
        )


def make_logger(cfg: configs.FreePlayConfig, run_dir: Path, state_dict: dict | None = None):
    """The TorchRL logger of ``cfg.logger``, writing under ``run_dir/logs``."""
    from torchrl.record.loggers import get_logger

    if cfg.logger == "wandb":  # the W&B run is named after the run directory
        return get_logger("wandb", logger_name=str(run_dir), experiment_name=run_dir.name,
                          state_dict=state_dict, wandb_kwargs={"project": cfg.wandb.project,
                                                               "mode": cfg.wandb.mode})
    return get_logger(cfg.logger, logger_name=str(run_dir), experiment_name="logs",
                      state_dict=state_dict)


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


# ------------------------------------------------------------------ factories
def make_env(env: str, task: str, *, device: torch.device, seed: int, max_episode_steps: int,
             **env_kwargs) -> TransformedEnv:
    """The real env ``env`` for ``task``, with ``InitTracker`` for the planner.

    ``env_kwargs``: the env's own arguments (``objects=`` or ``num_blocks=``,
    ``reward_form=``, ...; ROBODESK has no object argument).
    """
    from torchrl.envs import InitTracker, TransformedEnv

    from ceeus_torchrl.envs import ENV_CLASSES

    base = ENV_CLASSES[env](task=task, seed=seed, max_episode_steps=max_episode_steps, device=device,
                     **env_kwargs)
    return TransformedEnv(base, InitTracker())


def env_dims(env) -> dict[str, int]:
    """Agent, object, static and action sizes read off an env's specs."""
    obs = env.observation_spec
    objects = obs["objects"]
    return {
        "agent_dim": obs["agent", "observation"].shape[-1],
        "object_dim": objects["observation"].shape[-1],
        "static_dim": objects["static"].shape[-1] if "static" in objects.keys() else 0,
        "action_dim": env.action_spec.shape[-1],
    }


def make_world_model(section: configs.ModelSection, env: EnvBase) -> EnsembleWorldModel:
    """The GNN ensemble, or the MLP baseline for the env's object count, of the model section."""
    from ceeus_torchrl.models import GNNEnsemble, MLPEnsemble

    kwargs = {k: v for k, v in dataclasses.asdict(section).items() if k not in ("name", "train")}
    if section.name == "gnn":
        return GNNEnsemble(**env_dims(env), **kwargs)
    num_objects = env.observation_spec["objects", "observation"].shape[-2]
    return MLPEnsemble(**env_dims(env), num_objects=num_objects, **kwargs)


def make_planner(config: ICEMConfig, env: EnvBase, model: EnsembleWorldModel, reward: torch.nn.Module,
                 *, seed: int, compile: bool, matmul_dtype: str) -> ICEMPlanner:
    """iCEM with ``config`` over the model env of ``env``'s specs and ``WorldModelWrapper(model, reward)``."""
    from torchrl.modules import WorldModelWrapper

    from ceeus_torchrl.envs import ObjectCentricModelEnv
    from ceeus_torchrl.planners import ICEMPlanner

    model_env = ObjectCentricModelEnv.from_env(env, WorldModelWrapper(model, reward))
    return ICEMPlanner(model_env, config, seed=seed, compile=compile, matmul_dtype=matmul_dtype)


def make_intrinsic_reward(section: configs.IntrinsicRewardSection, model: EnsembleWorldModel,
                          env: EnvBase | None) -> EnsembleDisagreementReward | RNDReward:
    """The planner's intrinsic reward of ``section``: the ensemble's disagreement (its
    normalised units read the model's target normaliser scales), or a new RND module
    for the state of ``env`` (only read for RND), on the model's device."""
    from ceeus_torchrl.rewards import EnsembleDisagreementReward, RNDReward

    if section.name == "rnd":
        dims = env_dims(env)
        num_objects = env.observation_spec["objects", "observation"].shape[-2]
        device = next(model.parameters()).device
        return RNDReward(dims["agent_dim"], dims["object_dim"], num_objects,
                         **section.reward_kwargs()).to(device)
    # The model's output (delta) normalisers themselves, not their scale tensors: the
    # reward reads their current scales, also after a weight sync replaced the buffers
    # (TorchRL's first sync of a worker does).
    scales = ({"agent_scale": model.module.agent_delta_norm,
               "object_scale": model.module.object_delta_norm}
              if section.space == "normalized" else {})
    return EnsembleDisagreementReward(section.disagreement, section.space, **scales)


def make_rnd_trainer(section: configs.IntrinsicRewardSection, reward: torch.nn.Module, *,
                     seed: int) -> RNDTrainer | None:
    """The RND module's trainer for ``intrinsic_reward=rnd`` (``None`` otherwise)."""
    from ceeus_torchrl.rewards import RNDTrainer

    if section.name != "rnd":
        return None
    return RNDTrainer(reward, **section.trainer_kwargs(), seed=seed)


def make_trainer(train: configs.TrainSection, model: EnsembleWorldModel, *,
                 seed: int) -> EnsembleTrainer:
    """The ensemble trainer with the model section's training settings."""
    from ceeus_torchrl.models import EnsembleTrainer

    kwargs = dataclasses.asdict(train)
    del kwargs["num_threads"]  # the recipe's, see torch_threads
    return EnsembleTrainer(model, **kwargs, seed=seed)


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch threads (``None``: as they are), then restore."""
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# ----------------------------------------------------------------- collection
RECIPES_DIR = Path(__file__).resolve().parent
DISTRIBUTED_INSTALL = 'pip install -e ".[distributed]"'


def make_collection_env(env: str, *, device: torch.device | str, seed: int, num_envs: int,
                        max_episode_steps: int, **env_kwargs) -> TransformedEnv:
    """``num_envs`` free-play envs of ``env`` that step together, with ``InitTracker``.

    One env is :func:`make_env`'s (batch ``[]``); more are a TorchRL
    ``SerialEnv`` (batch ``[num_envs]``) seeded the TorchRL way,
    ``SerialEnv.set_seed(seed)``: env 0 gets ``seed``, each next env the seed
    its predecessor's ``set_seed`` returns (:func:`env_seeds`), so the envs
    are distinct, independent and deterministic, and env 0 is the one-env run's.
    """
    from torchrl.envs import InitTracker, SerialEnv, TransformedEnv

    if num_envs == 1:
        return make_env(env, "free_play", device=device, seed=seed,
                        max_episode_steps=max_episode_steps, **env_kwargs)
    factory = functools.partial(_free_play_env, env, torch.device(device), max_episode_steps,
                                env_kwargs)
    batched = SerialEnv(num_envs, factory)
    batched.set_seed(seed)
    return TransformedEnv(batched, InitTracker())


def _free_play_env(env: str, device: torch.device, max_episode_steps: int,
                   env_kwargs: Mapping) -> EnvBase:
    # Unseeded: SerialEnv.set_seed seeds it (a picklable factory, not a lambda).
    return make_env(env, "free_play", device=device, seed=None,
                    max_episode_steps=max_episode_steps, **env_kwargs).base_env


def base_envs(env: EnvBase) -> list:
    """The MuJoCo envs inside a collection env (one, or a ``SerialEnv``'s, in order)."""
    from torchrl.envs import SerialEnv, TransformedEnv

    base = env.base_env if isinstance(env, TransformedEnv) else env
    if isinstance(base, SerialEnv):
        if base.is_closed:
            base.start()
        return list(base._envs)
    return [base]


def env_seeds(env: EnvBase, seed: int, count: int) -> list[int]:
    """The seeds of ``count`` envs seeded together from ``seed``, as ``SerialEnv.set_seed`` gives them.

    ``seed``, then for each next env what ``EnvBase.set_seed`` of its
    predecessor's seed returns (TorchRL's chain). Computed with ``env``
    (a free-play env), whose generator is left as it was.
    """
    base = base_envs(env)[0]
    state = base.rng_state()
    seeds = [int(seed)]
    for _ in range(count - 1):
        seeds.append(int(base.set_seed(seeds[-1])))
    base.set_rng_state(state)
    return seeds


def stream_seed(seed: int, start_iteration: int, rounds: int = 0) -> int:
    """The seed of the env and planner streams of a run segment that starts at ``start_iteration``.

    ``seed`` for a new run. A resumed run whose streams were not saved (a
    scaled-out collector's live in its workers) starts new streams from
    ``(seed, start_iteration)``, or ``(seed, start_iteration, rounds)`` when
    it resumes after ``rounds`` rounds of episodes of that iteration, rather
    than replaying episodes already collected.

    Examples:
        >>> stream_seed(3, 0), stream_seed(3, 5) == stream_seed(3, 5) != stream_seed(3, 6)
        (3, True)
        >>> stream_seed(3, 5) != stream_seed(3, 5, rounds=1)
        True
    """
    if start_iteration == 0 and rounds == 0:
        return int(seed)
    entropy = [int(seed), int(start_iteration), *([int(rounds)] if rounds else [])]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


@dataclasses.dataclass
class WorkerSpec:
    """What one collection worker builds its envs and planner from (picklable).

    The worker steps ``num_envs`` envs (:func:`make_collection_env` seeded
    ``env_seed``) and plans for them in one batched call; env ``i`` of its
    batch draws from the planner generator seeded ``planner_seed + i``.
    """

    env: str
    env_kwargs: dict
    episode_length: int
    num_envs: int
    env_seed: int
    planner_seed: int
    threads: int
    device: str
    model: Any = None  # configs.ModelSection; None: policy=random
    planner: Any = None  # configs.PlannerSection
    intrinsic_reward: Any = None  # configs.IntrinsicRewardSection
    weights: dict | None = None  # the policy's weights (model and reward) when the collector starts


def worker_env(spec: WorkerSpec) -> EnvBase:
    """A worker's collection env (TorchRL calls it in the worker, which it sets to ``spec.threads``)."""
    import multiprocessing
    import signal

    if multiprocessing.parent_process() is not None:
        # A local worker process: Ctrl-C reaches the whole process group, but only the
        # recipe decides how to stop (it saves, then shuts the workers down).
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(spec.threads)
    return make_collection_env(spec.env, device=spec.device, seed=spec.env_seed,
                               num_envs=spec.num_envs, max_episode_steps=spec.episode_length,
                               **spec.env_kwargs)


def worker_policy(spec: WorkerSpec) -> PlanningPolicy:
    """A worker's planner over its own copy of the world model, with ``spec.weights``."""
    torch.set_num_threads(spec.threads)
    probe = make_env(spec.env, "free_play", device=spec.device, seed=0,
                     max_episode_steps=spec.episode_length, **spec.env_kwargs)
    model = make_world_model(spec.model, probe).to(spec.device)
    reward = make_intrinsic_reward(spec.intrinsic_reward, model, probe)
    planner = make_planner(spec.planner.icem(), probe, model, reward, seed=spec.planner_seed,
                           compile=spec.planner.compile, matmul_dtype=spec.planner.matmul_dtype)
    probe.close()
    policy = PlanningPolicy(planner, model, reward)
    policy.load_state_dict(spec.weights)
    return policy


def worker_specs(cfg: configs.FreePlayConfig, probe: EnvBase, policy: PlanningPolicy | None,
                 *, seed: int, device: torch.device) -> list[WorkerSpec]:
    """One :class:`WorkerSpec` per worker: distinct, deterministic env and planner seeds.

    The run's ``W * K`` envs are numbered ``j = w * K + i`` (worker ``w``,
    env ``i`` of its batch): env ``j`` is seeded with the ``j``-th seed of
    TorchRL's chain from ``seed`` (:func:`env_seeds`) and plans with the
    generator seeded ``seed + j``, as one ``SerialEnv`` of all ``W * K``
    envs and one planner over them would.
    """
    k, workers = cfg.env.num_envs, cfg.collector.workers
    seeds = env_seeds(probe, seed, workers * k)
    weights = None if policy is None else {n: t.detach().cpu().clone()
                                           for n, t in policy.state_dict().items()}
    icem = cfg.policy == "icem"
    return [WorkerSpec(
        env=cfg.env.name, env_kwargs=cfg.env.env_kwargs(), episode_length=cfg.env.episode_length,
        num_envs=k, env_seed=seeds[w * k], planner_seed=seed + w * k,
        threads=cfg.collector.worker_threads, device=str(device),
        model=cfg.model if icem else None, planner=cfg.planner if icem else None,
        intrinsic_reward=cfg.intrinsic_reward if icem else None,
        weights=weights if icem else None,
    ) for w in range(workers)]


def require_ray(what: str = "collector=ray") -> None:
    """Fail at start-up, in one line, when Ray is not installed."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError(f"{what} needs Ray, an optional extra: {DISTRIBUTED_INSTALL}") from None


def ray_init_config(section: configs.RaySection, cpus: int, threads: int) -> dict[str, Any]:
    """``ray.init`` arguments: a local cluster on 127.0.0.1, or the one at ``section.address``.

    The local cluster has ``cpus`` CPUs, no dashboard and no usage stats
    (``RAY_USAGE_STATS_ENABLED=0``). Either way the workers get this
    checkout's ``recipes/`` on their ``PYTHONPATH`` (every machine of a
    cluster needs the project at the same path, in the same environment) and
    ``threads`` OpenMP threads.
    """
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    path = [str(RECIPES_DIR), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    runtime_env = {"env_vars": {
        "PYTHONPATH": os.pathsep.join(path), "RAY_USAGE_STATS_ENABLED": "0",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "disable"), "OMP_NUM_THREADS": str(threads),
    }}
    # Workers' output stays in Ray's session logs (/tmp/ray/session_latest/logs);
    # their errors still reach the recipe as exceptions.
    common = {"runtime_env": runtime_env, "ignore_reinit_error": True, "log_to_driver": False}
    if section.address is not None:
        return {"address": section.address, **common}
    return {"address": "local", "num_cpus": cpus, "include_dashboard": False,
            "_node_ip_address": "127.0.0.1", "object_store_memory": 256 * 1024**2, **common}


def make_collector(cfg: configs.FreePlayConfig, *, env: EnvBase | None,
                   policy: PlanningPolicy | None, specs: list[WorkerSpec] | None,
                   total_frames: int, device: torch.device,
                   frames_per_batch: int | None = None) -> BaseCollector:
    """The collector of ``cfg.collector``, ``frames_per_batch`` frames per batch (default: an iteration's).

    The recipe collects one round of episodes per batch (an episode of every
    env, ``cfg.envs_per_iteration * cfg.env.episode_length`` frames), so that a
    stopped run keeps the rounds it finished.

    ``single``: TorchRL's ``Collector`` over ``env`` with ``policy`` in this
    process. ``multisync``: ``MultiSyncCollector`` with one process per
    :class:`WorkerSpec`; ``ray``: ``RayCollector`` with one Ray actor per
    spec. Scaled-out workers build their own env and planner
    (:func:`worker_env`, :func:`worker_policy`) with the spec's threads; the
    trainer's weights reach them with :func:`push_weights`. ``policy=None``
    collects with TorchRL's ``RandomPolicy``.
    """
    from torchrl.collectors import Collector, MultiSyncCollector, RandomPolicy

    frames = frames_per_batch or cfg.env.episodes_per_iteration * cfg.env.episode_length
    name = cfg.collector.name
    if name == "single":
        return Collector(env, policy if policy is not None else RandomPolicy(env.full_action_spec),
                         frames_per_batch=frames, total_frames=total_frames, device=device)
    envs = [functools.partial(worker_env, spec) for spec in specs]
    factories = (None if policy is None
                 else [functools.partial(worker_policy, spec) for spec in specs])
    if name == "multisync":
        from torchrl.weight_update import MultiProcessWeightSyncScheme

        return MultiSyncCollector(
            envs, policy=policy, policy_factory=factories, frames_per_batch=frames,
            total_frames=total_frames, cat_results="stack",
            num_threads=cfg.num_threads, num_sub_threads=cfg.collector.worker_threads,
            # Copies through queues, applied in each worker on acknowledgement.
            weight_sync_schemes=None if policy is None else {
                "policy": MultiProcessWeightSyncScheme()},
        )
    require_ray()
    from torchrl.collectors.distributed import RayCollector

    threads = cfg.collector.worker_threads
    with warnings.catch_warnings():
        # "The policy is not an nn.Module ... a no-op": there is no central policy, the
        # workers build theirs; push_weights sends the weights explicitly.
        warnings.filterwarnings("ignore", "The policy is not an nn.Module")
        return RayCollector(
            envs, policy_factory=factories, frames_per_batch=frames, total_frames=total_frames,
            collector_class=Collector, sync=True,
            ray_init_config=ray_init_config(cfg.ray, len(specs) * threads, threads),
            remote_configs={"num_cpus": threads},
        )


def push_weights(collector: BaseCollector, policy: PlanningPolicy | None) -> None:
    """Send the world model's and the reward's current parameters AND buffers (normalisers,
    an RND module's running statistics) to every worker.

    TorchRL's ``update_policy_weights_`` with the weights of ``policy`` (its
    world model and intrinsic reward are its submodules); the workers copy
    them into their own modules in place, acknowledged before the next collection starts. A no-op
    for the in-process collector (its policy is the trainer's model) and for
    ``policy=random``.
    """
    from torchrl.collectors import Collector

    if policy is None or isinstance(collector, Collector):
        return
    collector.update_policy_weights_(TensorDict.from_module(policy).data)


def shutdown_collector(collector: BaseCollector) -> None:
    """Stop the collector and its workers; a Ray driver also disconnects (a local cluster stops)."""
    if type(collector).__name__ == "RayCollector":
        collector.shutdown(shutdown_ray=True)
    else:
        collector.shutdown()


def flat_transitions(data: TensorDictBase) -> TensorDictBase:
    """A batch of collected transitions as the replay buffer stores them: ``[N]``, episode-contiguous.

    Collectors return ``[T]`` (one env), ``[K, T]`` (a batched env) or
    ``[W, K, T]`` (workers stacked); flattening in that order keeps each
    env's stream, and so each full-length episode, contiguous. The
    collector's bookkeeping and the planner's records are dropped.
    """
    data = data.exclude("collector", PLANNING_KEY)
    data.names = None  # collectors name the time dim; the buffer does not
    return data.reshape(-1)


def train_metrics(result) -> dict[str, float]:
    """Per-member and mean losses of one training call, for the logger."""
    out = {"train/loss": result.train_loss.mean().item(), "train/steps": result.num_steps}
    out.update({f"train/loss_member_{i}": v for i, v in enumerate(result.train_loss.tolist())})
    if result.held_out_loss is not None:
        out["heldout/loss"] = result.held_out_loss.mean().item()
        out.update({f"heldout/loss_member_{i}": v
                    for i, v in enumerate(result.held_out_loss.tolist())})
    return out


def rnd_metrics(result) -> dict[str, float]:
    """The RND module's training of one iteration (none without ``intrinsic_reward=rnd``)."""
    if result is None:
        return {}
    return {"rnd/loss": result.loss[-1].item(), "rnd/steps": result.num_steps}


PLANNING_KEY = "planning"
"""Root key of what :class:`PlanningPolicy` records per step (never stored in the replay buffer)."""


def reward_scales(reward: torch.nn.Module | None) -> list[torch.Tensor]:
    """The scales a ``space="normalized"`` disagreement reward divides by now (none otherwise)."""
    module = getattr(reward, "module", None)
    scales = (getattr(module, name, None) for name in ("agent_scale", "object_scale"))
    scales = (getattr(s, "scale", s) for s in scales)  # a normaliser's current scale
    return [scale for scale in scales if isinstance(scale, torch.Tensor)]


def weights_fingerprint(model: torch.nn.Module, reward: torch.nn.Module | None = None) -> int:
    """A 52-bit hash of every parameter and buffer of ``model`` and ``reward``, and of
    ``reward``'s scales.

    Normalisers are buffers, so they count; so do the scale tensors a
    ``space="normalized"`` disagreement reward divides by (plain attributes)
    and an RND reward's networks and running statistics.
    Equal weights give equal fingerprints on any machine; 52 bits so that the
    value survives a float64 metric exactly.

    Examples:
        >>> import torch
        >>> net = torch.nn.Linear(2, 2)
        >>> before = weights_fingerprint(net)
        >>> with torch.no_grad():
        ...     _ = net.bias.add_(1.0)
        >>> before == weights_fingerprint(net), before < 2**52
        (False, True)
    """
    digest = hashlib.blake2b(digest_size=8)
    tensors = sorted(model.state_dict().items())
    tensors += [(f"reward.{i}", scale) for i, scale in enumerate(reward_scales(reward))]
    if reward is not None:  # an RND module's networks and statistics
        tensors += sorted((f"reward.{k}", v) for k, v in reward.state_dict().items())
    for name, tensor in tensors:
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return int.from_bytes(digest.digest(), "little") % 2**52


class PlanningPolicy(TensorDictModuleBase):
    """The collectors' policy: the iCEM planner, and what each call planned with.

    Next to the action it writes, under ``"planning"`` (batch of the input):
    ``fingerprint`` (:func:`weights_fingerprint` of the world model and reward
    the call used), ``time`` (the call's seconds, split evenly over the envs
    of the batch), ``best_cost`` (each env's lowest cost of the last CEM
    iteration) and ``nan_costs`` (the call's NaN candidate costs, split
    likewise). The world model and the reward are its registered
    submodules, so ``TensorDict.from_module(policy)`` is exactly their
    parameters and buffers (normalisers and an RND module's statistics
    included; the disagreement reward has none): the weights a collector
    sends to its workers.

    Args:
        planner: the :class:`~ceeus_torchrl.planners.ICEMPlanner` over ``model``.
        model: the world model the planner imagines with.
        reward: the planner's intrinsic reward (for ``space="normalized"`` it
            reads ``model``'s normalisers, :func:`make_intrinsic_reward`).
    """

    def __init__(self, planner: ICEMPlanner, model: EnsembleWorldModel,
                 reward: torch.nn.Module) -> None:
        super().__init__()
        self.model = model
        self.reward = reward
        # Not a submodule: the planner's world model and reward ARE these two.
        self.__dict__["planner"] = planner
        self.in_keys = list(planner.in_keys)
        self.out_keys = [*planner.out_keys, *((PLANNING_KEY, k) for k in
                                             ("fingerprint", "time", "best_cost", "nan_costs"))]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Every call: a weight sync writes through ``.data``, which no version
        # counter sees, so a cached hash could miss it.
        fingerprint = weights_fingerprint(self.model, self.reward)
        start = time.perf_counter()
        tensordict = self.planner(tensordict)
        seconds = time.perf_counter() - start
        batch, device = tensordict.batch_size, tensordict.device
        share = 1.0 / max(1, batch.numel())
        best = self.planner.last_plan.get("best_costs")
        best = (best[-1].reshape(*batch, 1).float() if best is not None
                else torch.full((*batch, 1), math.nan, device=device))
        tensordict.set(PLANNING_KEY, TensorDict({
            "fingerprint": torch.full((*batch, 1), fingerprint, dtype=torch.int64, device=device),
            "time": torch.full((*batch, 1), seconds * share, device=device),
            "best_cost": best,
            "nan_costs": torch.full((*batch, 1), self.planner.last_nan_cost_count * share,
                                    device=device),
        }, batch_size=batch, device=device))
        return tensordict


def planning_metrics(data: TensorDictBase, parallel: int, fingerprint: int | None) -> dict[str, float]:
    """Planner metrics of one iteration's collected ``data`` (any batch shape).

    ``time/planning`` is the summed planning time divided by ``parallel``
    (the workers that planned side by side), so it compares with the
    collection's wall time. ``collector/stale_weight_steps`` counts the steps
    planned with weights other than ``fingerprint`` (the trainer's, pushed
    before the collection): 0 unless a weight sync failed.
    """
    if PLANNING_KEY not in data.keys():  # policy=random
        return {"time/planning": 0.0, "planner/nan_costs": 0.0}
    info = data.get(PLANNING_KEY)
    out = {"time/planning": info.get("time").sum().item() / parallel,
           "planner/nan_costs": info.get("nan_costs").sum().round().item(),
           "planner/best_trajectory_cost": info.get("best_cost").mean().item()}
    if fingerprint is not None:
        out["collector/stale_weight_steps"] = float(
            (info.get("fingerprint") != fingerprint).sum().item())
    return out


class CollectionStats:
    """The collection metrics of one iteration, summed over its batches of episodes.

    An iteration is collected in rounds (one episode per env); a stopped run
    saves the rounds collected so far with :meth:`state_dict`, so the resumed
    iteration logs the metrics of all its episodes.
    """

    SUMMED = ("seconds", "time/planning", "planner/nan_costs", "collector/stale_weight_steps")

    def __init__(self, state: Mapping[str, float] | None = None) -> None:
        self.values: dict[str, float] = dict(state or {})

    def add(self, data: TensorDictBase, seconds: float, parallel: int,
            fingerprint: int | None) -> None:
        """Add one round: its collected ``data`` and wall ``seconds`` (:func:`planning_metrics`)."""
        metrics = {"seconds": seconds, **planning_metrics(data, parallel, fingerprint)}
        self.values["rounds"] = self.values.get("rounds", 0) + 1
        for key, value in metrics.items():
            self.values[key] = self.values.get(key, 0.0) + value

    def metrics(self) -> dict[str, float]:
        """The iteration's metrics: sums, the mean best cost, and the simulation time."""
        out = {k: v for k, v in self.values.items() if k in self.SUMMED}
        if "planner/best_trajectory_cost" in self.values:  # rounds are of equal size
            out["planner/best_trajectory_cost"] = (self.values["planner/best_trajectory_cost"]
                                                   / self.values["rounds"])
        out["time/simulation"] = out.pop("seconds", 0.0) - out.get("time/planning", 0.0)
        return out

    def state_dict(self) -> dict[str, float]:
        return dict(self.values)


class StepHook(Transform):
    """A transform that calls ``callback(number of envs stepped)`` after every env step.

    Appended to the in-process collection env, it moves the progress bar and
    raises :class:`~stopping.StopRequested` after the step during which a
    stop was asked for (its ``callback`` does both).
    """

    def __init__(self, callback: Callable[[int], None]) -> None:
        super().__init__()
        self.callback = callback

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.callback(max(1, next_tensordict.batch_size.numel()))
        return next_tensordict


# --------------------------------------------------------------- checkpoints
RESUME_DIR = "resume"


def _numpy_state_to_tensors(state: tuple) -> tuple:
    name, keys, pos, has_gauss, cached = state
    return (name, torch.from_numpy(keys.copy()), int(pos), int(has_gauss), float(cached))


def rng_snapshot(env, planner) -> dict:
    """Every generator's state now (a copy): global, each env's and the planner's.

    Taken after every round of episodes, it is what a run stopped before the
    next round saves, so that the resumed run draws the same episodes.
    """
    import copy
    import random

    return copy.deepcopy({
        "torch": torch.get_rng_state(),
        # numpy's state holds an array: stored as a tensor so weights_only loading works.
        "numpy": _numpy_state_to_tensors(np.random.get_state()),
        "python": random.getstate(),
        # The collector has already reset the envs for the next episode: store each
        # generator as it was before that reset, so the resumed run redraws it. None:
        # the envs and planners live in scaled-out workers and are not saved.
        "env": None if env is None else [e.last_reset_rng_state for e in base_envs(env)],
        "planner": None if planner is None else planner.planning_state(),
    })


def _set_rng_state(state: Mapping, env) -> bool:
    """Restore the global generators, and the envs' where saved; whether the envs' were."""
    import random

    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy(), pos, has_gauss, cached))
    random.setstate(state["python"])
    saved = state["env"]
    if isinstance(saved, Mapping):  # a checkpoint of one env (before env.num_envs)
        saved = [saved]
    if env is None or saved is None:
        return False
    envs = base_envs(env)
    if len(saved) != len(envs):
        return False
    for base, env_state in zip(envs, saved, strict=True):
        base.set_rng_state(env_state)
    return True


def save_checkpoint(run_dir: Path, iteration: int, *, config: configs.FreePlayConfig, history,
                    model, trainer, rng: dict, buffer, logger=None, reward=None, rnd_trainer=None,
                    partial: Mapping[str, Any] | None = None) -> None:
    """Write the world-model checkpoint and the full resume state, both atomically.

    ``checkpoints/model_iter_XXXX.pt`` (kept for every checkpoint, for zero-shot
    evaluation of intermediate models) and ``checkpoints/model_latest.pt`` hold
    the model with its normalisers (``model_iter_0250.pt`` is the model after
    250 iterations, the original's ``checkpoints_249``). ``resume/`` holds
    the resolved config and everything an exact resume needs: optimiser, the
    intrinsic reward's state (``reward``: an RND module's networks and
    statistics, and ``rnd_trainer``'s optimiser; the disagreement reward has none), the
    generators of :func:`rng_snapshot` ``rng`` (each env's of a batched env and
    the planner's; ``None`` for scaled-out collectors, whose envs and planners
    live in their workers), the iteration counter, the metric history and the
    replay buffer. ``partial``: a run stopped inside iteration ``iteration``
    (``{"rounds": rounds of episodes collected, "stats": CollectionStats.state_dict()}``;
    all rounds collected means its training is pending); then only ``resume/``
    is written. It is written to ``resume.tmp/`` and swapped in by renames, so
    a crash at any point leaves a complete previous checkpoint (``resume/``
    or, mid-swap, ``resume.old/``).
    """
    from ceeus_torchrl.models import atomic_torch_save, save_world_model

    env_name = config.env.name
    if partial is None:
        ckpt_dir = run_dir / "checkpoints"
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        extra = {"env": env_name, "iteration": iteration}
        save_world_model(ckpt_dir / f"model_iter_{iteration:04d}.pt", model, extra=extra)
        shutil.copyfile(ckpt_dir / f"model_iter_{iteration:04d}.pt", ckpt_dir / ".model_latest.tmp")
        os.replace(ckpt_dir / ".model_latest.tmp", ckpt_dir / "model_latest.pt")

    tmp, final, old = (run_dir / f"{RESUME_DIR}{s}" for s in (".tmp", "", ".old"))
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    state = {
        "format": RESUME_FORMAT,
        "env": env_name,
        "config": dataclasses.asdict(config),
        "iteration": iteration,
        "partial": None if partial is None else dict(partial),
        "history": history,
        "model": model.state_dict(),
        "trainer": trainer.state_dict(),
        "reward": {} if reward is None else reward.state_dict(),
        "rnd_trainer": None if rnd_trainer is None else rnd_trainer.state_dict(),
        "rng": rng,
        "logger": logger.state_dict() if logger is not None and hasattr(logger, "state_dict") else None,
    }
    atomic_torch_save(state, tmp / "state.pt")
    buffer.dumps(tmp / "buffer")
    if final.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)


RESUME_FORMAT = "ceeus_torchrl/free_play_resume/1"
"""The resume state's format (``partial`` is absent in the checkpoints of older versions)."""


RESUMABLE_KEYS = (
    "resume", "device", "num_threads", "logger", "wandb", "video", "video_steps",
    "plot_every", "checkpoint_every", "heatmap_every", "heatmap_bin_size", "collector", "ray",
    "output_dir",
    "model.train.num_threads", "model.train.compile",
)
"""Keys (and sections) a resumed run may change; every other setting is the run's own.

``collector`` and ``ray`` included: a run may be scaled out (or back) when
it resumes; only a ``collector=single`` run resumed as one is exact."""


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, object]:
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        out.update(_flatten(value, f"{name}.") if isinstance(value, Mapping) else {name: value})
    return out


def flat_config(cfg: object) -> dict[str, object]:
    """A config (dataclasses, DictConfig or dict) as ``{"a.b.c": value}`` (lists and ``None`` kept)."""
    if dataclasses.is_dataclass(cfg):
        cfg = dataclasses.asdict(cfg)
    elif isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    return _flatten(cfg)


def new_run_config(cfg: DictConfig, overrides: Iterable[str]) -> configs.FreePlayConfig:
    """The config of a new run, checked, its planner resolved once (``planner.profile``).

    ``overrides``: the command line's (Hydra's ``overrides.task``); the planner
    keys it names keep their values (:func:`configs.resolve_planner`). The run
    saves this config (``config.yaml``, hparams, resume state), so it says what ran.
    """
    new = configs.load(cfg)
    return configs.resolve_planner(new, get_task(new.env.name, "free_play"), overrides)


def resumed_config(cfg: DictConfig, saved: Mapping, overrides: Iterable[str]) -> configs.FreePlayConfig:
    """The saved config of a run, with this command line's resumable keys applied.

    A resumed run keeps its own settings, its planner as resolved when the run
    started, so they need not be typed again. The command line may change only
    ``RESUMABLE_KEYS``, and ``env.iterations`` when it names it (a run extended
    with more iterations; the caller checks that it is not fewer than the run
    has done): each other key it names (``seed=3``) must keep the run's
    value, and with a group option (``env=``, ``model=``, ``model_preset=``,
    ``budget=``: it names no single key but sets many) the whole config it
    composes, checked and resolved as a new run's, must be the run's, as when
    re-running the run's own command line. Otherwise raises
    :class:`ConfigError` listing the keys that differ.
    """
    overrides = list(overrides)
    current, old = flat_config(cfg), flat_config(dict(saved))
    named = configs.named_keys(overrides)
    extend = EXTENDABLE_KEY in named
    if not named <= current.keys():  # a group option: every key, the planner resolved
        current = flat_config(new_run_config(cfg, overrides))
        named = current.keys() | old.keys()
    conflicts = [
        f"{key}: the run has {old.get(key)!r}, the command line gives {current.get(key)!r}"
        for key in sorted(named)
        if not _resumable(key) and not (extend and key == EXTENDABLE_KEY)
        and current.get(key) != old.get(key)
    ]
    if conflicts:
        raise ConfigError(
            "cannot resume the run in output_dir with different settings (start a new "
            "output_dir instead):\n  " + "\n  ".join(conflicts)
        )
    try:
        merged = configs.free_play_node(saved)
    except Exception as err:  # noqa: BLE001 - any mismatch means an older recipe's run
        raise ConfigError(f"the run's saved config does not fit this recipe: {err}") from err
    for key in RESUMABLE_KEYS + ((EXTENDABLE_KEY,) if extend else ()):
        OmegaConf.update(merged, key, OmegaConf.select(cfg, key), merge=False)
    return configs.load(merged)


EXTENDABLE_KEY = "env.iterations"
"""The one run setting a resumed run may raise: more iterations extend a run."""


def _resumable(key: str) -> bool:
    """Whether ``key`` is, or lies in, one of :data:`RESUMABLE_KEYS`."""
    return any(key == name or key.startswith(f"{name}.") for name in RESUMABLE_KEYS)


def find_resume_state(run_dir: Path) -> Path | None:
    """The complete resume folder of a run, if any (``resume/``, else ``resume.old/``)."""
    for name in (RESUME_DIR, f"{RESUME_DIR}.old"):
        folder = run_dir / name
        if (folder / "state.pt").is_file() and (folder / "buffer").is_dir():
            return folder
    return None


def read_resume_state(folder: Path) -> dict:
    """Load and check ``folder/state.pt``; one clear line when it is unfit (any way)."""
    from ceeus_torchrl.models import CheckpointError, read_checkpoint

    try:
        return read_checkpoint(folder / "state.pt", RESUME_FORMAT,
                               "ceeus_torchrl free-play resume state",
                               keys=("config", "iteration", "model", "trainer", "rng"))
    except CheckpointError as err:
        raise ConfigError(f"cannot resume: {err}") from None


@dataclasses.dataclass
class Resumed:
    """Where a resumed run goes on (:func:`load_resume_state`)."""

    iteration: int
    """Iterations finished (and trained)."""
    rounds: int
    """Rounds of episodes of iteration ``iteration`` already collected (0: none)."""
    stats: dict
    """Their :class:`CollectionStats` state."""
    history: list[dict]
    logger_state: dict | None
    planner_state: dict | None
    """``None`` where the envs' generators could not be restored (see :func:`load_resume_state`)."""


def load_resume_state(folder: Path, state: Mapping, *, model, trainer, env, buffer,
                      reward=None, rnd_trainer=None) -> Resumed:
    """Restore a run from its resume ``state`` (all but the planner, see below).

    ``env``: the in-process collection env (``None`` for scaled-out
    collectors, whose envs live in their workers). ``buffer``'s storage may
    be larger than the saved one (a run extended with more iterations).

    Returns:
        Where the run goes on. Its ``planner_state`` is ``None`` where the
        envs' generators could not be restored (the run was collected by
        workers, or ``env`` is ``None``): then the resumed run is not exact
        and draws new streams (:func:`stream_seed`). Restore the planner with
        ``load_planning_state`` only after building the collector: the
        collector runs the policy once when it is built, which would advance
        the restored generators.
    """
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

    model.load_state_dict(state["model"])
    trainer.load_state_dict(state["trainer"])
    if reward is not None:  # resume states of older versions hold no reward state
        reward.load_state_dict(state.get("reward", {}))
    if rnd_trainer is not None:
        rnd_trainer.load_state_dict(state["rnd_trainer"])
    exact = _set_rng_state(state["rng"], env)
    saved = state["config"]["env"]
    saved_size = saved["iterations"] * saved["episodes_per_iteration"] * saved["episode_length"]
    if saved_size == buffer.storage.max_size:
        buffer.loads(folder / "buffer")
    else:  # extended: the saved transitions, in order, into the larger storage
        scratch = folder.parent / "buffer_storage.extend"
        shutil.rmtree(scratch, ignore_errors=True)
        old = TensorDictReplayBuffer(storage=LazyMemmapStorage(saved_size, scratch_dir=scratch))
        old.loads(folder / "buffer")
        buffer.extend(old[:len(old)])
        del old
        shutil.rmtree(scratch, ignore_errors=True)
    partial = state.get("partial") or {"rounds": 0, "stats": {}}
    return Resumed(iteration=state["iteration"], rounds=partial["rounds"], stats=partial["stats"],
                   history=list(state["history"]), logger_state=state["logger"],
                   planner_state=state["rng"]["planner"] if exact else None)


def free_play_data(run_dir: Path) -> tuple[dict, TensorDictBase]:
    """A free-play run's saved config and its transitions ``[M]``, in collection order.

    The transitions are the replay buffer of the run's latest checkpoint (its
    resume state), read into memory; each episode's steps are contiguous.
    Raises :class:`ConfigError` naming the directory when it holds no run.
    """
    import tempfile

    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

    folder = find_resume_state(run_dir) if run_dir.is_dir() else None
    if folder is None:
        raise ConfigError(f"{run_dir} holds no free-play run with a checkpoint "
                          "(give a run directory of recipes/cee_us.py)")
    saved = read_resume_state(folder)["config"]
    env = saved["env"]
    size = env["iterations"] * env["episodes_per_iteration"] * env["episode_length"]
    with tempfile.TemporaryDirectory() as scratch:
        buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(size, scratch_dir=scratch))
        buffer.loads(folder / "buffer")
        transitions = buffer[:len(buffer)].clone().to_tensordict()  # into memory, then the scratch goes
    return saved, transitions


def truncate_csv_logs(log_dir: Path, start_iteration: int) -> None:
    """Drop CSV rows logged at or after ``start_iteration`` (work redone after a resume)."""
    for csv_file in Path(log_dir).rglob("*.csv"):
        rows = csv_file.read_text().splitlines()
        kept = [r for r in rows if r and int(float(r.split(",")[0])) < start_iteration]
        csv_file.write_text("".join(f"{r}\n" for r in kept))
