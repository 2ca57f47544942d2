"""Gradient steps per second of the ensemble trainer: compiled against eager, side by side.

For each setting (the paper's GNN of the env, ``training_preset(env)``: width,
batch 125 x 5 members, Adam settings) and each thread count, two trainers
start from copies of the same model and seed: ``eager``
(``EnsembleTrainer(compile=False)``, the trainer as it was before the
compiled step) and ``compiled`` (``compile=True``: one compiled
forward/backward per step at static shapes, fused Adam). Both fit the same
2000 transitions (one free-play iteration; random values, which cost the
same as real ones) one epoch at a time, interleaved round-robin so that load
from other processes hits both alike, and the script prints the median
milliseconds per gradient step, the speed-up, the share of the measured
fp32 matmul peak (FLOPs counted on one step), and how far the two trainers'
losses drifted apart over all the steps taken.

    python benchmarks/bench_training.py                     # both envs, 1 and 2 threads
    python benchmarks/bench_training.py --settings playground --threads 1 --rounds 5
    python benchmarks/bench_training.py --device cuda       # on a GPU (CUDA graphs)
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from _common import matmul_peak_gflops, set_threads, sync
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC
from ceeus_torchrl.models import ENV_DIMS, EnsembleTrainer, GNNEnsemble
from ceeus_torchrl.tasks import get_task

TRANSITIONS = 2000


def random_transitions(env: str, num: int, device: torch.device) -> TensorDict:
    """``num`` transitions in the collector layout with the env's sizes and object count."""
    dims, n = ENV_DIMS[env], get_task(env, "free_play").num_objects
    g = torch.Generator().manual_seed(0)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g)

    data = {
        AGENT_OBS: rand(num, dims["agent_dim"]),
        OBJECTS_OBS: rand(num, n, dims["object_dim"]),
        ACTION: torch.rand(num, dims["action_dim"], generator=g) * 2 - 1,
        ("next", *AGENT_OBS): rand(num, dims["agent_dim"]),
        ("next", *OBJECTS_OBS): rand(num, n, dims["object_dim"]),
    }
    if dims["static_dim"]:
        data[OBJECTS_STATIC] = torch.rand(num, n, dims["static_dim"], generator=g)
    return TensorDict(data, [num]).to(device)


def step_flops(trainer: EnsembleTrainer, data: TensorDict) -> float:
    """FLOPs of one eager gradient step (forward and backward matmuls)."""
    model = copy.deepcopy(trainer.model)
    probe = EnsembleTrainer(model, compile=False, epochs=1, batch_size=trainer.batch_size,
                            normalizer_mode=trainer.normalizer_mode)
    counter = FlopCounterMode(display=False)
    with counter:
        probe.fit(data[: trainer.batch_size])
    return float(counter.get_total_flops())


def bench(env: str, threads: int, rounds: int, device: torch.device) -> dict[str, Any]:
    set_threads(threads)
    torch.manual_seed(0)
    model = GNNEnsemble.preset(env).to(device)
    data = random_transitions(env, TRANSITIONS, device)
    trainers = {
        "eager": EnsembleTrainer.preset(copy.deepcopy(model), env, epochs=1, seed=0,
                                        compile=False),
        "compiled": EnsembleTrainer.preset(copy.deepcopy(model), env, epochs=1, seed=0,
                                           compile=True),
    }
    first: dict[str, float] = {}
    losses: dict[str, list[torch.Tensor]] = {name: [] for name in trainers}
    for name, trainer in trainers.items():  # the first fit compiles
        t0 = time.perf_counter()
        losses[name].append(trainer.fit(data).train_loss)
        sync(device)
        first[name] = time.perf_counter() - t0
    times: dict[str, list[float]] = {name: [] for name in trainers}
    for r in range(rounds):
        order = list(trainers) if r % 2 == 0 else list(reversed(trainers))
        for name in order:
            t0 = time.perf_counter()
            result = trainers[name].fit(data, update_normalizers=False)
            sync(device)
            times[name].append((time.perf_counter() - t0) / result.num_steps)
            losses[name].append(result.train_loss)
    flops = step_flops(trainers["eager"], data)
    peak = matmul_peak_gflops(device=device)[1] * 1e9
    med = {name: statistics.median(v) for name, v in times.items()}
    eager, compiled = torch.stack(losses["eager"]), torch.stack(losses["compiled"])
    steps = trainers["eager"].total_steps
    return {
        "env": env,
        "threads": threads,
        "device": str(device),
        "compiled_state": trainers["compiled"].step_mode,
        "ms_per_step": {k: v * 1e3 for k, v in med.items()},
        "min_ms_per_step": {k: min(v) * 1e3 for k, v in times.items()},
        "first_fit_s": first,
        "speedup": med["eager"] / med["compiled"],
        "gflop_per_step": flops / 1e9,
        "fraction_of_peak": {k: flops / v / peak for k, v in med.items()},
        "peak_gflops": peak / 1e9,
        "steps_compared": steps,
        "max_rel_loss_diff": float(((compiled - eager) / eager).abs().max()),
    }


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", nargs="+", default=["playground", "construction"],
                        choices=sorted(ENV_DIMS))
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--rounds", type=int, default=5, help="timed epochs per trainer")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, device {device}, {TRANSITIONS} transitions, "
          "batch 125 x 5 members (the paper's GNN and training preset)")
    results = []
    for env in args.settings:
        for threads in args.threads:
            r = bench(env, threads, args.rounds, device)
            results.append(r)
            ms, mn = r["ms_per_step"], r["min_ms_per_step"]
            print(f"\n== {env}, {threads} thread(s): {r['gflop_per_step']:.2f} GFLOP per step, "
                  f"fp32 matmul peak {r['peak_gflops']:.0f} GFLOP/s")
            for name in ("eager", "compiled"):
                print(f"  {name:<9} {ms[name]:7.2f} ms/step (min {mn[name]:6.2f}) "
                      f"= {1e3 / ms[name]:6.1f} steps/s, "
                      f"{100 * r['fraction_of_peak'][name]:4.1f} % of peak, "
                      f"first fit {r['first_fit_s'][name]:.1f} s")
            print(f"  speed-up of compiled over eager: {r['speedup']:.2f}x (target >= 3x at "
                  f"1 thread); compiled state: {r['compiled_state']}")
            print(f"  losses after {r['steps_compared']} steps each: max relative "
                  f"difference {r['max_rel_loss_diff']:.1e}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
