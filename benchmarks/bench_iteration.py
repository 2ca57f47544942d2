"""Cost of one CEE-US free-play iteration at the paper's settings, by part.

An iteration collects 2000 real steps (one iCEM planning call through the GNN
ensemble and one simulator step each) and then trains the ensemble on all data
so far with the library's training preset (``training_preset(env, "gnn")``:
epochs, batch size, optimiser settings and normaliser mode), so iteration k
(0-based) takes ``epochs * ceil(2000 (k + 1) / batch_size)`` gradient steps
per member. This script times planning calls and env steps in the real
control loop, and gradient steps on real transitions, and scales them to
whole iterations. Nothing here is a speed claim against a baseline; the
planner and world-model benchmarks do that.

    python benchmarks/bench_iteration.py --env playground --threads 1
    python benchmarks/bench_iteration.py --env construction --threads 2 --calls 10
    python benchmarks/bench_iteration.py --env construction --compile   # planner.compile=true
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch
from _common import set_threads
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=sorted(ITERATIONS), default="playground")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--calls", type=int, default=20, help="planning calls to time")
    parser.add_argument(
        "--compile", action="store_true", help="compile the planner's imagined step"
    )
    args = parser.parse_args()
    threads = set_threads(args.threads)
    preset = training_preset(args.env, "gnn")

    base = PlaygroundEnv(seed=0) if args.env == "playground" else ConstructionEnv(seed=0)
    env = TransformedEnv(base, InitTracker())
    model = GNNEnsemble.preset(args.env)
    model_env = ObjectCentricModelEnv.from_env(
        env, WorldModelWrapper(model, EnsembleDisagreementReward())
    )
    planner = ICEMPlanner(
        model_env,
        get_task(args.env, "free_play").planner_config(),
        seed=0,
        compile=args.compile,
    )

    # Control loop: plan, then step the simulator, as the collector does.
    td = env.reset()
    plan_times, sim_times, transitions = [], [], []
    for _ in range(args.calls + 2):
        t0 = time.perf_counter()
        td = planner(td)
        t1 = time.perf_counter()
        td = env.step(td)
        t2 = time.perf_counter()
        plan_times.append(t1 - t0)
        sim_times.append(t2 - t1)
        transitions.append(td.clone())
        td = env.step_mdp(td)
    plan = statistics.median(plan_times[2:])  # the first calls warm up
    sim = statistics.median(sim_times[2:])

    # Training: gradient steps on real transitions (repeated to a full batch).
    data = torch.stack(transitions)
    data = data[torch.arange(STEPS_PER_ITERATION) % len(data)]
    trainer = EnsembleTrainer.preset(model, args.env, epochs=1)
    trainer.fit(data)  # warm-up, allocates the optimiser state
    t0 = time.perf_counter()
    result = trainer.fit(data, update_normalizers=False)
    step = (time.perf_counter() - t0) / result.num_steps

    def steps_of(k: int) -> int:
        return gradient_steps(k, preset.epochs, preset.batch_size)

    last = ITERATIONS[args.env] - 1
    total_train = sum(steps_of(k) for k in range(last + 1)) * step
    print(
        f"CEE-US free play, {args.env}, paper settings, torch threads = {threads}, "
        f"planner compile = {args.compile}"
    )
    print(f"  planning call (P 128, H 30, 3 iterations, E 5): {plan * 1e3:8.1f} ms (median)")
    print(f"  simulator step (env.step):                      {sim * 1e3:8.2f} ms (median)")
    label = f"gradient step (batch {preset.batch_size} x {model.ensemble_size} members):"
    print(f"  {label:48s}{step * 1e3:8.2f} ms")
    print(
        f"  training preset: {preset.epochs} epochs, lr {preset.lr:g}, weight decay "
        f"{preset.weight_decay:g}, normaliser {trainer.normalizer_mode}"
    )
    print("  per iteration of 2000 steps:")
    print(f"    planning    {STEPS_PER_ITERATION * plan / 60:8.1f} min")
    print(f"    simulation  {STEPS_PER_ITERATION * sim / 60:8.2f} min")
    for k in (0, last // 2, last):
        print(f"    training, iteration {k:3d}: {steps_of(k) * step / 60:8.1f} min "
              f"({steps_of(k)} gradient steps)")
    total_plan = ITERATIONS[args.env] * STEPS_PER_ITERATION * (plan + sim)
    print(f"  whole run ({last + 1} iterations): collection {total_plan / 3600:.1f} h, "
          f"training {total_train / 3600:.1f} h")


if __name__ == "__main__":
    main()
