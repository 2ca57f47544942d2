"""One iCEM planning call at the CEE-US free-play settings, side by side.

Run ``python benchmarks/bench_planner.py`` (options: ``--threads``,
``--repeats``, ``--settings construction playground``, ``--no-compile``,
``--json PATH``, and the studies ``--num-envs K ...``, ``--threads-study``). For each setting (CONSTRUCTION: P 128, H 30, 3 iterations,
E 5, 4 blocks, GNN width 128; PLAYGROUND: same with 4 objects, width 64 and
static features) it builds one :class:`~ceeus_torchrl.envs.ObjectCentricModelEnv`
over a :class:`~ceeus_torchrl.models.GNNEnsemble` with the ensemble
disagreement reward, and times one planning call of

* ``icem compiled``: :class:`~ceeus_torchrl.planners.ICEMPlanner`, tensor fast
  path, ``compile=True`` (one imagined step compiled; the first, compiling
  call is excluded from the timings and reported);
* ``icem compiled bf16``: ``icem compiled`` with ``matmul_dtype="bfloat16"``
  (the model's hidden GEMMs in bfloat16; not the paper's precision; skip
  with ``--no-bf16``);
* ``icem eager``: the same, ``compile=False``;
* ``icem env.rollout``: the same planner on a model env without the fast
  path (:class:`_RolloutOnlyModelEnv`), so it plans through TorchRL's ``env.rollout``;
* ``torchrl CEMPlanner``: TorchRL's ``CEMPlanner`` on the same env and budget
  (P 128, H 30, 3 iterations, top-k 10);
* ``icem scatter-GNN``: the eager fast-path planner with the original's
  gather/scatter edge-list GNN (imported from ``bench_world_models.py`` when it
  provides one; skipped otherwise);
* ``simulator as model`` (with ``--ground-truth``): the same planner and budget
  on a :class:`~ceeus_torchrl.envs.GroundTruthModelEnv`, the env's own MuJoCo
  physics stepping every candidate (from a real reset of PLAYGROUND push /
  CONSTRUCTION pick & place with 4 objects, on ``--threads`` simulators);

as the median (and minimum) over ``--repeats`` calls, interleaved round-robin in
shuffled order so that load from other processes hits all variants alike. It
prints the ratios of the fastest float32 iCEM against ``torchrl CEMPlanner``
(target >= 2x) and against the scatter GNN (target >= 5x), the same for
bfloat16, and the matmul FLOP/s achieved by each planner (FLOPs counted with
``torch.utils.flop_counter`` on one call) as a fraction of the measured fp32
``torch.mm`` peak at the same thread count (target >= 50 %).

Two studies replace the comparison when asked for:

* ``--num-envs 1 2 5 10``: the cost of one batched planning call for K envs
  (the free-play recipe's ``env.num_envs``; ``--no-compile`` for eager),
  per call and per env-step (per call / K), for each K, interleaved
  round-robin in the same process, with the ratio of the per-env-step costs
  of the smallest and the largest K.
* ``--threads-study``: one planning call (eager) at 1 and at 2 torch
  threads, alone and with a competing busy process (a subprocess spinning a
  1-thread matmul loop), medians and ratios.

Whether bfloat16 keeps the plans: from ``--agreement-states`` random states,
the float32 and bfloat16 planners plan with the same seed, and a second
float32 planner with another seed; every final plan (the elite mean) is then
scored by a float32 rollout of the model (its summed disagreement reward).
bfloat16 counts as equivalent when its plans score like the float32 ones,
i.e. their difference is within the seed-to-seed spread of float32 itself.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch.utils.flop_counter import FlopCounterMode
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.modules import CEMPlanner, WorldModelWrapper

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from _common import matmul_peak_gflops, set_threads  # noqa: E402

from ceeus_torchrl.envs import ObjectCentricModelEnv  # noqa: E402
from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS  # noqa: E402
from ceeus_torchrl.models import GNNEnsemble  # noqa: E402
from ceeus_torchrl.planners import ICEMPlanner  # noqa: E402
from ceeus_torchrl.rewards import EnsembleDisagreementReward  # noqa: E402
from ceeus_torchrl.tasks import get_task  # noqa: E402

SETTINGS: dict[str, dict[str, Any]] = {
    "construction": {
        "dims": {"agent_dim": 10, "object_dim": 12, "static_dim": 0, "action_dim": 4},
        "hidden": 128,
        "num_objects": 4,
        "env": "construction",
    },
    "playground": {
        "dims": {"agent_dim": 4, "object_dim": 6, "static_dim": 3, "action_dim": 2},
        "hidden": 64,
        "num_objects": 4,
        "env": "playground",
    },
}
BUDGET = {"planning_horizon": 30, "num_samples": 128, "num_elites": 10, "iterations": 3}
ENSEMBLE = 5


def _state_spec(setting: dict[str, Any]) -> Composite:
    dims, n = setting["dims"], setting["num_objects"]
    objects = {"observation": Unbounded((n, dims["object_dim"]))}
    if dims["static_dim"]:
        objects["static"] = Unbounded((n, dims["static_dim"]))
    return Composite(
        agent=Composite(observation=Unbounded((dims["agent_dim"],))),
        objects=Composite(objects, shape=(n,)),
    )


class _RolloutOnlyModelEnv(ObjectCentricModelEnv):
    """The model env without its tensor fast path: the planner falls back to ``env.rollout``."""

    imagine = None  # not an ImaginationEnv any more


def _model_env(
    transition: Any, setting: dict[str, Any], cls: type = ObjectCentricModelEnv
) -> ObjectCentricModelEnv:
    return cls(
        WorldModelWrapper(transition, EnsembleDisagreementReward()),
        state_spec=_state_spec(setting),
        action_spec=Bounded(-1.0, 1.0, (setting["dims"]["action_dim"],)),
        ensemble_size=ENSEMBLE,
    )


class _EdgeListTransition(torch.nn.Module):
    """Positional-tensor wrapper (the model env's) of ``bench_world_models.EdgeListGNN``.

    ``EdgeListGNN`` takes ``[B, E, ...]`` with a fixed number of graphs ``B``;
    the planner's imagined state is ``[Bf, P, E, ...]``, so the leading dims
    are flattened on the way in and restored on the way out.
    """

    def __init__(self, edge_list: Any) -> None:
        super().__init__()
        self.edge_list = edge_list
        self.ensemble_size = ENSEMBLE

    def forward(self, agent: torch.Tensor, objects: torch.Tensor, action: torch.Tensor):
        lead = agent.shape[:-2]
        g, x = self.edge_list(
            agent.reshape(-1, *agent.shape[-2:]),
            objects.reshape(-1, *objects.shape[-3:]),
            action.reshape(-1, action.shape[-1]),
        )
        return g.reshape(*lead, *g.shape[1:]), x.reshape(*lead, *x.shape[1:])


def _scatter_gnn(model: GNNEnsemble, setting: dict[str, Any]) -> Any | None:
    """The original gather/scatter formulation (bench_world_models.EdgeListGNN), same weights."""
    if setting["dims"]["static_dim"]:
        print(
            "  (scatter GNN skipped: bench_world_models.EdgeListGNN has no static features)"
        )
        return None
    try:
        from bench_world_models import EdgeListGNN  # noqa: PLC0415
    except Exception as exc:  # noqa: BLE001 - companion script of the world-model agent
        print(
            f"  (scatter GNN skipped: importing bench_world_models.EdgeListGNN failed: {exc!r})"
        )
        return None
    edge_list = EdgeListGNN(
        model, num_graphs=BUDGET["num_samples"], num_objects=setting["num_objects"]
    )
    return TensorDictModule(
        _EdgeListTransition(edge_list),
        in_keys=[AGENT_OBS, OBJECTS_OBS, ACTION],
        out_keys=[AGENT_OBS, OBJECTS_OBS],
    )


def _count_flops(call: Callable[[], Any]) -> float:
    counter = FlopCounterMode(display=False)
    with counter:
        call()
    return float(counter.get_total_flops())


def bench_setting(
    name: str,
    threads: int,
    repeats: int,
    use_compile: bool,
    bf16: bool = True,
    agreement_states: int = 8,
    seed: int = 0,
    ground_truth: bool = False,
) -> dict[str, Any]:
    setting = SETTINGS[name]
    torch.manual_seed(seed)
    model = GNNEnsemble(
        **setting["dims"], hidden=setting["hidden"], ensemble_size=ENSEMBLE
    )
    model.eval()
    env = _model_env(model, setting)
    real: TensorDict = _state_spec(setting).rand()
    config = get_task(setting["env"], "free_play").planner_config(**BUDGET)

    planners: dict[str, Callable[[], Any]] = {}
    icem_planners: dict[str, ICEMPlanner] = {}
    first_call: dict[str, float] = {}

    def add_icem(label: str, env_: ObjectCentricModelEnv, **kw: Any) -> None:
        planner = icem_planners[label] = ICEMPlanner(env_, config, seed=seed, **kw)
        planners[label] = lambda: planner(real.clone())

    if use_compile:
        add_icem("icem compiled", env, compile=True)
        if bf16:
            add_icem("icem compiled bf16", env, compile=True, matmul_dtype="bfloat16")
    add_icem("icem eager", env, compile=False)
    add_icem("icem env.rollout", _model_env(model, setting, _RolloutOnlyModelEnv), compile=False)
    cem = CEMPlanner(
        env, BUDGET["planning_horizon"], BUDGET["iterations"], BUDGET["num_samples"], 10
    )
    planners["torchrl CEMPlanner"] = lambda: cem(real.clone())
    scatter = _scatter_gnn(model, setting)
    if scatter is not None:
        add_icem("icem scatter-GNN", _model_env(scatter, setting), compile=False)
    if ground_truth:
        planners["simulator as model"] = _ground_truth_call(setting, config, seed, threads)

    first_action: dict[str, torch.Tensor] = {}
    for label, call in planners.items():  # warm-up (and compile)
        t0 = time.perf_counter()
        first_action[label] = call()["action"]
        first_call[label] = time.perf_counter() - t0
    times: dict[str, list[float]] = {label: [] for label in planners}
    order = list(planners)
    rng = random.Random(seed)
    peaks: dict[torch.dtype, list[float]] = {torch.float32: [], torch.bfloat16: []}
    for _ in range(repeats):
        rng.shuffle(order)
        for label in order:
            t0 = time.perf_counter()
            planners[label]()
            times[label].append(time.perf_counter() - t0)
        # The peak is probed in every round too, so that it sees the same load.
        for dtype, samples in peaks.items():
            samples.append(matmul_peak_gflops(dtype=dtype, repeats=3)[1] * 1e9)

    flops = _count_flops(planners["icem eager"])
    peak, bf16_peak = max(peaks[torch.float32]), max(peaks[torch.bfloat16])
    peak_source = (
        f"best torch.mm n=1024 over {repeats} rounds interleaved with the planners, "
        f"{threads} thread(s)"
    )
    result: dict[str, Any] = {
        "setting": name,
        "threads": threads,
        "repeats": repeats,
        "budget": {
            **BUDGET,
            "ensemble": ENSEMBLE,
            "objects": setting["num_objects"],
            "hidden": setting["hidden"],
        },
        "median_s": {k: statistics.median(v) for k, v in times.items()},
        "min_s": {k: min(v) for k, v in times.items()},
        "first_call_s": first_call,
        "matmul_gflop_per_call": flops / 1e9,
        "peak_gflops": peak / 1e9,
        "peak_source": peak_source,
        "bf16_peak_gflops": bf16_peak / 1e9,
    }
    result["first_action_max_abs_diff_vs_eager"] = {
        k: float((v - first_action["icem eager"]).abs().max())
        for k, v in first_action.items()
        if k.startswith("icem")
    }
    med = result["median_s"]
    icems = [
        k
        for k in med
        if k.startswith("icem")
        and not any(w in k for w in ("scatter", "env.rollout", "bf16"))
    ]
    best = min(icems, key=med.__getitem__)
    result["fastest_icem"] = best
    result["speedup_vs_cem"] = med["torchrl CEMPlanner"] / med[best]
    result["speedup_eager_vs_cem"] = med["torchrl CEMPlanner"] / med["icem eager"]
    if "icem scatter-GNN" in med:
        result["speedup_vs_scatter"] = med["icem scatter-GNN"] / med[best]
    if "icem compiled bf16" in med:
        bf = med["icem compiled bf16"]
        result["bf16_speedup_vs_cem"] = med["torchrl CEMPlanner"] / bf
        result["bf16_speedup_vs_fp32"] = med[best] / bf
        if "icem scatter-GNN" in med:
            result["bf16_speedup_vs_scatter"] = med["icem scatter-GNN"] / bf
        result["bf16_fraction_of_bf16_peak"] = flops / bf / bf16_peak
        if agreement_states > 0:
            result["bf16_agreement"] = _plan_agreement(
                env,
                icem_planners["icem compiled"],
                icem_planners["icem compiled bf16"],
                setting,
                agreement_states,
            )
    result["achieved_gflops"] = {
        k: flops / v / 1e9
        for k, v in med.items()
        if k.startswith("icem") and "scatter" not in k
    }
    result["fraction_of_peak"] = {
        k: v * 1e9 / peak for k, v in result["achieved_gflops"].items()
    }
    return result


def _plan_score(
    env: ObjectCentricModelEnv, state: TensorDict, plan: torch.Tensor
) -> float:
    """Summed reward of ``plan`` ``[1, H, A]`` in a float32 rollout of the model."""
    with torch.no_grad():
        start = env.expand_state(state.unsqueeze(0))
        return float(env.imagine(start, plan).sum())


def _plan_agreement(
    env: ObjectCentricModelEnv,
    fp32: ICEMPlanner,
    bf16: ICEMPlanner,
    setting: dict[str, Any],
    states: int,
) -> dict[str, float]:
    """Scores of float32 and bfloat16 plans from the same states (module doc)."""
    scores: dict[str, list[float]] = {"fp32": [], "fp32 other seed": [], "bf16": []}
    action_diff = []
    for i in range(states):
        torch.manual_seed(1000 + i)
        state = _state_spec(setting).rand()
        plans = {}
        for label, planner, seed in (
            ("fp32", fp32, i),
            ("fp32 other seed", fp32, 10_000 + i),
            ("bf16", bf16, i),
        ):
            planner.set_seed(seed)
            planner.reset_plan()
            action = planner(state.clone())["action"]
            plans[label] = (action, planner.last_plan["elite_mean"].clone())
            scores[label].append(_plan_score(env, state, plans[label][1]))
        action_diff.append(float((plans["bf16"][0] - plans["fp32"][0]).abs().max()))
    fp32_scores = torch.tensor(scores["fp32"])
    out = {f"mean_score {k}": statistics.mean(v) for k, v in scores.items()}
    out["mean_abs_score_diff bf16 vs fp32"] = float(
        (torch.tensor(scores["bf16"]) - fp32_scores).abs().mean()
    )
    out["mean_abs_score_diff fp32 seed vs seed"] = float(
        (torch.tensor(scores["fp32 other seed"]) - fp32_scores).abs().mean()
    )
    out["median_first_action_max_abs_diff bf16 vs fp32"] = statistics.median(
        action_diff
    )
    out["states"] = states
    return out


GROUND_TRUTH_TASK = {"construction": "pick_and_place", "playground": "push"}
"""The goal task whose reward the simulator-as-model planner plans on (its cost is the physics)."""


def _ground_truth_call(setting: dict[str, Any], config: Any, seed: int,
                       threads: int) -> Callable[[], Any]:
    """One planning call with the env's own simulator as the model, from a real reset."""
    from ceeus_torchrl.envs import ConstructionEnv, GroundTruthModelEnv, PlaygroundEnv
    from ceeus_torchrl.rewards import TaskReward

    task, n = GROUND_TRUTH_TASK[setting["env"]], setting["num_objects"]
    if setting["env"] == "construction":
        env = ConstructionEnv(num_blocks=n, task=task, seed=seed, observe_sim_state=True)
    else:
        objects = get_task("playground", task).object_types(n)
        env = PlaygroundEnv(objects, task=task, seed=seed, observe_sim_state=True)
    model_env = GroundTruthModelEnv(env, TaskReward.from_env(env, member_mean=False),
                                    threads=threads)
    planner = ICEMPlanner(model_env, config, seed=seed, compile=False)
    start = env.reset()
    return lambda: planner(start.clone())


def _print(result: dict[str, Any]) -> None:
    b = result["budget"]
    print(
        f"\n== {result['setting']}: P {b['num_samples']}, H {b['planning_horizon']}, "
        f"{b['iterations']} iterations, E {b['ensemble']}, {b['objects']} objects, "
        f"hidden {b['hidden']}; {result['threads']} thread(s), {result['repeats']} repeats"
    )
    print(f"{'variant':<22}{'median ms':>12}{'min ms':>10}{'first ms':>11}")
    for label, med in sorted(result["median_s"].items(), key=lambda kv: kv[1]):
        print(
            f"{label:<22}{med * 1e3:>12.1f}{result['min_s'][label] * 1e3:>10.1f}"
            f"{result['first_call_s'][label] * 1e3:>11.1f}"
        )
    best = result["fastest_icem"]
    print(
        f"speed-up of {best} over torchrl CEMPlanner: {result['speedup_vs_cem']:.2f}x (target >= 2x)"
    )
    print(
        f"speed-up of icem eager over torchrl CEMPlanner: {result['speedup_eager_vs_cem']:.2f}x"
    )
    if "speedup_vs_scatter" in result:
        print(
            f"speed-up of {best} over the scatter GNN: {result['speedup_vs_scatter']:.2f}x (target >= 5x)"
        )
    if "bf16_speedup_vs_fp32" in result:
        scatter = result.get("bf16_speedup_vs_scatter")
        print(
            f"icem compiled bf16: {result['bf16_speedup_vs_fp32']:.2f}x over {best}, "
            f"{result['bf16_speedup_vs_cem']:.2f}x over torchrl CEMPlanner"
            + (f", {scatter:.2f}x over the scatter GNN" if scatter else "")
            + f"; {100 * result['bf16_fraction_of_bf16_peak']:.1f} % of the bf16 peak "
            f"({result['bf16_peak_gflops']:.0f} GFLOP/s)"
        )
    if "bf16_agreement" in result:
        agree = result["bf16_agreement"]
        print(
            f"bf16 plans vs fp32 over {agree['states']} states, scored by a float32 "
            "rollout (summed reward; higher is better):"
        )
        for k, v in agree.items():
            if k != "states":
                print(f"  {k:<48} {v:10.4f}")
    print(
        f"matmul work per call: {result['matmul_gflop_per_call']:.1f} GFLOP; fp32 peak "
        f"{result['peak_gflops']:.0f} GFLOP/s ({result['peak_source']})"
    )
    diffs = ", ".join(
        f"{k}: {v:.1e}" for k, v in result["first_action_max_abs_diff_vs_eager"].items()
    )
    print(f"first planned action, max |diff| vs icem eager (same seed): {diffs}")
    for label, g in result["achieved_gflops"].items():
        print(
            f"  {label:<20} {g:7.1f} GFLOP/s = {100 * result['fraction_of_peak'][label]:5.1f} % of peak (target >= 50 %)"
        )


def _setting_planner_parts(name: str, seed: int = 0) -> tuple[ObjectCentricModelEnv, Any, dict]:
    setting = SETTINGS[name]
    torch.manual_seed(seed)
    model = GNNEnsemble(**setting["dims"], hidden=setting["hidden"], ensemble_size=ENSEMBLE)
    model.eval()
    config = get_task(setting["env"], "free_play").planner_config(**BUDGET)
    return _model_env(model, setting), config, setting


def bench_num_envs(
    name: str, counts: list[int], repeats: int, use_compile: bool, seed: int = 0
) -> dict[str, Any]:
    """ms per batched planning call and per env-step for each K in ``counts`` (module doc)."""
    env, config, setting = _setting_planner_parts(name, seed)
    planners, states, first = {}, {}, {}
    for k in counts:
        planners[k] = ICEMPlanner(env, config, seed=seed, compile=use_compile)
        torch.manual_seed(seed + k)
        states[k] = _state_spec(setting).rand((k,))
        t0 = time.perf_counter()
        planners[k](states[k].clone())  # warm-up (and compile for this batch shape)
        first[k] = time.perf_counter() - t0
    times: dict[int, list[float]] = {k: [] for k in counts}
    order, rng = list(counts), random.Random(seed)
    for _ in range(repeats):
        rng.shuffle(order)
        for k in order:
            t0 = time.perf_counter()
            planners[k](states[k].clone())
            times[k].append(time.perf_counter() - t0)
    call = {k: statistics.median(v) for k, v in times.items()}
    per_env = {k: call[k] / k for k in counts}
    lo, hi = min(counts), max(counts)
    return {
        "setting": name, "threads": torch.get_num_threads(), "repeats": repeats,
        "compiled": use_compile, "median_call_s": call, "median_env_step_s": per_env,
        "first_call_s": first, f"ratio_env_step_K{lo}_over_K{hi}": per_env[lo] / per_env[hi],
    }


def _print_num_envs(result: dict[str, Any]) -> None:
    mode = "compiled" if result["compiled"] else "eager"
    print(f"\n== {result['setting']}: batched planning for K envs ({mode}, P {BUDGET['num_samples']}, "
          f"H {BUDGET['planning_horizon']}, {BUDGET['iterations']} iterations, E {ENSEMBLE}); "
          f"{result['threads']} thread(s), {result['repeats']} repeats")
    print(f"{'K':>4}{'ms per call':>14}{'ms per env-step':>18}{'first ms':>11}")
    for k, call in result["median_call_s"].items():
        print(f"{k:>4}{call * 1e3:>14.1f}{result['median_env_step_s'][k] * 1e3:>18.1f}"
              f"{result['first_call_s'][k] * 1e3:>11.1f}")
    for key, value in result.items():
        if key.startswith("ratio_env_step"):
            lo, hi = key.removeprefix("ratio_env_step_").split("_over_")
            print(f"per-env-step cost {lo} / {hi}: {value:.2f}x (issue target in PLAYGROUND: >= 1.5x)")


_BUSY = (
    "import torch\n"
    "torch.set_num_threads(1)\n"
    "a = torch.randn(512, 512)\n"
    "while True:\n"
    "    a = torch.tanh(a @ a)\n"
)


def bench_threads(name: str, repeats: int, seed: int = 0) -> dict[str, Any]:
    """One eager planning call at 1 and 2 threads, alone and next to a busy process."""
    import subprocess

    env, config, setting = _setting_planner_parts(name, seed)
    planner = ICEMPlanner(env, config, seed=seed, compile=False)
    state = _state_spec(setting).rand()
    planner(state.clone())
    previous = torch.get_num_threads()
    times: dict[str, list[float]] = {}

    def sample(label: str, threads: int) -> None:
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        planner(state.clone())
        times.setdefault(label, []).append(time.perf_counter() - t0)

    for load in ("alone", "busy"):
        busy = None
        if load == "busy":
            busy = subprocess.Popen([sys.executable, "-c", _BUSY])
            time.sleep(1.0)  # let it spin up
        try:
            for _ in range(repeats):
                for threads in (1, 2):
                    sample(f"{threads} thread(s), {load}", threads)
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
    torch.set_num_threads(previous)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "setting": name, "repeats": repeats, "median_s": med,
        "ratio_2_over_1_alone": med["2 thread(s), alone"] / med["1 thread(s), alone"],
        "ratio_2_over_1_busy": med["2 thread(s), busy"] / med["1 thread(s), busy"],
        "ratio_busy_over_alone_1": med["1 thread(s), busy"] / med["1 thread(s), alone"],
        "ratio_busy_over_alone_2": med["2 thread(s), busy"] / med["2 thread(s), alone"],
    }


def _print_threads(result: dict[str, Any]) -> None:
    print(f"\n== {result['setting']}: one eager planning call by thread count and load "
          f"({result['repeats']} repeats, a busy process = one 1-thread matmul loop)")
    for label, med in result["median_s"].items():
        print(f"  {label:<22}{med * 1e3:>10.1f} ms")
    for key in ("ratio_2_over_1_alone", "ratio_2_over_1_busy", "ratio_busy_over_alone_1",
                "ratio_busy_over_alone_2"):
        print(f"  {key:<26}{result[key]:>8.2f}x")


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--threads", type=int, default=1, help="torch.set_num_threads (default 1)"
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS)
    )
    parser.add_argument(
        "--no-compile", action="store_true", help="skip the compiled variant"
    )
    parser.add_argument(
        "--no-bf16", action="store_true", help="skip the bfloat16 variant"
    )
    parser.add_argument(
        "--agreement-states",
        type=int,
        default=8,
        help="states of the bf16-vs-fp32 plan comparison (0: skip)",
    )
    parser.add_argument(
        "--json", type=Path, default=None, help="also write the results here"
    )
    parser.add_argument(
        "--ground-truth", action="store_true",
        help="also time a call with the simulator itself as the model (seconds per call)",
    )
    parser.add_argument(
        "--num-envs", type=int, nargs="+", default=None, metavar="K",
        help="study: batched planning calls for these env counts (e.g. 1 2 5 10)",
    )
    parser.add_argument(
        "--threads-study", action="store_true",
        help="study: 1 vs 2 threads, alone and next to a busy process",
    )
    args = parser.parse_args(argv)
    set_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    results = []
    if args.num_envs or args.threads_study:
        for name in args.settings:
            if args.num_envs:
                results.append(bench_num_envs(name, sorted(set(args.num_envs)), args.repeats,
                                              not args.no_compile))
                _print_num_envs(results[-1])
            if args.threads_study:
                results.append(bench_threads(name, args.repeats))
                _print_threads(results[-1])
        if args.json is not None:
            args.json.write_text(json.dumps(results, indent=2, default=str))
        return results
    for name in args.settings:
        result = bench_setting(
            name,
            args.threads,
            args.repeats,
            not args.no_compile,
            not args.no_bf16,
            args.agreement_states,
            ground_truth=args.ground_truth,
        )
        _print(result)
        results.append(result)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
