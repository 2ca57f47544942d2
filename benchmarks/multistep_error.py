"""Multi-step prediction error of GNN vs MLP ensembles on PLAYGROUND (a report, not a test).

Both ensembles are trained on the same PLAYGROUND transitions from a directed
random policy that pushes objects (docs/method.md, "Held-out model-test data": pick a random object,
drive to it with a random offset of +-0.15, push it for 10-50 steps, give up
after a patience of 40 steps). Then each predicts open loop, under the real
actions, from the start of every 50-step window of held-out rollouts (env
seed 10, as the original evaluation set), and the script prints the
cumulative error over the horizon (supplementary §D): the squared error of the
ensemble-mean prediction (each member rolls out its own trajectory; their mean
is compared at each step), summed over the 50 steps and over the state dims,
averaged over windows, in raw units, for the agent dims, the object dims and
all dims, next to the "predict no change" baseline. ``--prediction`` picks
another reading (``fed_back_mean``, ``per_member``).

Deviation for a short budget: both models train with lr 1e-3 (paper: 1e-4)
for the same number of epochs on a fixed data set, instead of 25 epochs per
free-play iteration over 250 iterations.

    python benchmarks/multistep_error.py --train-episodes 50 --epochs 40
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import set_threads  # noqa: E402

from ceeus_torchrl.keys import OBJECTS_OBS  # noqa: E402
from ceeus_torchrl.metrics import (  # noqa: E402
    PARTS,
    directed_random_episodes,
    error_table,
    multistep_prediction_error,
)
from ceeus_torchrl.models import EnsembleTrainer, GNNEnsemble, MLPEnsemble  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--train-episodes", type=int, default=50)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--horizon", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--prediction", default="ensemble_mean",
                        choices=("ensemble_mean", "fed_back_mean", "per_member"))
    args = parser.parse_args(argv)
    set_threads(args.threads)
    torch.manual_seed(args.seed)

    t0 = time.perf_counter()
    train = directed_random_episodes(args.train_episodes, seed=args.seed)
    held = directed_random_episodes(args.eval_episodes, seed=10)
    moved = (
        ((train[("next", *OBJECTS_OBS)] - train[OBJECTS_OBS])[..., :3].abs() > 1e-3)
        .any(-1)
        .float()
        .mean()
    )
    print(
        f"data: {train.numel()} train / {held.numel()} held-out transitions "
        f"({time.perf_counter() - t0:.0f} s); object-moved fraction {moved:.3f}"
    )
    flat_train, flat_held = train.reshape(-1), held.reshape(-1)
    models = {
        "GNN (w 64)": (GNNEnsemble.preset("playground"), 125),
        "MLP (3x128)": (MLPEnsemble.preset("playground", num_objects=4), 128),
    }
    rows = {}
    for name, (model, batch) in models.items():
        t1 = time.perf_counter()
        trainer = EnsembleTrainer(
            model,
            lr=args.lr,
            weight_decay=5e-5,
            batch_size=batch,
            epochs=args.epochs,
            seed=args.seed,
        )
        res = trainer.fit(flat_train, held_out=flat_held)
        train_s = time.perf_counter() - t1
        errs = multistep_prediction_error(model, held, args.horizon, prediction=args.prediction)
        rows[name] = errs
        print(
            f"{name}: trained {res.num_steps} steps in {train_s:.0f} s; one-step held-out loss "
            f"(normalised) {res.held_out_loss.mean():.4f} (members {[round(x, 4) for x in res.held_out_loss.tolist()]})"
        )
    print(
        f"\ncumulative {args.horizon}-step squared error over {next(iter(rows.values())).windows} "
        f"held-out windows ({args.eval_episodes} rollouts), {args.prediction}, raw units:"
    )
    print(error_table(rows), end="")
    g, m = rows["GNN (w 64)"].cumulative, rows["MLP (3x128)"].cumulative
    print("MLP / GNN ratio: " + ", ".join(f"{k} {m[k] / g[k]:.2f}" for k in PARTS))
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
