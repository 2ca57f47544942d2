"""Free-play collection: batched envs, scaled-out workers, weight sync, planning records.

The recipe's one collection loop runs on any of three TorchRL collectors
(``collector=single|multisync|ray``, :func:`make_collector`); this file
builds them, the workers' envs and planners (:class:`WorkerSpec`), the
policy that records what each planning call used (:class:`PlanningPolicy`)
and the iteration's collection metrics (:class:`CollectionStats`).
"""

from __future__ import annotations

# utils first: it picks the headless MuJoCo GL backend before torchrl imports mujoco.
from utils import (
    ConfigError,
    base_envs,
    make_env,
    make_intrinsic_reward,
    make_planner,
    make_world_model,
)

# isort: split

import dataclasses
import functools
import hashlib
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import configs
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Transform
from torchrl.weight_update import MultiProcessWeightSyncScheme

if TYPE_CHECKING:
    from torchrl.collectors import BaseCollector
    from torchrl.envs import EnvBase, TransformedEnv

    from ceeus_torchrl.models import EnsembleWorldModel
    from ceeus_torchrl.planners import ICEMPlanner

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


def worker_explorer(spec: WorkerSpec) -> TensorDictModuleBase:
    """A worker's scripted explorer (``policy=scripted``), seeded with the worker's planner seed."""
    from ceeus_torchrl.explorers import make_scripted_explorer

    torch.set_num_threads(spec.threads)
    return make_scripted_explorer(spec.env, seed=spec.planner_seed)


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


WEIGHT_WAIT_S = 120.0
"""How long a local worker waits for weights (TorchRL's queue transport waits 10 s)."""


class PatientWeightSync(MultiProcessWeightSyncScheme):
    """TorchRL's queue-based weight sync whose workers wait ``wait_s`` seconds for weights.

    A worker blocks on its weight queue while it starts and after each
    "receive" instruction. TorchRL's scheme builds the worker's
    ``MPTransport`` with its 10 s default, and a worker that started while
    the machine was busy (the trainer, other runs, a test suite) gave up
    before the first weights arrived: the run failed at start-up. ``wait_s``
    travels with the scheme into the worker (it is pickled with it).

    Args:
        wait_s: seconds a worker waits for weights.
    """

    def __init__(self, wait_s: float = WEIGHT_WAIT_S) -> None:
        super().__init__()
        self.wait_s = float(wait_s)

    def _init_on_receiver_impl(self, **kwargs: Any) -> None:
        super()._init_on_receiver_impl(**kwargs)
        self._receiver_transport.timeout = self.wait_s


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
    collects with TorchRL's ``RandomPolicy``; a scripted explorer (``policy=scripted``)
    is built in each worker by :func:`worker_explorer`, with no weights to send.
    """
    from torchrl.collectors import Collector, MultiSyncCollector, RandomPolicy

    frames = frames_per_batch or cfg.env.episodes_per_iteration * cfg.env.episode_length
    name = cfg.collector.name
    if name == "single":
        return Collector(env, policy if policy is not None else RandomPolicy(env.full_action_spec),
                         frames_per_batch=frames, total_frames=total_frames, device=device)
    envs = [functools.partial(worker_env, spec) for spec in specs]
    # Workers build their own policy: the planner (icem) or the scripted explorer; none
    # for policy=random (TorchRL's RandomPolicy).
    planning = isinstance(policy, PlanningPolicy)
    factories = (None if policy is None else
                 [functools.partial(worker_policy if planning else worker_explorer, spec)
                  for spec in specs])
    if name == "multisync":
        return MultiSyncCollector(
            envs, policy=policy if planning else None, policy_factory=factories,
            frames_per_batch=frames,
            total_frames=total_frames, cat_results="stack",
            num_threads=cfg.num_threads, num_sub_threads=cfg.collector.worker_threads,
            # Copies through queues, applied in each worker on acknowledgement.
            weight_sync_schemes={"policy": PatientWeightSync()} if planning else None,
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

    if not isinstance(policy, PlanningPolicy) or isinstance(collector, Collector):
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
