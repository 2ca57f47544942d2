"""Free-play collection: K envs per planning call, and scaled-out TorchRL collectors.

* ``env.num_envs=K``: one batched env of K independently seeded envs, one
  batched iCEM call per step; the data are those of K sequential episodes.
* ``collector=multisync|ray``: workers plan with their own seeds and with the
  trainer's weights AND normalisers of the current iteration.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "recipes"
from helpers import load_config, loopback_only, worker_specs_of  # noqa: E402
from schemas import free_play as free_play_schema  # noqa: E402  (the recipes' schemas)

from ceeus_torchrl import builders, collection, runs  # noqa: E402
from ceeus_torchrl.metrics import heldout_episodes, interaction_metrics  # noqa: E402

CPU = torch.device("cpu")
TINY = ("env=playground", "budget=smoke", "env.episode_length=4", "model.hidden=16",
        "planner.planning_horizon=3", "planner.num_samples=8", "planner.num_elites=2",
        "planner.iterations=1", "model.train.epochs=1", "heldout_episodes=1",
        "intrinsic_reward.space=normalized")


def _cfg(*overrides: str) -> free_play_schema.FreePlayConfig:
    return load_config("cee_us", *TINY, *overrides)


def _parts(cfg: free_play_schema.FreePlayConfig, num_envs: int):
    """The recipe's env, model, reward, planner and policy (as ``cee_us.py`` builds them)."""
    torch.manual_seed(cfg.seed)
    env = collection.make_collection_env(cfg.env.name, device=CPU, seed=cfg.seed, num_envs=num_envs,
                                         max_episode_steps=cfg.env.episode_length,
                                         **cfg.env.env_kwargs())
    model = builders.make_world_model(cfg.model, env)
    reward = builders.make_intrinsic_reward(cfg.intrinsic_reward, model, env)
    planner = builders.make_planner(cfg.planner, env, model, reward, seed=cfg.seed,
                                 compile=False, matmul_dtype="float32")
    return env, model, reward, planner, collection.PlanningPolicy(planner, model, reward)


def _first_observation(env) -> torch.Tensor:
    return env.reset()["objects", "observation"]


# --------------------------------------------------------------- K envs
def test_num_envs_must_divide_the_episodes_of_an_iteration():
    assert _cfg("env.episodes_per_iteration=4", "env.num_envs=2").env.num_envs == 2
    with pytest.raises(SystemExit, match=r"^config error: env.num_envs: .*divisor of "
                                         r"episodes_per_iteration \(4\), got 3$"):
        _cfg("env.episodes_per_iteration=4", "env.num_envs=3")
    with pytest.raises(SystemExit, match=r"^config error: collector.workers: .*got 3$"):
        _cfg("env.episodes_per_iteration=4", "collector=multisync", "collector.workers=3")
    with pytest.raises(SystemExit, match=r"^config error: collector.workers: .*collector=single"):
        _cfg("collector.workers=2")


def test_batched_envs_are_seeded_the_torchrl_way_distinct_and_deterministic():
    cfg = _cfg()
    env = collection.make_collection_env("playground", device=CPU, seed=7, num_envs=3,
                                         max_episode_steps=4, **cfg.env.env_kwargs())
    seeds = collection.env_seeds(env, 7, 3)
    assert seeds[0] == 7 and len(set(seeds)) == 3
    starts = _first_observation(env)
    # Env i starts like a one-env run seeded with TorchRL's i-th seed; env 0 like the K=1 run.
    for i, seed in enumerate(seeds):
        alone = collection.make_collection_env("playground", device=CPU, seed=seed, num_envs=1,
                                               max_episode_steps=4, **cfg.env.env_kwargs())
        assert torch.equal(starts[i], _first_observation(alone)), i
    assert not torch.equal(starts[0], starts[1]) and not torch.equal(starts[1], starts[2])
    again = collection.make_collection_env("playground", device=CPU, seed=7, num_envs=3,
                                           max_episode_steps=4, **cfg.env.env_kwargs())
    assert torch.equal(starts, _first_observation(again))


def test_batched_planner_gives_env_i_the_actions_of_a_planner_seeded_seed_plus_i():
    cfg = _cfg("planner.iterations=2")
    env, model, reward, planner, _ = _parts(cfg, num_envs=2)
    td = env.reset()
    alone = [builders.make_planner(cfg.planner, env, model, reward, seed=cfg.seed + i,
                                compile=False, matmul_dtype="float32") for i in range(2)]
    for _step in range(3):  # warm starts (the kept mean) included
        actions = planner(td.clone())["action"]
        for i in range(2):
            single = alone[i](td[i].clone())["action"]
            torch.testing.assert_close(actions[i], single, rtol=1e-5, atol=1e-5)
        td = env.step(td.set("action", actions))["next"]
    assert not torch.allclose(actions[0], actions[1])


@pytest.fixture(scope="module")
def k2_iteration():
    """One iteration of two episodes per env: K=2 envs, 4 episodes of 4 steps."""
    cfg = _cfg("env.episodes_per_iteration=4", "env.num_envs=2")
    env, model, reward, planner, policy = _parts(cfg, num_envs=2)
    collector = collection.make_collector(cfg.collector, env=env, policy=policy, specs=None,
                                          device=CPU, frames_per_batch=16, total_frames=16)
    data = next(iter(collector))
    collector.shutdown()
    return cfg, env, model, reward, data


def test_k_envs_collect_independent_full_length_episodes(k2_iteration):
    cfg, env, model, reward, data = k2_iteration
    assert data.batch_size == (2, 8)  # [K, episodes per env * T]
    flat = collection.flat_transitions(data)
    assert flat.batch_size == (16,) and "planning" not in flat.keys()
    # Episode-contiguous: env 0's two episodes, then env 1's, each full length.
    is_init = flat["is_init"].reshape(4, 4)
    assert is_init[:, 0].all() and not is_init[:, 1:].any()
    truncated = flat["next", "truncated"].reshape(4, 4)
    assert truncated[:, -1].all() and not truncated[:, :-1].any()
    assert torch.equal(flat["action"][:8], data["action"][0])
    # Four distinct resets: every episode starts from its own draw.
    starts = flat["objects", "observation"].reshape(4, 4, *flat["objects", "observation"].shape[1:])[:, 0]
    assert len({tuple(s.flatten().tolist()) for s in starts}) == 4
    assert not torch.equal(data["objects", "observation"][0], data["objects", "observation"][1])
    # Env 0's first episode starts where the one-env run (seed cfg.seed) starts.
    alone = collection.make_collection_env("playground", device=CPU, seed=cfg.seed, num_envs=1,
                                           max_episode_steps=4, **cfg.env.env_kwargs())
    assert torch.equal(starts[0], _first_observation(alone))


def test_k_env_data_feed_metrics_training_and_heldout_loss(k2_iteration):
    cfg, env, model, reward, data = k2_iteration
    probe = collection.base_envs(env)[0]
    batched = interaction_metrics("playground", probe, data)
    assert batched == interaction_metrics("playground", probe, collection.flat_transitions(data))
    stats = collection.planning_metrics(data, 1, collection.weights_fingerprint(model, reward))
    assert stats["collector/stale_weight_steps"] == 0 and stats["time/planning"] > 0
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(16))
    buffer.extend(collection.flat_transitions(data))
    heldout = heldout_episodes("playground", 1, 10, max_episode_steps=4, **cfg.env.env_kwargs())
    trainer = builders.make_trainer(cfg.model.train, model, seed=0)
    losses = runs.train_metrics(trainer.fit(buffer, held_out=heldout))
    assert torch.isfinite(torch.tensor([losses["train/loss"], losses["heldout/loss"]])).all()


# ----------------------------------------------------------- scaled out
def _scaled_out_run(collector_name: str, iterations: int = 2) -> dict:
    """Two workers, K=2 envs each, ``iterations`` short iterations with training between.

    Returns, per iteration, the fingerprints each worker planned with, the
    trainer's fingerprint pushed before the collection, and the first states.
    """
    cfg = _cfg("env.episodes_per_iteration=4", "env.num_envs=2", f"collector={collector_name}")
    env, model, reward, _, policy = _parts(cfg, num_envs=1)
    specs = worker_specs_of(cfg, env, policy, seed=cfg.seed)
    steps = cfg.env.episodes_per_iteration * cfg.env.episode_length
    collector = collection.make_collector(cfg.collector, env=None, policy=policy, specs=specs,
                                          device=CPU, frames_per_batch=steps,
                                          total_frames=iterations * steps, num_threads=1,
                                          ray=cfg.ray)
    if collector_name == "multisync":  # its workers wait long enough for the weights
        assert isinstance(collector._weight_sync_schemes["policy"], collection.PatientWeightSync)
    trainer = builders.make_trainer(cfg.model.train, model, seed=0)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(iterations * steps))
    out = {"specs": specs, "iterations": []}
    pushed = collection.weights_fingerprint(model, reward)
    try:
        for data in collector:
            out["iterations"].append({
                "pushed": pushed, "batch": tuple(data.batch_size),
                "fingerprints": data["planning", "fingerprint"].reshape(2, -1).clone(),
                "starts": data["objects", "observation"][:, :, 0].clone(),
                "stale": collection.planning_metrics(
                    data, 2, pushed)["collector/stale_weight_steps"],
            })
            buffer.extend(collection.flat_transitions(data))
            trainer.fit(buffer)
            collection.push_weights(collector, policy)
            pushed = collection.weights_fingerprint(model, reward)
    finally:
        collection.shutdown_collector(collector)
    out["seeds"] = collection.env_seeds(env, cfg.seed, 4)
    return out


def test_local_workers_wait_for_weights_as_long_as_the_recipe_says():
    """A worker's weight queue waits ``wait_s`` (pickled into the worker), not TorchRL's 10 s."""
    import pickle
    import queue
    import time

    assert collection.PatientWeightSync().wait_s == collection.WEIGHT_WAIT_S > 10
    scheme = pickle.loads(pickle.dumps(collection.PatientWeightSync(wait_s=0.2)))
    assert scheme.wait_s == 0.2
    model = torch.nn.Linear(2, 2)
    scheme.init_on_sender(model_id="policy", weights=TensorDict.from_module(model),
                          devices=[torch.device("cpu")])
    # What TorchRL runs in the worker: the transport it builds there is the one that waits.
    scheme.init_on_receiver(model_id="policy", worker_idx=0, model=torch.nn.Linear(2, 2))
    start = time.perf_counter()
    try:
        with pytest.raises(queue.Empty):
            scheme._receiver_transport.receive_weights()
        waited = time.perf_counter() - start
    finally:
        scheme.shutdown()
    assert 0.2 <= waited < 5


def _check_scaled_out(out: dict) -> None:
    specs, runs = out["specs"], out["iterations"]
    # Distinct, deterministic seeds: worker w holds envs j = 2w, 2w+1 of TorchRL's chain.
    assert [s.env_seed for s in specs] == [out["seeds"][0], out["seeds"][2]]
    assert [s.planner_seed for s in specs] == [0, 2]
    assert len(runs) == 2 and runs[0]["batch"] == (2, 2, 4)  # [workers, K, steps per env]
    for run in runs:
        # Every step of every worker planned with the trainer's current weights and normalisers.
        assert (run["fingerprints"] == run["pushed"]).all(), run
        assert run["stale"] == 0
    # Training changed them (normalisers included), so a stale worker would have been seen.
    assert runs[0]["pushed"] != runs[1]["pushed"]
    starts = runs[0]["starts"].reshape(4, -1)
    assert len({tuple(s.tolist()) for s in starts}) == 4  # four independently seeded envs


@pytest.mark.slow
def test_multisync_workers_plan_with_the_current_iterations_weights():
    _check_scaled_out(_scaled_out_run("multisync"))


_RAY_CHECK = f"""
import sys
sys.path[:0] = [{str(ROOT / "tests")!r}, {str(ROOT / "tests" / "integration")!r}]
import test_collection
test_collection._check_scaled_out(test_collection._scaled_out_run("ray"))
print("ray check passed")
"""


@pytest.mark.slow
def test_ray_workers_plan_with_the_current_iterations_weights():
    pytest.importorskip("ray")
    command = loopback_only([sys.executable, "-c", _RAY_CHECK])
    if command is None:
        pytest.skip("needs a loopback-only network namespace (unshare -n) for Ray's servers")
    env = {**__import__("os").environ, "RAY_USAGE_STATS_ENABLED": "0", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "ray check passed" in proc.stdout, proc.stderr[-4000:]


def test_collector_ray_without_ray_fails_at_start_up_naming_the_install(tmp_path: Path):
    # sys.modules["ray"] = None makes `import ray` fail as if Ray were not installed.
    script = (f"import sys, runpy; sys.modules['ray'] = None; "
              f"sys.path.insert(0, {str(RECIPES)!r}); "
              f"sys.argv = ['cee_us.py', 'env=playground', 'budget=smoke', 'collector=ray', "
              f"'output_dir={tmp_path / 'run'}']; "
              f"runpy.run_path({str(RECIPES / 'cee_us.py')!r}, run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env={**__import__("os").environ,
                                                       "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1] == (
        'collector=ray needs Ray, an optional extra: pip install -e ".[distributed]"')
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "run" / "buffer_storage").exists()  # stopped before any work


def test_worker_specs_carry_the_trainers_weights_and_one_thread():
    cfg = _cfg("collector=multisync")
    env, model, reward, _, policy = _parts(cfg, num_envs=1)
    specs = worker_specs_of(cfg, env, policy, seed=3)
    assert [s.threads for s in specs] == [1, 1]
    policy = collection.worker_policy(
        dataclasses.replace(specs[1], threads=torch.get_num_threads()))
    fingerprint = collection.weights_fingerprint
    assert fingerprint(policy.model, policy.reward) == fingerprint(model, reward)
    assert policy.planner._seed == 3 + cfg.env.num_envs


class _Captured(Exception):
    """Stops a free play once its collector's worker specs are seen."""


def test_the_collector_settings_reach_every_worker(tmp_path: Path, monkeypatch):
    """collector.worker_threads, the planner and its options, as FreePlay hands them on."""
    from helpers import run_in_process

    seen = {}

    def capture(section, **kwargs):
        seen["section"], seen["specs"] = section, kwargs["specs"]
        raise _Captured

    monkeypatch.setattr(collection, "make_collector", capture)
    with pytest.raises(_Captured):
        run_in_process(tmp_path / "run", "env.episodes_per_iteration=4", "collector=multisync",
                       "collector.worker_threads=2", "planner.num_samples=12",
                       "planner_options.matmul_dtype=bfloat16", "heldout_episodes=0")
    specs = seen["specs"]
    assert seen["section"].name == "multisync" and len(specs) == 2
    assert [s.threads for s in specs] == [2, 2]
    assert {s.planner.num_samples for s in specs} == {12}
    assert {s.planner_options.matmul_dtype for s in specs} == {"bfloat16"}
