"""Single-env simulation speed: raw MuJoCo stepping vs. the TorchRL env API.

Run ``python benchmarks/bench_envs.py`` (options: ``--steps``, ``--repeats``,
``--envs playground ...``). For each environment it prints env steps per
second for

* ``raw mj_step``: ``mujoco.mj_step(model, data, nstep=20)`` on the env's own
  model, with the control written first (the physics floor);
* ``env hooks``: the env's numpy hooks ``_simulate`` + ``_observation``
  (physics plus observation assembly, no TensorDict);
* ``env.step``: ``EnvBase.step`` on a reused TensorDict, then ``step_mdp``-style
  re-use of ``td["next"]`` (what a hand-written loop costs);
* ``env.rollout``: ``EnvBase.rollout`` with a fixed-action policy, stacking
  included (what collectors and tests use);

and the slowdown of each relative to the raw rate, so the TensorDict overhead
is visible. Each figure is the best of ``--repeats`` runs after one warm-up run, on one
thread; every run restarts from the same seeded layout.

To add an environment, write ``bench_<name>(steps) -> dict[str, float]``
returning steps/s per mode (same keys as :func:`bench_playground`) and register
it in :data:`BENCHMARKS`.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import mujoco
import numpy as np
import torch
from tensordict import TensorDict

from ceeus_torchrl.envs import PlaygroundEnv


def _rate(fn: Callable[[], None], steps: int, repeats: int) -> float:
    """Best steps/s over ``repeats`` runs of ``fn`` (which performs ``steps`` steps)."""
    fn()  # warm-up (first-call caches in TorchRL / tensordict)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return steps / best


def bench_mujoco_env(
    env, steps: int, repeats: int, raw_ctrl: Callable[[np.ndarray], np.ndarray] | None = None
) -> dict[str, float]:
    """Steps/s of one ``ObjectCentricMujocoEnv`` in the four modes of the module doc.

    ``raw_ctrl`` maps an action to the ``ctrl`` vector of the ``raw mj_step``
    mode (default: the action's first ``nu`` entries).
    """
    if raw_ctrl is None:
        def raw_ctrl(a: np.ndarray) -> np.ndarray:
            return a[: env.model.nu]  # CONSTRUCTION: fingers only, mocap held

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, size=(steps, env.action_dim))
    actions_t = torch.as_tensor(actions, dtype=torch.float32)
    model, data = env.model, env.data
    n_substeps = env.n_substeps

    def raw() -> None:
        env.set_seed(0)  # same initial layout (and contacts) in every mode
        env.reset()
        for a in actions:
            data.ctrl[:] = raw_ctrl(a)
            mujoco.mj_step(model, data, nstep=n_substeps)

    def hooks() -> None:
        env.set_seed(0)  # same initial layout (and contacts) in every mode
        env.reset()
        for a in actions:
            env._simulate(a)
            env._observation()

    def step() -> None:
        env.set_seed(0)
        td = env.reset()
        for a in actions_t:
            td.set("action", a)
            td = env.step(td)["next"]

    class _Replay:
        """A policy that plays the pre-drawn actions in order."""

        def __init__(self) -> None:
            self.t = 0

        def __call__(self, td: TensorDict) -> TensorDict:
            td.set("action", actions_t[self.t % steps])
            self.t += 1
            return td

    def rollout() -> None:
        env.set_seed(0)
        env.rollout(steps, policy=_Replay(), break_when_any_done=False)

    return {
        "raw mj_step": _rate(raw, steps, repeats),
        "env hooks": _rate(hooks, steps, repeats),
        "env.step": _rate(step, steps, repeats),
        "env.rollout": _rate(rollout, steps, repeats),
    }


def bench_playground(steps: int, repeats: int) -> dict[str, float]:
    """PLAYGROUND with the free-play objects (4) and the push task (reward + success per step)."""
    results = {}
    for label, kwargs in (
        ("free_play, 4 objects", {"task": "free_play"}),
        ("push, 4 objects", {"task": "push"}),
        (
            "push, 6 objects",
            {
                "task": "push",
                "objects": ("cube", "cube_light") + ("cylinder", "pyramid") * 2,
            },
        ),
    ):
        env = PlaygroundEnv(seed=0, max_episode_steps=steps + 1, **kwargs)
        for mode, rate in bench_mujoco_env(env, steps, repeats).items():
            results[f"{label} | {mode}"] = rate
        env.close()
    return results


def bench_construction(steps: int, repeats: int) -> dict[str, float]:
    """CONSTRUCTION (Fetch, plane table) with 4 and 6 blocks; stacking scores every step.

    In the ``raw mj_step`` mode only the finger controls are written (the mocap
    stays put); the other modes run the full 4-D mocap action.
    """
    from ceeus_torchrl.envs import ConstructionEnv

    results = {}
    for label, kwargs in (
        ("free_play, 4 blocks", {"num_blocks": 4, "task": "free_play"}),
        ("stack, 4 blocks", {"num_blocks": 4, "task": "stack"}),
        ("free_play, 6 blocks", {"num_blocks": 6, "task": "free_play"}),
        ("stack, 6 blocks", {"num_blocks": 6, "task": "stack"}),
        ("stack, 6 blocks, simple gripper", {"num_blocks": 6, "task": "stack", "backend": "simple"}),
    ):
        env = ConstructionEnv(seed=0, max_episode_steps=steps + 1, **kwargs)
        for mode, rate in bench_mujoco_env(env, steps, repeats).items():
            results[f"{label} | {mode}"] = rate
        env.close()
    return results


def bench_robodesk(steps: int, repeats: int) -> dict[str, float]:
    """ROBODESK (Franka at the desk, eight entities), free play and a task.

    In the ``raw mj_step`` mode only the finger controls are written (the
    mocap stays put, the arm's controls at 0); the other modes run the 8-D action.
    """
    from ceeus_torchrl.envs import RoboDeskEnv

    results = {}
    for label, task in (("free_play", "free_play"), ("open_drawer", "open_drawer")):
        env = RoboDeskEnv(task=task, seed=0, max_episode_steps=steps + 1)

        def fingers(a: np.ndarray, env: RoboDeskEnv = env) -> np.ndarray:
            ctrl = np.zeros(env.model.nu)
            ctrl[env._finger_ctrl] = np.clip(a[7], env._grip_low, env._grip_high)
            return ctrl

        for mode, rate in bench_mujoco_env(env, steps, repeats, raw_ctrl=fingers).items():
            results[f"{label} | {mode}"] = rate
        env.close()
    return results


BENCHMARKS: dict[str, Callable[[int, int], dict[str, float]]] = {
    "playground": bench_playground,
    "construction": bench_construction,
    "robodesk": bench_robodesk,
}
"""Benchmark functions by env name; each returns ``{label | mode: steps/s}``."""


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="env steps per run")
    parser.add_argument(
        "--repeats", type=int, default=3, help="runs per figure (best kept)"
    )
    parser.add_argument(
        "--envs", nargs="+", default=list(BENCHMARKS), choices=list(BENCHMARKS)
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(
        f"mujoco {mujoco.__version__}, torch {torch.__version__}, 1 thread, "
        f"{args.steps} steps x best of {args.repeats}"
    )
    for name in args.envs:
        results = BENCHMARKS[name](args.steps, args.repeats)
        print(f"\n== {name} ==")
        print(
            f"{'setting | mode':<46}{'env steps/s':>12}{'mj_step/s':>12}{'vs raw':>8}"
        )
        raw = None
        for label, rate in results.items():
            if label.endswith("raw mj_step"):
                raw = rate
            ratio = f"{raw / rate:6.1f}x" if raw else ""
            print(f"{label:<46}{rate:>12.0f}{rate * 20:>12.0f}{ratio:>8}")


if __name__ == "__main__":
    main()
