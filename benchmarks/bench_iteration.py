"""Projected hours of a paper-scale CEE-US free play, by part, now against the baseline.

An iteration collects 2000 real steps and then trains the ensemble on all data
so far with the library's training preset (``training_preset(env, "gnn")``),
so iteration k (0-based) takes ``epochs * ceil(2000 (k + 1) / batch_size)``
gradient steps per member; PLAYGROUND runs 250 iterations, CONSTRUCTION and
ROBODESK 300 (each free-play task's own count).
This script measures, in one process,

* planning: one iCEM call through the GNN ensemble (compiled imagined step)
  on a batch of ``K`` real states from ``K`` envs, i.e. ``env.num_envs=K``;
  its cost per env step is the call's time divided by ``K``;
* simulation: one ``env.step`` of a real env;
* training: gradient steps on real transitions, eager (the trainer before the
  compiled step) and compiled (``model.train.compile=true``);

and scales them to whole runs. With ``--workers W`` (``collector=multisync``
with W workers) the planning calls are timed while W - 1 other processes run
the same planning loop, so the shared cores and memory are paid for, and
collection is divided among the W workers; training then runs alone in the
main process with ``--train-threads`` threads (the workers wait for the new
weights). It prints the projection of the baseline (``K = 1``, one process,
eager training at one thread: the recipe as it was) and of the chosen
configuration, part by part, and their ratio.

    python benchmarks/bench_iteration.py --env playground --threads 1 --num-envs 10
    python benchmarks/bench_iteration.py --env construction --num-envs 10 --calls 6
    python benchmarks/bench_iteration.py --env playground --workers 2 --train-threads 2
    python benchmarks/bench_iteration.py --env construction --device cuda --num-envs 10
    python benchmarks/bench_iteration.py --env robodesk --num-envs 1 --calls 3
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from _common import set_threads, sync
from tensordict import TensorDictBase
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.modules import WorldModelWrapper

from ceeus_torchrl.envs import ENV_CLASSES, ObjectCentricModelEnv
from ceeus_torchrl.models import EnsembleTrainer, GNNEnsemble, training_preset
from ceeus_torchrl.planners import ICEMPlanner
from ceeus_torchrl.rewards import EnsembleDisagreementReward
from ceeus_torchrl.tasks import get_task

STEPS_PER_ITERATION = 2000
"""Env steps of a free-play iteration: the same (10 x 200 or 20 x 100) in every env."""
ITERATIONS = {env: get_task(env, "free_play").iterations for env in ENV_CLASSES}
for _env in ENV_CLASSES:
    _task = get_task(_env, "free_play")
    assert _task.episodes_per_iteration * _task.episode_steps == STEPS_PER_ITERATION, _env


def gradient_steps(iteration: int, epochs: int, batch: int) -> int:
    """Gradient steps of free-play iteration ``iteration`` (0-based) on all data so far."""
    return epochs * math.ceil(STEPS_PER_ITERATION * (iteration + 1) / batch)


def total_gradient_steps(env: str) -> int:
    """Gradient steps of a whole paper-scale free play of ``env``."""
    preset = training_preset(env, "gnn")
    return sum(
        gradient_steps(k, preset.epochs, preset.batch_size) for k in range(ITERATIONS[env])
    )


def make_envs(env: str, num: int, device: torch.device) -> list[TransformedEnv]:
    cls = ENV_CLASSES[env]
    return [TransformedEnv(cls(seed=i, device=device), InitTracker()) for i in range(num)]


def control_loop(
    envs: list[TransformedEnv], planner: ICEMPlanner, calls: int, device: torch.device
) -> tuple[float, float, list[TensorDictBase]]:
    """Median seconds per batched planning call and per env step, and the transitions."""
    tds = [env.reset() for env in envs]
    plan_times, sim_times, transitions = [], [], []
    for _ in range(calls + 2):  # the first two calls warm up (and compile)
        batch = torch.stack(tds)
        t0 = time.perf_counter()
        batch = planner(batch)
        sync(device)
        t1 = time.perf_counter()
        stepped = [env.step(batch[i]) for i, env in enumerate(envs)]
        t2 = time.perf_counter()
        plan_times.append(t1 - t0)
        sim_times.append((t2 - t1) / len(envs))
        transitions.extend(td.clone() for td in stepped)
        tds = [env.step_mdp(td) for env, td in zip(envs, stepped, strict=True)]
    return statistics.median(plan_times[2:]), statistics.median(sim_times[2:]), transitions


def training_step(trainer: EnsembleTrainer, data: TensorDictBase, rounds: int) -> float:
    """Median seconds per gradient step over ``rounds`` one-epoch fits (after a warm-up)."""
    trainer.fit(data)  # warm-up: compiles, allocates the optimiser state
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        result = trainer.fit(data, update_normalizers=False)
        sync(trainer.device)
        times.append((time.perf_counter() - t0) / result.num_steps)
    return statistics.median(times)


def spin_planning(env: str, num_envs: int) -> None:
    """Plan in a loop until killed: the load of one more collection worker."""
    set_threads(1)
    envs = make_envs(env, num_envs, torch.device("cpu"))
    model = GNNEnsemble.preset(env)
    model_env = ObjectCentricModelEnv.from_env(
        envs[0], WorldModelWrapper(model, EnsembleDisagreementReward())
    )
    planner = ICEMPlanner(model_env, get_task(env, "free_play").planner_config(), seed=1,
                          compile=True)
    control_loop(envs, planner, 1, torch.device("cpu"))  # compiles
    print("planning", flush=True)
    while True:
        control_loop(envs, planner, 1, torch.device("cpu"))


def start_workers(env: str, num_envs: int, count: int) -> list[subprocess.Popen]:
    """``count`` processes running :func:`spin_planning`, once they are planning."""
    workers = [
        subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--env", env, "--num-envs",
             str(num_envs), "--spin"],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )
        for _ in range(count)
    ]
    for worker in workers:  # each prints a line when its planner has compiled
        worker.stdout.readline()
    return workers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=sorted(ITERATIONS), default="playground")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--num-envs", type=int, default=10, help="K: envs per planning call")
    parser.add_argument("--calls", type=int, default=10, help="planning calls to time")
    parser.add_argument("--rounds", type=int, default=3, help="training epochs to time")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--workers", type=int, default=1,
                        help="W: collection processes (timed with W - 1 others planning)")
    parser.add_argument("--train-threads", type=int, default=None,
                        help="threads of the training phase (default: --threads)")
    parser.add_argument("--spin", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.spin:
        spin_planning(args.env, args.num_envs)
        return
    threads = set_threads(args.threads)
    train_threads = args.train_threads or threads
    device = torch.device(args.device)
    preset = training_preset(args.env, "gnn")
    model = GNNEnsemble.preset(args.env).to(device)

    def planner_for(envs: list[TransformedEnv]) -> ICEMPlanner:
        model_env = ObjectCentricModelEnv.from_env(
            envs[0], WorldModelWrapper(model, EnsembleDisagreementReward())
        )
        return ICEMPlanner(model_env, get_task(args.env, "free_play").planner_config(),
                           seed=0, compile=True)

    plan, sim, transitions = {}, {}, []
    for k in sorted({1, args.num_envs}):
        envs = make_envs(args.env, k, device)
        plan[k], sim[k], new = control_loop(envs, planner_for(envs), args.calls, device)
        transitions.extend(new)
    if args.workers > 1:
        others = start_workers(args.env, args.num_envs, args.workers - 1)
        try:
            envs = make_envs(args.env, args.num_envs, device)
            plan["W"], sim["W"], _ = control_loop(envs, planner_for(envs), args.calls, device)
        finally:
            for worker in others:
                worker.kill()
                worker.wait()
    else:
        plan["W"], sim["W"] = plan[args.num_envs], sim[args.num_envs]
    data = torch.stack(transitions)
    data = data[torch.arange(STEPS_PER_ITERATION) % len(data)]
    train = {}
    for compiled, n_threads in ((False, threads), (True, train_threads)):
        set_threads(n_threads)
        trainer = EnsembleTrainer.preset(copy.deepcopy(model), args.env, epochs=1, seed=0,
                                         compile=compiled)
        train[compiled] = training_step(trainer, data, args.rounds)

    iterations, steps = ITERATIONS[args.env], total_gradient_steps(args.env)
    env_steps = iterations * STEPS_PER_ITERATION

    base = {
        "planning": env_steps * plan[1] / 3600,
        "simulation": env_steps * sim[1] / 3600,
        "training": steps * train[False] / 3600,
    }
    per_worker = env_steps / args.workers
    new = {
        "planning": per_worker * plan["W"] / args.num_envs / 3600,
        "simulation": per_worker * sim["W"] / 3600,
        "training": steps * train[True] / 3600,
    }
    print(f"CEE-US free play, {args.env}, paper settings ({iterations} iterations of "
          f"{STEPS_PER_ITERATION} steps, {steps / 1e6:.1f} M gradient steps of batch "
          f"{preset.batch_size} x {model.ensemble_size}); device {device}, torch threads "
          f"{threads}")
    for k in sorted(k for k in plan if k != "W"):
        print(f"  planning call, K = {k:2d} envs: {plan[k] * 1e3:8.1f} ms "
              f"= {plan[k] / k * 1e3:7.1f} ms per env step")
    if args.workers > 1:
        print(f"  planning call, K = {args.num_envs:2d} envs, next to {args.workers - 1} "
              f"planning process(es): {plan['W'] * 1e3:8.1f} ms")
    print(f"  simulator step (env.step):  {sim[1] * 1e3:8.2f} ms")
    print(f"  gradient step, eager, {threads} thread(s):    {train[False] * 1e3:8.2f} ms")
    print(f"  gradient step, compiled, {train_threads} thread(s): {train[True] * 1e3:8.2f} ms "
          f"({train[False] / train[True]:.2f}x)")
    print(f"  projected hours    baseline (K=1, 1 process, eager)   now (K={args.num_envs}, "
          f"{args.workers} worker(s), compiled training)")
    for part in ("planning", "simulation", "training"):
        print(f"    {part:<12} {base[part]:12.1f} {new[part]:28.1f}")
    total_base, total_new = sum(base.values()), sum(new.values())
    print(f"    {'total':<12} {total_base:12.1f} {total_new:28.1f}   "
          f"ratio {total_new / total_base:.2f} (target <= 0.33)")


if __name__ == "__main__":
    main()
