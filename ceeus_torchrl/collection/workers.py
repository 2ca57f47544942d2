"""Scaled-out collection: the workers' specs, envs and planners, the collectors, weight sync."""

from __future__ import annotations

import dataclasses
import functools
import os
import warnings
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.weight_update import MultiProcessWeightSyncScheme

from ceeus_torchrl.builders import make_intrinsic_reward, make_planner, make_world_model
from ceeus_torchrl.collection.envs import env_seeds, make_collection_env
from ceeus_torchrl.collection.policy import PlanningPolicy
from ceeus_torchrl.envs.factory import make_env
from ceeus_torchrl.errors import ConfigError

if TYPE_CHECKING:
    from torchrl.collectors import BaseCollector
    from torchrl.envs import EnvBase

    from ceeus_torchrl.planners import ICEMConfig
    from ceeus_torchrl.sections import (
        CollectorSection,
        EnvSection,
        IntrinsicRewardSection,
        ModelSection,
        PlannerOptions,
        RaySection,
    )

DISTRIBUTED_INSTALL = 'pip install -e ".[distributed]"'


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
    model: ModelSection | None = None  # None: no planner (random or scripted actions)
    planner: ICEMConfig | None = None
    planner_options: PlannerOptions | None = None
    intrinsic_reward: IntrinsicRewardSection | None = None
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
    options = spec.planner_options
    planner = make_planner(spec.planner, probe, model, reward, seed=spec.planner_seed,
                           compile=options.compile, matmul_dtype=options.matmul_dtype)
    probe.close()
    policy = PlanningPolicy(planner, model, reward)
    policy.load_state_dict(spec.weights)
    return policy


def worker_explorer(spec: WorkerSpec) -> TensorDictModuleBase:
    """A worker's scripted explorer (``policy=scripted``), seeded with the worker's planner seed."""
    from ceeus_torchrl.explorers import make_scripted_explorer

    torch.set_num_threads(spec.threads)
    return make_scripted_explorer(spec.env, seed=spec.planner_seed)


def worker_specs(probe: EnvBase, policy: TensorDictModuleBase | None, *, env: EnvSection,
                 workers: int, threads: int, seed: int, device: torch.device,
                 model: ModelSection | None = None, planner: ICEMConfig | None = None,
                 planner_options: PlannerOptions | None = None,
                 intrinsic_reward: IntrinsicRewardSection | None = None) -> list[WorkerSpec]:
    """One :class:`WorkerSpec` per worker: distinct, deterministic env and planner seeds.

    The run's ``W * K`` envs (``W = workers``, ``K = env.num_envs``) are
    numbered ``j = w * K + i`` (worker ``w``, env ``i`` of its batch): env
    ``j`` is seeded with the ``j``-th seed of TorchRL's chain from ``seed``
    (:func:`env_seeds`) and plans with the generator seeded ``seed + j``, as
    one ``SerialEnv`` of all ``W * K`` envs and one planner over them would.
    ``policy``: a :class:`PlanningPolicy` (its weights, and the ``model``,
    ``planner``, ``planner_options`` and ``intrinsic_reward`` sections, go to the workers, who
    build their own), a scripted explorer or ``None`` (random actions).
    """
    k = env.num_envs
    seeds = env_seeds(probe, seed, workers * k)
    planning = isinstance(policy, PlanningPolicy)
    weights = ({n: t.detach().cpu().clone() for n, t in policy.state_dict().items()}
               if planning else None)
    return [WorkerSpec(
        env=env.name, env_kwargs=env.env_kwargs(), episode_length=env.episode_length,
        num_envs=k, env_seed=seeds[w * k], planner_seed=seed + w * k,
        threads=threads, device=str(device),
        model=model if planning else None, planner=planner if planning else None,
        planner_options=planner_options if planning else None,
        intrinsic_reward=intrinsic_reward if planning else None, weights=weights,
    ) for w in range(workers)]


def require_ray(what: str = "collector=ray") -> None:
    """Fail at start-up, in one line, when Ray is not installed."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError(f"{what} needs Ray, an optional extra: {DISTRIBUTED_INSTALL}") from None


def ray_init_config(section: RaySection, cpus: int, threads: int) -> dict[str, Any]:
    """``ray.init`` arguments: a local cluster on 127.0.0.1, or the one at ``section.address``.

    The local cluster has ``cpus`` CPUs, no dashboard and no usage stats
    (``RAY_USAGE_STATS_ENABLED=0``). Either way the workers get this
    checkout's ``recipes/`` on their ``PYTHONPATH`` (every machine of a
    cluster needs the project installed the same way, in the same environment) and
    ``threads`` OpenMP threads.
    """
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    runtime_env = {"env_vars": {
        "PYTHONPATH": os.environ.get("PYTHONPATH", ""), "RAY_USAGE_STATS_ENABLED": "0",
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


def make_collector(collector: CollectorSection, *, env: EnvBase | None,
                   policy: TensorDictModuleBase | None, specs: list[WorkerSpec] | None,
                   frames_per_batch: int, total_frames: int, device: torch.device,
                   num_threads: int | None = None, ray: RaySection | None = None) -> BaseCollector:
    """The collector of the ``collector`` section, ``frames_per_batch`` frames per batch.

    The free-play recipe collects one round of episodes per batch (an episode
    of every env), so that a stopped run keeps the rounds it finished.
    ``num_threads``: the main process's torch threads (``multisync``);
    ``ray``: the cluster of ``collector.name="ray"``.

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

    from ceeus_torchrl.sections import RaySection

    frames = frames_per_batch
    name = collector.name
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
            num_threads=num_threads, num_sub_threads=collector.worker_threads,
            # Copies through queues, applied in each worker on acknowledgement.
            weight_sync_schemes={"policy": PatientWeightSync()} if planning else None,
        )
    require_ray()
    from torchrl.collectors.distributed import RayCollector

    threads = collector.worker_threads
    with warnings.catch_warnings():
        # "The policy is not an nn.Module ... a no-op": there is no central policy, the
        # workers build theirs; push_weights sends the weights explicitly.
        warnings.filterwarnings("ignore", "The policy is not an nn.Module")
        return RayCollector(
            envs, policy_factory=factories, frames_per_batch=frames, total_frames=total_frames,
            collector_class=Collector, sync=True,
            ray_init_config=ray_init_config(ray or RaySection(), len(specs) * threads, threads),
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
