"""Projected hours of a paper-scale CEE-US free play, by part, now against the baseline.

An iteration collects 2000 real steps and then trains the ensemble on all data
so far with the library's training preset (``training_preset(env, "gnn")``),
so iteration k (0-based) takes ``epochs * ceil(2000 (k + 1) / batch_size)``
gradient steps per member; PLAYGROUND runs 250 iterations, CONSTRUCTION 300.
This script measures, in one process,

* planning: one iCEM call through the GNN ensemble (compiled imagined step)
  on a batch of ``K`` real states from ``K`` envs, i.e. ``env.num_envs=K``;
  its cost per env step is the call's time divided by ``K``;
* simulation: one ``env.step`` of a real env;
* training: gradient steps on real transitions, eager (the trainer before the
  compiled step) and compiled (``model.train.compile=true``);

and scales them to whole runs. It prints the projection of the baseline
(``K = 1``, eager training: the recipe as it was) and of the chosen
configuration, part by part, and their ratio.

    python benchmarks/bench_iteration.py --env playground --threads 1 --num-envs 10
    python benchmarks/bench_iteration.py --env construction --num-envs 10 --calls 6
    python benchmarks/bench_iteration.py --env construction --device cuda --num-envs 10
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import time

import torch
from _common import set_threads, sync
from tensordict import TensorDictBase
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.modules import WorldModelWrapper

from ceeus_torchrl.envs import ConstructionEnv, ObjectCentricModelEnv, PlaygroundEnv
from ceeus_torchrl.models import EnsembleTrainer, GNNEnsemble, training_preset
from ceeus_torchrl.planners import ICEMPlanner
from ceeus_torchrl.rewards import EnsembleDisagreementReward
from ceeus_torchrl.tasks import get_task

STEPS_PER_ITERATION = 2000
ITERATIONS = {"playground": 250, "construction": 300}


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
    cls = PlaygroundEnv if env == "playground" else ConstructionEnv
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=sorted(ITERATIONS), default="playground")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--num-envs", type=int, default=10, help="K: envs per planning call")
    parser.add_argument("--calls", type=int, default=10, help="planning calls to time")
    parser.add_argument("--rounds", type=int, default=3, help="training epochs to time")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    threads = set_threads(args.threads)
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
    data = torch.stack(transitions)
    data = data[torch.arange(STEPS_PER_ITERATION) % len(data)]
    train = {}
    for compiled in (False, True):
        trainer = EnsembleTrainer.preset(copy.deepcopy(model), args.env, epochs=1, seed=0,
                                         compile=compiled)
        train[compiled] = training_step(trainer, data, args.rounds)

    iterations, steps = ITERATIONS[args.env], total_gradient_steps(args.env)
    env_steps = iterations * STEPS_PER_ITERATION

    def hours(k: int, compiled: bool) -> dict[str, float]:
        return {
            "planning": env_steps * plan[k] / k / 3600,
            "simulation": env_steps * sim[k] / 3600,
            "training": steps * train[compiled] / 3600,
        }

    base, new = hours(1, False), hours(args.num_envs, True)
    print(f"CEE-US free play, {args.env}, paper settings ({iterations} iterations of "
          f"{STEPS_PER_ITERATION} steps, {steps / 1e6:.1f} M gradient steps of batch "
          f"{preset.batch_size} x {model.ensemble_size}); device {device}, torch threads "
          f"{threads}")
    for k in sorted(plan):
        print(f"  planning call, K = {k:2d} envs: {plan[k] * 1e3:8.1f} ms "
              f"= {plan[k] / k * 1e3:7.1f} ms per env step")
    print(f"  simulator step (env.step):  {sim[1] * 1e3:8.2f} ms")
    print(f"  gradient step, eager:       {train[False] * 1e3:8.2f} ms")
    print(f"  gradient step, compiled:    {train[True] * 1e3:8.2f} ms "
          f"({train[False] / train[True]:.2f}x)")
    print(f"  projected hours    baseline (K=1, eager training)   now (K={args.num_envs}, "
          "compiled training)")
    for part in ("planning", "simulation", "training"):
        print(f"    {part:<12} {base[part]:12.1f} {new[part]:28.1f}")
    total_base, total_new = sum(base.values()), sum(new.values())
    print(f"    {'total':<12} {total_base:12.1f} {total_new:28.1f}   "
          f"ratio {total_new / total_base:.2f} (target <= 0.33)")


if __name__ == "__main__":
    main()
