"""Offline RL on free-play data: goal tasks, Eq. S9 rewards, HER relabelling, CQL, the recipe."""

from __future__ import annotations

import json
import logging
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import start_in_process
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from ceeus_torchrl import runs
from ceeus_torchrl.envs import ConstructionEnv, PlaygroundEnv
from ceeus_torchrl.offline import (
    CQLSettings,
    CQLTrainer,
    GoalObservation,
    make_cql_loss,
)
from ceeus_torchrl.offline.data import flat_state, goal_transitions, make_goal_buffer
from ceeus_torchrl.offline.evaluation import evaluate_policy, uniform_actions
from ceeus_torchrl.tasks import get_task

GOAL_TASKS = [("playground", "reach_agent"), ("playground", "move_object"),
              ("construction", "reach_ee"), ("construction", "move_block")]


def episodes(agent_xy: list[list[list[float]]], objects: int = 4) -> TensorDict:
    """Hand-made PLAYGROUND transitions: episodes of agent positions ``[[x, y], ...]`` (T + 1 each)."""
    rows = []
    for path in agent_xy:
        path = torch.tensor(path)
        steps = len(path) - 1
        agent = torch.cat([path, torch.zeros(len(path), 2)], -1)
        done = torch.zeros(steps, 1, dtype=torch.bool)
        done[-1] = True
        objs = torch.zeros(len(path), objects, 6)
        rows.append(TensorDict({
            "agent": {"observation": agent[:-1]}, "objects": {"observation": objs[:-1]},
            "action": torch.zeros(steps, 2),
            "next": {"agent": {"observation": agent[1:]}, "objects": {"observation": objs[1:]},
                     "done": done, "truncated": done.clone()},
        }, [steps]))
    return torch.cat(rows)


# ------------------------------------------------------------------ goal tasks
@pytest.mark.parametrize(("env", "name"), GOAL_TASKS)
def test_goal_task_reward_is_eq_s9_on_its_achieved_goal(env, name):
    """Reward and success are 1 exactly within δ of the target, on any leading shape."""
    task = get_task(env, name)
    d_agent, d_obj = (4, 6) if env == "playground" else (10, 12)
    agent, objects = torch.zeros(3, 5, d_agent), torch.zeros(3, 5, 2, d_obj)
    goal = torch.zeros(3, 5, 2, task.goal_dim)
    offset = torch.zeros(task.goal_dim)
    offset[0] = 1.0
    for distance, expected in ((0.99 * task.threshold, 1.0), (1.01 * task.threshold, 0.0)):
        a, o = agent.clone(), objects.clone()
        if name.startswith("reach"):
            a[..., :task.goal_dim] = distance * offset
        else:
            o[..., 0, :task.goal_dim] = distance * offset
            o[..., 1, :task.goal_dim] = 0.0  # the other objects do not count
        moved = (a, o)
        reward = task.reward(*moved, goal)
        assert reward.shape == (3, 5) and torch.all(reward == expected)
        assert torch.equal(task.success(*moved, goal), reward)
    assert task.scoring == "final"


@pytest.mark.parametrize(("env", "name"), GOAL_TASKS)
def test_goal_task_envs_pass_torchrl_checks_with_and_without_goal_observation(env, name):
    base = (PlaygroundEnv(task=name, seed=0) if env == "playground"
            else ConstructionEnv(num_blocks=2, task=name, seed=0))
    check_env_specs(base)
    transformed = TransformedEnv(base, GoalObservation(base.task_def, env == "construction"))
    check_env_specs(transformed)
    td = transformed.reset()
    assert torch.equal(td["desired_goal"], td["objects", "goal"][0])
    assert (td["objects", "goal"] == td["objects", "goal"][0]).all()  # one target, every row


def test_goal_samplers_draw_from_the_paper_ranges():
    rng = np.random.default_rng(0)
    pg = PlaygroundEnv(task="reach_agent")
    for name in ("reach_agent", "move_object"):
        goals = np.stack([get_task("playground", name).sample_goal(pg, rng)[0] for _ in range(400)])
        assert np.abs(goals).max() <= 1.7 and np.abs(goals).max() > 1.5
    ce = ConstructionEnv(num_blocks=1, task="reach_ee")
    g0, h = ce.initial_gripper_pos, ce.height_offset
    reach = np.stack([get_task("construction", "reach_ee").sample_goal(ce, rng)[0]
                      for _ in range(400)])
    assert np.abs(reach[:, :2] - g0[:2]).max() <= 0.15 and reach[:, 2].min() >= h
    lift = np.stack([get_task("construction", "move_block").sample_goal(ce, rng)[0]
                     for _ in range(400)])
    in_air = lift[:, 2] > h + 0.05
    assert 0.4 < in_air.mean() < 0.6  # in the air in half of the episodes
    assert np.allclose(lift[~in_air, 2], h) and lift[in_air, 2].max() <= h + 0.45


# ----------------------------------------------------------- the goal data
def test_goal_transitions_give_each_episode_one_goal_and_the_sparse_reward():
    task, probe = get_task("playground", "reach_agent"), PlaygroundEnv(task="reach_agent")
    rng = np.random.default_rng(7)
    first = task.sample_goal(probe, rng)[0]
    second = task.sample_goal(probe, rng)[0]
    x, y = first
    # Episode 0 ends at 0.21, 0.19 and 0.0 from its goal; episode 1 stays far from its own.
    data = episodes([[[5.0, 5.0], [x + 0.21, y], [x, y + 0.19], [x, y]],
                     [[first[0], first[1]], [first[0], first[1]]]])
    out = goal_transitions(data, task, probe=probe, relative_positions=False,
                           rng=np.random.default_rng(7))
    assert torch.allclose(out["desired_goal"][:3], torch.tensor(first, dtype=torch.float32))
    assert torch.allclose(out["desired_goal"][3], torch.tensor(second, dtype=torch.float32))
    assert torch.equal(out["next", "desired_goal"], out["desired_goal"])
    assert out["next", "reward"].flatten().tolist() == [0.0, 1.0, 1.0, 0.0]
    assert out["next", "done"].flatten().tolist() == [False, False, True, True]
    assert not out["next", "terminated"].any()
    assert torch.equal(out["next", "achieved_goal"], data["next", "agent", "observation"][:, :2])
    assert torch.equal(out["observation"][:, :4], data["agent", "observation"])


def test_construction_flat_state_adds_positions_relative_to_the_end_effector():
    agent, blocks = torch.arange(10.0), torch.arange(24.0).reshape(2, 12) + 100
    flat = flat_state(agent, blocks, relative_positions=True)
    assert flat.shape == (10 + 24 + 6,)
    assert torch.equal(flat[:34], torch.cat([agent, blocks.flatten()]))
    assert torch.equal(flat[34:], (blocks[:, :3] - agent[:3]).flatten())
    assert flat_state(agent, blocks, relative_positions=False).shape == (34,)


def test_her_future_relabels_with_goals_achieved_later_in_the_same_episode():
    """k / (k + 1) of a batch gets a goal achieved at or after the next state, and Eq. S9's reward."""
    task, probe = get_task("playground", "reach_agent"), PlaygroundEnv(task="reach_agent")
    paths = [[[float(i), 10.0 + e] for i in range(5)] for e in range(2)]  # every position distinct
    data = goal_transitions(episodes(paths), task, probe=probe, relative_positions=False,
                            rng=np.random.default_rng(0))
    torch.manual_seed(0)
    buffer = make_goal_buffer(data, task, strategy="future", replay_k=4, batch_size=5000)
    batch, info = buffer.sample(return_info=True)
    index = info["index"]
    original = data["desired_goal"][index]
    relabelled = ~(batch["desired_goal"] == original).all(-1)
    assert 0.77 < relabelled.float().mean() < 0.83  # 4 / 5, sampled
    assert torch.equal(batch["next", "desired_goal"], batch["desired_goal"])
    next_achieved = data["next", "achieved_goal"]
    for row in torch.nonzero(relabelled).flatten()[:500].tolist():
        j = int(index[row])
        end = (j // 4) * 4 + 3  # episodes of four transitions
        later = next_achieved[j:end + 1]
        assert (later == batch["desired_goal"][row]).all(-1).any(), "goal not from this episode's future"
        hit = float(torch.linalg.vector_norm(next_achieved[j] - batch["desired_goal"][row]) < 0.2)
        assert batch["next", "reward"][row].item() == hit
    # Goals one step ahead give reward 1: the relabelled share's positive rate is above 1/4.
    assert batch["next", "reward"][relabelled].mean() > 0.25
    none = make_goal_buffer(data, task, strategy="none", replay_k=4, batch_size=500)
    batch, info = none.sample(return_info=True)
    assert torch.equal(batch["desired_goal"], data["desired_goal"][info["index"]])
    assert torch.equal(batch["next", "reward"], data["next", "reward"][info["index"]])
    with pytest.raises(ValueError, match="unknown strategy"):
        make_goal_buffer(data, task, strategy="later", replay_k=4, batch_size=8)


# ---------------------------------------------------------------- CQL
def test_cql_settings_reach_the_loss_the_networks_and_the_optimisers():
    s = CQLSettings(batch_size=32, actor_lr=2e-4, critic_lr=5e-4, temperature_lr=3e-5,
                    initial_temperature=0.5, conservative_weight=3.0, action_samples=7,
                    hidden=16, layers=2, gamma=0.9, tau=0.01)
    loss = make_cql_loss(5, 2, 3, s)
    trainer = CQLTrainer(loss, s)
    assert loss.min_q_weight == 1.5 and loss.num_random == 7  # d3rlpy's weight: half of CQLLoss's sum
    assert torch.isclose(loss.log_alpha.exp(), torch.tensor(0.5))
    assert loss.value_estimator.gamma == pytest.approx(0.9)
    assert trainer.target_update.eps == pytest.approx(0.99)
    lrs = {k: o.param_groups[0]["lr"] for k, o in trainer.optimizers.items()}
    assert lrs == {"actor": 2e-4, "critic": 5e-4, "temperature": 3e-5}
    linears = [m for m in loss.actor_network.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [16, 16, 6]
    assert linears[0].in_features == 7  # observation and goal
    assert loss.deterministic_backup and not loss.max_q_backup and not loss.with_lagrange
    with pytest.raises(ValueError, match="CQLSettings.gamma"):
        CQLSettings(gamma=1.5)


def test_a_cql_step_moves_every_part_and_the_targets():
    loss = make_cql_loss(3, 2, 2, CQLSettings(hidden=8, layers=1))
    trainer = CQLTrainer(loss, CQLSettings(hidden=8, layers=1))
    torch.manual_seed(0)
    batch = TensorDict({
        "observation": torch.randn(16, 3), "desired_goal": torch.randn(16, 2),
        "action": torch.rand(16, 2) * 2 - 1,
        "next": {"observation": torch.randn(16, 3), "desired_goal": torch.randn(16, 2),
                 "reward": torch.ones(16, 1), "done": torch.zeros(16, 1, dtype=torch.bool),
                 "terminated": torch.zeros(16, 1, dtype=torch.bool)}}, [16])
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    out = trainer.step(batch)
    assert {"loss_actor", "loss_qvalue", "loss_cql", "loss_alpha", "alpha", "entropy"} <= out.keys()
    after = loss.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("actor_network_params") for k in changed)
    assert any(k.startswith("qvalue_network_params") for k in changed)
    assert any(k.startswith("target_qvalue_network_params") for k in changed)
    assert "log_alpha" in changed


def steer_to_goal(td: TensorDict) -> TensorDict:
    """A scripted PLAYGROUND controller: push the agent to the goal, braking near it."""
    obs = td["observation"]
    return td.set("action", (3.0 * (td["desired_goal"] - obs[:2]) - 1.0 * obs[2:4]).clamp(-1, 1))


def test_evaluation_scores_the_last_step_and_replays_the_same_episodes():
    """A controller that reaches the target scores 1, random actions about 0; a seed
    replays the same start, target and random actions."""
    base = PlaygroundEnv(task="reach_agent")
    env = TransformedEnv(base, GoalObservation(base.task_def, False))
    seeds = list(range(10))
    assert np.mean(evaluate_policy(env, steer_to_goal, seeds, steps=100)) >= 0.9
    assert np.mean(evaluate_policy(env, steer_to_goal, seeds, steps=2)) == 0.0  # not there yet
    assert np.mean(evaluate_policy(env, None, seeds, steps=100)) <= 0.1
    finals = []
    for _ in range(2):
        env.set_seed(3)
        finals.append(env.rollout(20, uniform_actions(env, 3), break_when_any_done=False))
    assert torch.equal(finals[0]["next", "observation"], finals[1]["next", "observation"])
    env.set_seed(4)
    other = env.rollout(20, uniform_actions(env, 4), break_when_any_done=False)
    assert not torch.equal(other["desired_goal"][0], finals[0]["desired_goal"][0])
    assert not torch.equal(other["action"], finals[0]["action"])


# ------------------------------------------------------------- the recipe


def run_recipe(script: str, *overrides: str, check: bool = True) -> str | int | None:
    """``recipes/<script>`` in this process as its command line runs it, at one thread:
    ``None`` on success, else the exit status or its one-line message."""
    out = start_in_process(script, *overrides, "num_threads=1")
    if check:
        assert out is None, out
    return out


ROOT = Path(__file__).resolve().parents[2]
TINY = ("budget=smoke", "cql.hidden=16", "cql.layers=2", "cql.batch_size=32")


@pytest.fixture(scope="module")
def playground_data(tmp_path_factory) -> tuple[Path, Path]:
    """Two tiny PLAYGROUND free plays: CEE-US and random exploration (40 transitions each)."""
    root = tmp_path_factory.mktemp("free_play")
    run_recipe("cee_us.py", "env=playground", "budget=smoke", f"output_dir={root / 'cee_us'}")
    run_recipe("cee_us.py", "env=playground", "budget=smoke", "policy=random",
           f"output_dir={root / 'random'}")
    return root / "cee_us", root / "random"


def run_in_process(run_dir: Path, *overrides: str) -> int | None:
    """``offline_rl.py`` in this process, as its command line runs it; the exit status (None: 0)."""
    import offline_rl
    from helpers import compose_recipe  # other recipes' groups out of the ConfigStore
    from schemas import common

    cfg = compose_recipe("offline_rl", *overrides, f"output_dir={run_dir}")
    try:
        with runs.StopSignals() as stop:
            offline_rl.offline_rl(common.load(cfg), run_dir, stop)
    except SystemExit as exit_:
        if not isinstance(exit_.code, int):
            raise
        return exit_.code
    return None


@pytest.mark.slow
def test_offline_rl_trains_every_task_on_every_dataset_and_writes_the_table(playground_data, tmp_path,
                                                                           caplog):
    cee_us, random_run = playground_data
    out = tmp_path / "orl"
    run_recipe("offline_rl.py", "env=playground", "tasks=[reach_agent,move_object]",
           f"datasets=[{cee_us},{random_run}]", *TINY, f"output_dir={out}")
    rows = json.loads((out / "results.json").read_text())
    assert [(r["task"], r["dataset"]) for r in rows] == [
        ("reach_agent", "CEE-US"), ("reach_agent", "random exploration (GNN)"),
        ("move_object", "CEE-US"), ("move_object", "random exploration (GNN)")]
    for r in rows:
        assert r["transitions"] == 40 and r["her"] == "future" and r["gradient_steps"] == 40
        assert r["test_episodes"] == 2 and not r["stopped_early"]
        folder = "CEE-US" if r["dataset"] == "CEE-US" else "random_exploration_GNN"
        history = json.loads((out / r["task"] / folder / "result.json").read_text())["history"]
        best = max(history, key=lambda h: h["success"])  # the first of the best
        assert (r["selected_step"], r["selection_success"]) == (best["step"], best["success"])
    assert len({r["random_success"] for r in rows if r["task"] == "reach_agent"}) == 1
    table = (out / "results.md").read_text()
    assert "| task | CEE-US | random exploration (GNN) | random actions |" in table
    assert table.count("\n| reach_agent |") == 1 and table.count("\n| move_object |") == 1
    folder = out / "reach_agent" / "CEE-US"
    policy = torch.load(folder / "policy.pt", weights_only=True)
    loss = make_cql_loss(policy["observation_dim"], policy["goal_dim"], policy["action_dim"],
                         CQLSettings(**policy["cql"]))
    loss.actor_network.load_state_dict(policy["actor"])  # a user rebuilds the selected policy
    saved = torch.load(folder / "checkpoint.pt", weights_only=True)
    assert all(torch.equal(policy["actor"][k], v) for k, v in saved["best_actor"].items())
    assert policy["observation_dim"] == 4 + 4 * 6 and policy["goal_dim"] == 2
    steps = [int(r.split(",")[0]) for r in (folder / "logs" / "scalars" / "success.csv")
             .read_text().splitlines()]
    assert steps == [20, 40]
    # Done work is skipped; other settings in the same directory are refused.
    with caplog.at_level(logging.INFO):
        run_recipe("offline_rl.py", "env=playground", "tasks=[reach_agent,move_object]",
                   f"datasets=[{cee_us},{random_run}]", *TINY, f"output_dir={out}")
    assert "done before" in caplog.text
    refused = run_recipe("offline_rl.py", "env=playground", "tasks=[reach_agent,move_object]",
                         f"datasets=[{cee_us},{random_run}]", *TINY, "cql.gamma=0.9",
                         f"output_dir={out}", check=False)
    assert isinstance(refused, str) and "cql.gamma" in refused


@pytest.mark.slow
def test_offline_rl_in_construction_uses_relative_positions_and_no_relabelling(tmp_path):
    run = tmp_path / "fp"
    run_recipe("cee_us.py", "env=construction", "budget=smoke", "policy=random", "env.num_blocks=2",
               f"output_dir={run}")
    out = tmp_path / "orl"
    run_recipe("offline_rl.py", "env=construction", "tasks=[reach_ee,move_block]",
           f"datasets=[{run}]", *TINY, f"output_dir={out}")
    rows = json.loads((out / "results.json").read_text())
    assert [r["her"] for r in rows] == ["none", "none"]
    policy = torch.load(out / "reach_ee" / "random_exploration_GNN" / "policy.pt", weights_only=True)
    assert policy["observation_dim"] == 10 + 2 * 12 + 2 * 3 and policy["relative_positions"]


@pytest.mark.slow
def test_a_stopped_offline_run_resumes_into_the_uninterrupted_one(playground_data, tmp_path, monkeypatch):
    cee_us, _ = playground_data
    args = ("env=playground", "tasks=[reach_agent]", f"datasets=[{cee_us}]", *TINY)
    assert run_in_process(tmp_path / "full", *args) is None
    from ceeus_torchrl.offline import cql

    original, calls = cql.CQLTrainer.step, [0]

    def step_then_stop(self, batch):
        calls[0] += 1
        out = original(self, batch)
        if calls[0] == 27:
            os.kill(os.getpid(), signal.SIGINT)
        return out

    monkeypatch.setattr(cql.CQLTrainer, "step", step_then_stop)
    assert run_in_process(tmp_path / "stopped", *args) == 128 + signal.SIGINT
    folder = tmp_path / "stopped" / "reach_agent" / "CEE-US"
    assert not (folder / "result.json").exists()
    assert torch.load(folder / "checkpoint.pt", weights_only=True)["step"] == 27
    assert run_in_process(tmp_path / "stopped", *args) is None
    full = json.loads((tmp_path / "full" / "reach_agent" / "CEE-US" / "result.json").read_text())
    resumed = json.loads((folder / "result.json").read_text())
    for key in ("history", "selected_step", "success", "random_success"):
        assert resumed[key] == full[key], key
    a = torch.load(tmp_path / "full" / "reach_agent" / "CEE-US" / "policy.pt", weights_only=True)
    b = torch.load(folder / "policy.pt", weights_only=True)
    assert all(torch.equal(a["actor"][k], b["actor"][k]) for k in a["actor"])


@pytest.mark.slow
def test_offline_rl_refuses_bad_datasets_in_one_line(playground_data, tmp_path):
    cee_us, _ = playground_data
    wrong_env = run_recipe("offline_rl.py", "env=construction", "tasks=[reach_ee]", f"datasets=[{cee_us}]",
                       *TINY, f"output_dir={tmp_path / 'a'}", check=False)
    assert "is a playground run, not env=construction" in wrong_env
    missing = run_recipe("offline_rl.py", "env=playground", "tasks=[reach_agent]",
                     f"datasets=[{tmp_path / 'nothing'}]", *TINY, f"output_dir={tmp_path / 'b'}",
                     check=False)
    assert "holds no free-play run" in missing
    too_many = run_recipe("offline_rl.py", "env=playground", "tasks=[reach_agent]", f"datasets=[{cee_us}]",
                      "transitions=41", *TINY, f"output_dir={tmp_path / 'c'}", check=False)
    assert "holds only 40 transitions" in too_many
    task = run_recipe("offline_rl.py", "env=playground", "tasks=[push]", f"datasets=[{cee_us}]", *TINY,
                  f"output_dir={tmp_path / 'd'}", check=False)
    assert "tasks" in task and "reach_agent, move_object" in task
    assert not any((tmp_path / name).exists() for name in "abcd")  # nothing left on disk



@pytest.mark.slow
def test_cql_on_a_few_thousand_random_transitions_reaches_the_agent_goal():
    """The easy case: agent-reach CQL from 3,000 random-action PLAYGROUND steps clearly beats
    random actions on held-out targets.

    Table S8's learning rates need on the order of 10^5 steps; to learn in 2,000
    (about a minute here) this case uses 10x their learning rates, a start
    temperature of 0.1, conservative weight 1, γ 0.95 and 2 x 64 networks. The
    policy is selected on 20 episodes (as the recipe selects) and tested on 20 others.
    """
    torch.manual_seed(0)
    task = get_task("playground", "reach_agent")
    env = PlaygroundEnv(seed=0, max_episode_steps=100)
    data = torch.cat([env.rollout(100, break_when_any_done=False) for _ in range(30)])
    goal_data = goal_transitions(data, task, probe=PlaygroundEnv(task=task),
                                 relative_positions=False, rng=np.random.default_rng(0))
    settings = CQLSettings(hidden=64, layers=2, batch_size=256, actor_lr=1e-3, critic_lr=1e-3,
                           temperature_lr=1e-3, initial_temperature=0.1, conservative_weight=1.0,
                           gamma=0.95)
    buffer = make_goal_buffer(goal_data, task, strategy="future", replay_k=4,
                              batch_size=settings.batch_size)
    loss = make_cql_loss(28, 2, 2, settings)
    trainer = CQLTrainer(loss, settings)
    base = PlaygroundEnv(task=task)
    play = TransformedEnv(base, GoalObservation(task, False))
    best, best_actor = -1.0, None
    for step in range(1, 2001):
        trainer.step(buffer.sample())
        if step % 500 == 0:
            success = float(np.mean(evaluate_policy(play, loss.actor_network, range(20), 100)))
            if success > best:
                best = success
                best_actor = {k: v.clone() for k, v in loss.actor_network.state_dict().items()}
    loss.actor_network.load_state_dict(best_actor)
    test = range(1_000_000, 1_000_020)
    learned = float(np.mean(evaluate_policy(play, loss.actor_network, test, 100)))
    random_actions = float(np.mean(evaluate_policy(play, None, test, 100)))
    assert random_actions <= 0.1
    assert learned >= 0.4, (learned, best)


@pytest.mark.slow
def test_offline_rl_settings_reach_the_run(playground_data, tmp_path):
    """patience stops early, labels name the folders, transitions cuts the data, her.strategy
    and relative_positions reach the buffer and the inputs."""
    cee_us, random_run = playground_data
    out = tmp_path / "orl"
    run_recipe("offline_rl.py", "env=playground", "tasks=[reach_agent]",
               f"datasets=[{cee_us},{random_run}]", "labels=[mine,theirs]", "transitions=30",
               "her.strategy=none", "steps=200", "eval_every=20", "patience=1", *TINY,
               f"output_dir={out}")
    rows = json.loads((out / "results.json").read_text())
    assert [r["dataset"] for r in rows] == ["mine", "theirs"]
    for r in rows:
        assert r["transitions"] == 30 and r["her"] == "none"
        # No evaluation beats the first one's (0 successes on these tiny runs): one more, then stop.
        assert r["stopped_early"] and r["gradient_steps"] == 40
    assert (out / "reach_agent" / "mine" / "policy.pt").is_file()
    refused = run_recipe("offline_rl.py", "env=playground", "tasks=[reach_agent]",
                         f"datasets=[{cee_us}]", "relative_positions=true", *TINY,
                         f"output_dir={tmp_path / 'x'}", check=False)
    assert "relative_positions" in refused
    # A dataset that grew since the run started (its free play went on) is refused on resume.
    record = json.loads((out / "datasets.json").read_text())
    record["datasets"][str(cee_us)] += 40
    (out / "datasets.json").write_text(json.dumps(record))
    args = ("env=playground", "tasks=[reach_agent]", f"datasets=[{cee_us},{random_run}]",
            "labels=[mine,theirs]", "transitions=30", "her.strategy=none", "steps=200",
            "eval_every=20", "patience=1", *TINY, f"output_dir={out}")
    grown = run_recipe("offline_rl.py", *args, check=False)
    assert "datasets have changed" in grown
