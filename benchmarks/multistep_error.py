"""Multi-step prediction error of GNN vs MLP ensembles on PLAYGROUND (a report, not a test).

Both ensembles are trained on the same PLAYGROUND transitions from a directed
random policy that pushes objects (environments.md §1.7: pick a random object,
drive to it with a random offset of +-0.15, push it for 10-50 steps, give up
after a patience of 40 steps). Then each predicts open loop, under the real
actions, from the start of every 50-step window of held-out rollouts (env
seed 10, as the original evaluation set), and the script prints the
cumulative error over the horizon (sum over the 50 steps of the per-step
error, averaged over windows and members), next to the "predict no change"
baseline:

* ``state MSE``: mean squared error over all dynamic dims (agent 4 + 4 objects x 6), raw units;
* ``obj pos``: mean over objects of the L2 error of the object (x, y);
* ``agent pos``: L2 error of the agent (x, y).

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

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import set_threads  # noqa: E402

from ceeus_torchrl.envs import PlaygroundEnv  # noqa: E402
from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC  # noqa: E402
from ceeus_torchrl.models import EnsembleTrainer, GNNEnsemble, MLPEnsemble  # noqa: E402


class DirectedRandomPolicy:
    """Drives to a random object (random offset +-0.15), then pushes it for 10-50 steps.

    Args:
        rng: numpy generator.
        gain: proportional gain from position error to action.
        contact: agent-object distance at which pushing starts.
        patience: approach steps before switching to another object.
        noise: std of the Gaussian action noise.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        gain: float = 4.0,
        contact: float = 0.3,
        patience: int = 40,
        noise: float = 0.2,
    ) -> None:
        self.rng, self.gain, self.contact, self.patience, self.noise = (
            rng,
            gain,
            contact,
            patience,
            noise,
        )
        self.target = -1

    def reset(self, num_objects: int) -> None:
        self.num_objects = num_objects
        self._new_target()

    def _new_target(self) -> None:
        self.target = int(self.rng.integers(self.num_objects))
        self.offset = self.rng.uniform(-0.15, 0.15, size=2)
        self.phase, self.count = "approach", 0

    def __call__(self, agent: np.ndarray, objects: np.ndarray) -> np.ndarray:
        pos, obj = agent[:2], objects[self.target, :2]
        if self.phase == "approach":
            self.count += 1
            if np.linalg.norm(obj - pos) < self.contact:
                self.phase, self.count = "push", int(self.rng.integers(10, 51))
            elif self.count > self.patience:
                self._new_target()
                obj = objects[self.target, :2]
        if self.phase == "approach":
            direction = obj + self.offset - pos
        else:
            direction = obj - pos
            direction = direction / max(np.linalg.norm(direction), 1e-6) * 0.5
            self.count -= 1
            if self.count <= 0:
                self._new_target()
        action = self.gain * direction + self.noise * self.rng.standard_normal(2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def collect(episodes: int, seed: int) -> TensorDict:
    """``episodes`` x 200 transitions in the collector layout, batch ``[episodes, 200]``."""
    env = PlaygroundEnv(seed=seed)
    policy = DirectedRandomPolicy(np.random.default_rng(seed))
    out = []
    for _ in range(episodes):
        td = env.reset()
        policy.reset(env.num_objects)
        steps = []
        for _ in range(env.max_episode_steps):
            a = policy(td[AGENT_OBS].numpy(), td[OBJECTS_OBS].numpy())
            td.set(ACTION, torch.from_numpy(a))
            td = env.step(td)
            steps.append(
                td.select(
                    AGENT_OBS,
                    OBJECTS_OBS,
                    OBJECTS_STATIC,
                    ACTION,
                    ("next", *AGENT_OBS),
                    ("next", *OBJECTS_OBS),
                )
            )
            td = step_mdp(td)
        out.append(torch.stack(steps))
    return torch.stack(out)


@torch.no_grad()
def multistep_errors(model, data: TensorDict, horizon: int) -> dict[str, float]:
    """Cumulative open-loop errors over ``horizon`` steps from every window start."""
    net = model.module
    ep, t_len = data.batch_size
    starts = list(range(0, t_len - horizon + 1, horizon))
    agent0 = torch.cat([data[AGENT_OBS][:, s] for s in starts])  # [W, 4]
    obj0 = torch.cat([data[OBJECTS_OBS][:, s] for s in starts])  # [W, N, 6]
    static = torch.cat([data[OBJECTS_STATIC][:, s] for s in starts])
    actions = torch.cat([data[ACTION][:, s : s + horizon] for s in starts])  # [W, H, 2]
    true_agent = torch.cat(
        [data[("next", *AGENT_OBS)][:, s : s + horizon] for s in starts]
    )
    true_obj = torch.cat(
        [data[("next", *OBJECTS_OBS)][:, s : s + horizon] for s in starts]
    )
    e = net.ensemble_size
    agent = agent0.unsqueeze(1).expand(-1, e, -1)
    objects = obj0.unsqueeze(1).expand(-1, e, -1, -1)
    totals = {"state MSE": 0.0, "obj pos": 0.0, "agent pos": 0.0}
    base = {"state MSE": 0.0, "obj pos": 0.0, "agent pos": 0.0}
    for t in range(horizon):
        agent, objects = net(agent, objects, static, actions[:, t])
        ta, to = true_agent[:, t].unsqueeze(1), true_obj[:, t].unsqueeze(1)
        for store, (pa, po) in (
            (totals, (agent, objects)),
            (base, (agent0.unsqueeze(1), obj0.unsqueeze(1))),
        ):
            sq = torch.cat([(pa - ta).square(), (po - to).square().flatten(-2)], -1)
            store["state MSE"] += sq.mean().item()
            store["obj pos"] += (po[..., :2] - to[..., :2]).norm(dim=-1).mean().item()
            store["agent pos"] += (pa[..., :2] - ta[..., :2]).norm(dim=-1).mean().item()
    return {
        **totals,
        **{f"no-change {k}": v for k, v in base.items()},
        "windows": float(agent0.shape[0]),
    }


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
    args = parser.parse_args(argv)
    set_threads(args.threads)
    torch.manual_seed(args.seed)

    t0 = time.perf_counter()
    train = collect(args.train_episodes, seed=args.seed)
    held = collect(args.eval_episodes, seed=10)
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
        errs = multistep_errors(model, held, args.horizon)
        rows[name] = errs
        print(
            f"{name}: trained {res.num_steps} steps in {train_s:.0f} s; one-step held-out loss "
            f"(normalised) {res.held_out_loss.mean():.4f} (members {[round(x, 4) for x in res.held_out_loss.tolist()]})"
        )
    keys = ["state MSE", "obj pos", "agent pos"]
    print(
        f"\ncumulative {args.horizon}-step error over {int(next(iter(rows.values()))['windows'])} held-out windows "
        f"({args.eval_episodes} rollouts), mean over members:"
    )
    print(f"{'model':16s}" + "".join(f"{k:>14s}" for k in keys))
    for name, errs in rows.items():
        print(f"{name:16s}" + "".join(f"{errs[k]:14.4f}" for k in keys))
    any_row = next(iter(rows.values()))
    print(
        f"{'no change':16s}"
        + "".join(f"{any_row['no-change ' + k]:14.4f}" for k in keys)
    )
    g, m = rows["GNN (w 64)"], rows["MLP (3x128)"]
    print("MLP / GNN ratio: " + ", ".join(f"{k} {m[k] / g[k]:.2f}" for k in keys))
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
