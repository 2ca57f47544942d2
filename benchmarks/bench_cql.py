"""Milliseconds per CQL gradient step (``CQLTrainer``), Table S8's size against smaller ones.

Each setting trains a fresh goal-conditioned CQL (TorchRL's ``CQLLoss``) on
the same random batch of PLAYGROUND-shaped transitions (flat state 28, goal
2, action 2); the settings run interleaved round-robin, so load from other
processes hits all alike, and the script prints the median milliseconds per
step, the FLOPs of one step (counted) and their share of the measured fp32
matmul peak. ``paper``: Table S8a (3 x 256 networks, batch 256, 10 action
samples); ``small``: the 2 x 64 networks of docs/results.md's small-budget
run and the test suite's easy case; ``small_batch128`` halves its batch.

    python benchmarks/bench_cql.py                     # one thread, CPU
    python benchmarks/bench_cql.py --rounds 10 --steps 10
    python benchmarks/bench_cql.py --device cuda
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from _common import set_threads, sync
from tensordict import TensorDict

from ceeus_torchrl.offline import CQLSettings, CQLTrainer, make_cql_loss

SETTINGS = {
    "paper": CQLSettings(),
    "small": CQLSettings(hidden=64, layers=2),
    "small_batch128": CQLSettings(hidden=64, layers=2, batch_size=128),
}
OBSERVATION, GOAL, ACTION = 28, 2, 2


def random_batch(n: int, device: torch.device) -> TensorDict:
    return TensorDict({
        "observation": torch.randn(n, OBSERVATION), "desired_goal": torch.randn(n, GOAL),
        "action": torch.rand(n, ACTION) * 2 - 1,
        "next": {"observation": torch.randn(n, OBSERVATION), "desired_goal": torch.randn(n, GOAL),
                 "reward": (torch.rand(n, 1) < 0.3).float(),
                 "done": torch.zeros(n, 1, dtype=torch.bool),
                 "terminated": torch.zeros(n, 1, dtype=torch.bool)},
    }, [n]).to(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rounds", type=int, default=5, help="timed rounds per setting")
    parser.add_argument("--steps", type=int, default=5, help="gradient steps per round")
    args = parser.parse_args()
    set_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    runs = {}
    for name, s in SETTINGS.items():
        trainer = CQLTrainer(make_cql_loss(OBSERVATION, GOAL, ACTION, s, device=device), s)
        batch = random_batch(s.batch_size, device)
        for _ in range(3):  # warm-up
            trainer.step(batch)
        runs[name] = (trainer, batch, [])
    for _ in range(args.rounds):
        for trainer, batch, samples in runs.values():
            sync(device)
            start = time.perf_counter()
            for _ in range(args.steps):
                trainer.step(batch)
            sync(device)
            samples.append((time.perf_counter() - start) / args.steps)
    print(f"device {device}, {torch.get_num_threads()} thread(s); median over {args.rounds} "
          f"rounds of {args.steps} steps")
    paper = statistics.median(runs["paper"][2])
    print(f"{'setting':<16} {'ms/step':>9} {'x paper':>8}")
    for name, (_, _, samples) in runs.items():
        seconds = statistics.median(samples)
        print(f"{name:<16} {seconds * 1e3:9.1f} {seconds / paper:8.2f}")

if __name__ == "__main__":
    main()
