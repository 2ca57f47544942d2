"""The GNN + RND and MLP + RND baselines of free play (``intrinsic_reward=rnd``).

The recipe plans with a separate RND module's bonus instead of the ensemble's
disagreement, trains it after the world model in every iteration, saves it with
the run and resumes it exactly; these tests check each of those, and that the
option's settings reach the module.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

# isort: split
from helpers import (  # noqa: E402
    assert_same_run,
    final_state,
    load_config,
    run_in_process,
    sigint_on_call,
    worker_specs_of,
)

from ceeus_torchrl import builders, collection, envs  # noqa: E402
from ceeus_torchrl.rewards import RNDReward, RNDTrainer  # noqa: E402

CPU = torch.device("cpu")


# ------------------------------------------------------------------ config
def test_rnd_option_plans_with_one_model_and_the_library_defaults():
    cfg = load_config("cee_us", "env=playground", "intrinsic_reward=rnd")
    assert cfg.intrinsic_reward.name == "rnd" and cfg.model.ensemble_size == 1
    assert cfg.method == "GNN + RND"
    assert load_config("cee_us", "env=playground", "model=mlp", "intrinsic_reward=rnd").method == (
        "MLP + RND")
    # The option's values are the library's defaults, and each reaches its module.
    reward = RNDReward(4, 6, 4)
    trainer = RNDTrainer(reward)
    section = cfg.intrinsic_reward
    assert (section.hidden, section.rep_dim, section.num_hidden_layers) == (256, 128, 1)
    lr = trainer.optimizer.param_groups[0]["lr"]
    assert (section.lr, section.batch_size, section.epochs) == (lr, trainer.batch_size,
                                                                trainer.epochs)
    cfg = load_config("cee_us", "env=playground", "intrinsic_reward=rnd", "intrinsic_reward.hidden=32",
                "intrinsic_reward.rep_dim=8", "intrinsic_reward.lr=0.01",
                "intrinsic_reward.epochs=3", "intrinsic_reward.batch_size=7",
                "intrinsic_reward.obs_clip=2.0")
    env = envs.make_env("playground", "free_play", device=CPU, seed=0, max_episode_steps=5)
    model = builders.make_world_model(cfg.model, env)
    reward = builders.make_intrinsic_reward(cfg.intrinsic_reward, model, env)
    trainer = builders.make_rnd_trainer(cfg.intrinsic_reward, reward, seed=0)
    assert reward.predictor[0].out_features == 32 and reward.predictor[-1].out_features == 8
    assert reward.obs_clip == 2.0
    assert trainer.optimizer.param_groups[0]["lr"] == 0.01
    assert (trainer.epochs, trainer.batch_size) == (3, 7)
    assert builders.make_rnd_trainer(
        load_config("cee_us", "env=playground").intrinsic_reward, reward, seed=0) is None


def test_an_ensemble_with_rnd_is_an_option_and_disagreement_needs_two_members():
    cfg = load_config("cee_us", "env=playground", "intrinsic_reward=rnd", "model.ensemble_size=5")
    assert cfg.model.ensemble_size == 5
    with pytest.raises(SystemExit, match=r"model.ensemble_size: .*>= 2 with intrinsic_reward"):
        load_config("cee_us", "env=playground", "model.ensemble_size=1")
    with pytest.raises(SystemExit, match="intrinsic_reward.epochs"):
        load_config("cee_us", "env=playground", "intrinsic_reward=rnd", "intrinsic_reward.epochs=0")


def test_workers_plan_with_the_trainers_rnd_weights():
    """A worker's policy carries the RND networks and statistics of the trainer's."""
    cfg = load_config("cee_us", "env=playground", "budget=smoke", "intrinsic_reward=rnd",
                "collector=multisync", "model.hidden=16")
    env = envs.make_env("playground", "free_play", device=CPU, seed=0, max_episode_steps=10)
    model = builders.make_world_model(cfg.model, env)
    reward = builders.make_intrinsic_reward(cfg.intrinsic_reward, model, env)
    reward.obs_rms.update(torch.randn(50, reward.obs_rms.mean.shape[-1]))  # not the initial stats
    planner = builders.make_planner(cfg.planner, env, model, reward, seed=0, compile=False,
                                 matmul_dtype="float32")
    policy = collection.PlanningPolicy(planner, model, reward)
    specs = worker_specs_of(cfg, env, policy, seed=0)
    worker = collection.worker_policy(
        dataclasses.replace(specs[0], threads=torch.get_num_threads()))
    assert isinstance(worker.reward, RNDReward)
    fingerprint = collection.weights_fingerprint
    assert fingerprint(worker.model, worker.reward) == fingerprint(model, reward)
    # The fingerprint sees the RND: a change of its predictor changes it.
    before = collection.weights_fingerprint(model, reward)
    with torch.no_grad():
        reward.predictor[0].bias.add_(1.0)
    assert collection.weights_fingerprint(model, reward) != before


# ------------------------------------------------------------------ recipe
@pytest.fixture(scope="module")
def rnd_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("rnd") / "run"
    assert run_in_process(run_dir, "intrinsic_reward=rnd") is None
    return run_dir


@pytest.mark.slow
def test_rnd_free_play_trains_saves_and_logs_what_cee_us_logs(rnd_run, tmp_path):
    state, _ = final_state(rnd_run)
    assert state["config"]["intrinsic_reward"]["name"] == "rnd"
    assert state["config"]["model"]["ensemble_size"] == 1
    # The RND module is saved with the run, trained (its statistics saw every transition).
    assert state["rnd_trainer"] is not None
    counts = [v for k, v in state["reward"].items() if k.endswith("obs_rms.count")]
    assert counts and counts[0].item() >= state["history"][-1]["buffer_size"]
    cee_us_dir = tmp_path / "cee_us"
    assert run_in_process(cee_us_dir, "env.iterations=1") is None
    # One model: its members' losses are member 0's only.
    cee_us_keys = {k for k in final_state(cee_us_dir)[0]["history"][0] if "_member_" not in k}
    for entry in state["history"]:
        assert cee_us_keys <= set(entry), cee_us_keys - set(entry)
        assert entry["rnd/steps"] > 0 and entry["rnd/loss"] > 0
        assert "train/loss_member_0" in entry and "train/loss_member_1" not in entry
    assert (rnd_run / "logs" / "scalars" / "rnd" / "loss.csv").is_file()
    assert "RND loss" in (rnd_run / "cee_us.log").read_text()


@pytest.mark.slow
def test_rnd_free_play_stopped_mid_rnd_training_resumes_exactly(rnd_run, tmp_path, monkeypatch):
    # smoke, 3 rounds of 10 steps per iteration: the world model takes 2 optimiser steps and
    # the RND 10 (one per epoch) per training phase, so step 18 is iteration 2's RND training.
    run_dir = tmp_path / "run"
    with monkeypatch.context() as patch:
        sigint_on_call(patch, torch.optim.Adam, "step", 18)
        assert run_in_process(run_dir, "intrinsic_reward=rnd") == 130
    stopped, _ = final_state(run_dir)
    assert stopped["iteration"] == 1 and stopped["partial"]["rounds"] == 3
    assert run_in_process(run_dir, "intrinsic_reward=rnd") is None
    assert_same_run(rnd_run, run_dir)
    a, b = final_state(rnd_run)[0], final_state(run_dir)[0]
    for key, value in a["reward"].items():
        assert torch.equal(b["reward"][key], value), key
    assert [h["rnd/loss"] for h in a["history"]] == [h["rnd/loss"] for h in b["history"]]


@pytest.mark.slow
def test_mlp_rnd_free_play_runs(tmp_path):
    run_dir = tmp_path / "run"
    assert run_in_process(run_dir, "model=mlp", "intrinsic_reward=rnd", "env.iterations=1") is None
    state, _ = final_state(run_dir)
    assert state["config"]["model"]["name"] == "mlp" and state["history"][0]["rnd/steps"] > 0
