"""Tests of the task registry: every task parameter that changes behaviour is honoured.

Each test reaches a task's declaration through a public seam (the envs,
:class:`~ceeus_torchrl.rewards.TaskReward`, :func:`~ceeus_torchrl.tasks.get_task`)
and fails if the code stops honouring it. CONSTRUCTION envs use the simple
backend wherever the Fetch arm is irrelevant (goals, resets, rewards).
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from ceeus_torchrl.envs import ConstructionEnv, PlaygroundEnv
from ceeus_torchrl.envs.fetch_assets import TABLE_HEIGHT
from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_GOAL, OBJECTS_OBS, SUCCESS
from ceeus_torchrl.planners.config import ICEMConfig
from ceeus_torchrl.rewards import TaskReward
from ceeus_torchrl.tasks import (
    Task,
    get_task,
    register_task,
    task_names,
    unregister_task,
)
from ceeus_torchrl.tasks.flip import flip_reward
from ceeus_torchrl.tasks.push import push_reward, push_success
from ceeus_torchrl.tasks.stack import Stack, num_solved_blocks
from ceeus_torchrl.tasks.throw import MANIPULABILITY_RADIUS, ROBOT_BASE_XY, throw_reward

BUILTIN = {
    "playground": ("free_play", "push"),
    "construction": ("free_play", "stack", "multitower", "pick_and_place", "throw", "flip"),
}
GOAL_TASKS = [
    ("playground", "push"),
    *[("construction", t) for t in BUILTIN["construction"] if t != "free_play"],
]


# ------------------------------------------------------------------ helpers
def _construction(task: Any, n: int, seed: int = 0, **kwargs: Any) -> ConstructionEnv:
    return ConstructionEnv(num_blocks=n, task=task, seed=seed, backend="simple", **kwargs)


def _goals(env, resets: int) -> np.ndarray:
    """The goals of ``resets`` consecutive resets, ``[resets, N, d]`` (float64 for CONSTRUCTION)."""
    out = []
    for _ in range(resets):
        td = env.reset()
        goal = env.goal if isinstance(env, ConstructionEnv) else None
        out.append(td[OBJECTS_GOAL].double().numpy() if goal is None else goal)
    return np.stack(out)


def _pairwise_min(xy: np.ndarray) -> np.ndarray:
    """Least pairwise distance per sample of ``[S, N, 2]`` points, ``[S]``."""
    d = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1)
    d += np.eye(xy.shape[1]) * 1e9
    return d.min(axis=(1, 2))


def _ks_uniform(x: np.ndarray, low: float, high: float) -> float:
    """Kolmogorov-Smirnov statistic of ``x`` against U(low, high)."""
    u = np.sort((x - low) / (high - low))
    n = len(u)
    return float(max((np.arange(1, n + 1) / n - u).max(), (u - np.arange(n) / n).max()))


def _set_blocks(env: ConstructionEnv, positions) -> None:
    """Write block positions (upright, at rest) into the simulator and resync the task."""
    m, d = env.model, env.data
    for i, pos in enumerate(positions):
        j = m.joint(f"object{i}:joint")
        adr, dof = int(j.qposadr[0]), int(j.dofadr[0])
        d.qpos[adr : adr + 7] = (*pos, 1.0, 0.0, 0.0, 0.0)
        d.qvel[dof : dof + 6] = 0.0
    mujoco.mj_forward(m, d)
    env.sync_task_state()


def _place_playground(env: PlaygroundEnv, agent_xy, objects_xy) -> None:
    """Write agent and object positions (at rest) into the PLAYGROUND simulator."""
    m, d = env.model, env.data
    d.qvel[:] = 0.0
    for axis, v in zip("xy", agent_xy, strict=True):
        d.qpos[m.joint(f"agent:slide_{axis}").qposadr[0]] = v
    for name, xy in zip(env.object_names, objects_xy, strict=True):
        for axis, v in zip("xy", xy, strict=True):
            d.qpos[m.joint(f"{name}:slide_{axis}").qposadr[0]] = v
    mujoco.mj_forward(m, d)


def _zero(n: int = 4) -> TensorDict:
    return TensorDict({ACTION: torch.zeros(n)}, [])


@pytest.fixture
def scratch_registry():
    """Remove the tasks a test registers, so later tests see only the built-in ones."""
    before = set(task_names())
    yield
    for key in set(task_names()) - before:
        unregister_task(*key.split("/"))


# ------------------------------------------------------------ goal samplers
def test_push_target_is_uniform_over_the_arena_and_shared():
    """Push draws one target ~ U(-1.7, 1.7)^2 per episode, shared by all objects."""
    env = PlaygroundEnv(task="push", seed=0)
    goals = _goals(env, 300)
    assert np.all(goals == goals[:, :1])  # one shared target
    target = goals[:, 0]
    assert np.abs(target).max() <= 1.7
    for axis in range(2):
        x = target[:, axis]
        assert np.abs(x).max() > 1.55  # reaches close to the border
        assert x.std() == pytest.approx(1.7 / math.sqrt(3), abs=0.1)
        assert _ks_uniform(x, -1.7, 1.7) < 1.95 / math.sqrt(len(x))  # alpha = 0.001
    assert env.goal == pytest.approx(goals[-1, 0])


def test_stacking_goals_form_one_column_at_block_heights():
    """Stack goals: one column 0.05 m per block above the table, base spread over the box."""
    env = _construction("stack", 3, seed=1)
    g0, h = env.initial_gripper_pos, env.height_offset
    goals = _goals(env, 120)
    assert np.allclose(goals[:, :, :2], goals[:, :1, :2], atol=1e-6)
    assert np.allclose(goals[:, :, 2], h + 0.05 * np.arange(3), atol=1e-6)
    base = goals[:, 0, :2] - (g0[:2] + [-0.05, 0.0])
    assert np.abs(base).max() <= 0.15 + 1e-6
    assert np.all(base.max(0) - base.min(0) > 0.25)  # spans the 0.3 m box in x and y


@pytest.mark.parametrize(("n", "towers"), [(1, 1), (2, 1), (3, 2), (5, 2), (6, 3), (8, 3)])
def test_multitower_tower_count_and_spacing(n, towers):
    """Multitower: 1/2/3 towers by block count, block i on tower i mod T, bases >= 0.06 apart."""
    env = _construction("multitower", n, seed=n)
    h = env.height_offset
    goals = _goals(env, 40)
    bases = goals[:, :towers, :2]
    for i in range(n):
        assert np.allclose(goals[:, i, :2], bases[:, i % towers], atol=1e-6)
        assert np.allclose(goals[:, i, 2], h + 0.05 * (i // towers), atol=1e-6)
    if towers > 1:
        spacing = _pairwise_min(bases)
        assert spacing.min() >= 0.06 - 1e-6
        assert spacing.min() < 0.08  # the rejection threshold is 0.06, not more
        # distinct towers
        assert all(len({tuple(np.round(b, 6)) for b in s}) == towers for s in bases)


def test_multitower_bases_spacing_is_tight_at_0_06():
    """Multitower tower bases are redrawn below 0.06 m apart, not below any other distance."""
    env = _construction("multitower", 4, seed=5)
    spacing = _pairwise_min(_goals(env, 300)[:, :2, :2])
    assert spacing.min() >= 0.06 - 1e-6
    assert spacing.min() < 0.065


def test_pick_and_place_air_goal_probability_and_spacing():
    """Pick & place: the last goal is in the air w.p. 0.5 (0.1-0.45 m up); goals > 0.071 apart."""
    env = _construction("pick_and_place", 3, seed=2)
    h = env.height_offset
    goals = _goals(env, 300)
    assert np.allclose(goals[:, :-1, 2], h)  # all but the (swapped) first on the table
    lift = goals[:, -1, 2] - h
    in_air = lift > 1e-9
    assert 0.41 < in_air.mean() < 0.59
    assert lift[in_air].min() >= 0.1 - 1e-9 and lift[in_air].max() <= 0.45 + 1e-9
    assert lift[in_air].max() - lift[in_air].min() > 0.3
    assert np.all(lift[~in_air] == 0.0)
    spacing = _pairwise_min(goals[:, :, :2])
    assert spacing.min() > 0.071
    assert spacing.min() < 0.08


def test_throw_sites_lie_on_the_arc_beyond_reach():
    """Throw sites: angles 50-130 deg spread evenly and shuffled, 0.16-0.20 m beyond reach, at table height."""
    env = _construction("throw", 4, seed=3)
    h = env.height_offset
    goals = _goals(env, 60)
    rel = goals[..., :2] - np.array(ROBOT_BASE_XY)
    r = np.linalg.norm(rel, axis=-1) - MANIPULABILITY_RADIUS
    assert r.min() >= 0.16 - 1e-9 and r.max() <= 0.20 + 1e-9
    assert r.max() - r.min() > 0.03
    phi = np.degrees(np.arctan2(rel[..., 0], rel[..., 1]))
    assert np.sort(phi, axis=1) == pytest.approx(
        np.broadcast_to(np.linspace(50.0, 130.0, 4), phi.shape), abs=1e-6
    )
    assert len({tuple(np.argsort(p)) for p in phi}) > 6  # the order is shuffled
    assert np.allclose(goals[..., 2], h)


def test_flip_goals_are_plus_90_degrees_about_x():
    """Flip goals are the Euler angles (+pi/2, 0, 0) for every block."""
    env = _construction("flip", 3)
    goals = _goals(env, 3)
    assert goals == pytest.approx(np.broadcast_to([math.pi / 2, 0.0, 0.0], goals.shape))


def test_goals_come_from_the_env_generator():
    """Goal samplers draw only from the env's seeded generator (same seed, same goals)."""
    for env_name, task in GOAL_TASKS:
        if env_name == "playground":
            a, b = (PlaygroundEnv(task=task, seed=9) for _ in range(2))
        else:
            a, b = (_construction(task, 3, seed=9) for _ in range(2))
        assert np.array_equal(_goals(a, 3), _goals(b, 3)), task


# ------------------------------------------------------------ episode length
def test_episode_length_is_the_env_default():
    """Envs take the task's episode_length(n): push 500, 700 above five objects."""
    for n, steps in ((1, 500), (4, 500), (5, 500), (6, 700), (8, 700)):
        assert get_task("playground", "push").episode_length(n) == steps
        push = get_task("playground", "push")
        env = PlaygroundEnv(objects=push.object_types(n), task=push, seed=0)
        assert env.max_episode_steps == steps
    assert PlaygroundEnv(task="free_play").max_episode_steps == 200
    lengths = {"free_play": 100, "stack": 600, "multitower": 600,
               "pick_and_place": 400, "throw": 200, "flip": 500}  # fmt: skip
    for task, steps in lengths.items():
        assert _construction(task, 6).max_episode_steps == steps
    assert PlaygroundEnv(task="push", max_episode_steps=7).max_episode_steps == 7


def test_custom_episode_length_rule_truncates_the_env(scratch_registry):
    """A task's own episode_length rule sets the env's truncation step."""

    @register_task
    class Short(Task):
        name = "short_test"
        env = "playground"
        num_objects = 2
        episode_steps = 50

        def episode_length(self, num_objects: int) -> int:
            return 2 + num_objects

    env = PlaygroundEnv(objects=("cube", "cylinder"), task="short_test", seed=0)
    assert env.max_episode_steps == 4
    td = env.rollout(10, break_when_any_done=True)
    assert td.shape == (4,) and bool(td["next", "truncated"][-1])


def test_object_types_and_num_objects():
    """The paper's object counts per task; push's object_types(6) is the push6 mix."""
    counts = {("playground", "free_play"): 4, ("playground", "push"): 4,
              ("construction", "free_play"): 4, ("construction", "stack"): 2,
              ("construction", "multitower"): 4, ("construction", "pick_and_place"): 5,
              ("construction", "throw"): 4, ("construction", "flip"): 4}  # fmt: skip
    for (env, name), n in counts.items():
        assert get_task(env, name).num_objects == n, name
    push, free_play = get_task("playground", "push"), get_task("playground", "free_play")
    assert free_play.object_types(4) == ["cube", "cube_light", "cylinder", "pyramid"]
    assert push.object_types(6) == [
        "cube", "cube_light", "cylinder", "cylinder", "pyramid", "pyramid"
    ]  # fmt: skip
    assert free_play.object_types(6) != push.object_types(6)  # the mix is push's own
    env = PlaygroundEnv(objects=push.object_types(push.num_objects))
    assert env.num_objects == 4


def test_eval_seeds():
    """The zero-shot evaluation seeds of the original (0 where it set none)."""
    seeds = {("playground", "push"): 2775251499, ("construction", "pick_and_place"): 61743,
             ("construction", "flip"): 61743, ("construction", "stack"): 0,
             ("construction", "throw"): 0}  # fmt: skip
    for (env, name), seed in seeds.items():
        assert get_task(env, name).eval_seed == seed, name


# ------------------------------------------------------------ reset layout
@pytest.mark.parametrize(("task", "spacing"), [("throw", 0.08), ("pick_and_place", 0.06)])
def test_block_spacing_is_honoured_at_reset(task, spacing):
    """Blocks reset at least block_spacing apart (throw 0.08, others 0.06), and no further."""
    assert get_task("construction", task).block_spacing == spacing
    env = _construction(task, 4, seed=4)
    xy = []
    for _ in range(150):
        xy.append(env.reset()[OBJECTS_OBS][:, :2].double().numpy())
    least = _pairwise_min(np.stack(xy))
    assert least.min() >= spacing - 1e-6
    assert least.min() < spacing + 0.01


def test_custom_block_spacing(scratch_registry):
    """A task's own block_spacing is the least distance of blocks at reset."""

    @register_task
    class Wide(Task):
        name = "wide_test"
        env = "construction"
        num_objects = 3
        episode_steps = 10
        block_spacing = 0.12

    env = _construction("wide_test", 3, seed=0)
    xy = np.stack([env.reset()[OBJECTS_OBS][:, :2].double().numpy() for _ in range(60)])
    assert _pairwise_min(xy).min() >= 0.12 - 1e-6


# ------------------------------------------------------------ goal markers
def _marker_positions(env: ConstructionEnv) -> np.ndarray:
    ids = [
        mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, f"target{i}")
        for i in range(env.num_objects)
    ]
    assert all(i >= 0 for i in ids)
    return env.data.site_xpos[ids]


@pytest.mark.parametrize("task", ["stack", "multitower", "pick_and_place"])
def test_sphere_markers_follow_the_goals(task):
    """Sphere goal markers sit at each new episode's goals."""
    assert get_task("construction", task).goal_marker == "sphere"
    env = _construction(task, 4, seed=6)
    for _ in range(3):
        env.reset()
        assert _marker_positions(env) == pytest.approx(env.goal, abs=1e-9)


def test_throw_pads_lie_on_the_table_under_the_goals():
    """Throw's pad markers follow the goal x-y but lie flat at table height."""
    assert get_task("construction", "throw").goal_marker == "pad"
    env = _construction("throw", 4, seed=6)
    for _ in range(3):
        env.reset()
        pos = _marker_positions(env)
        assert pos[:, :2] == pytest.approx(env.goal[:, :2], abs=1e-9)
        assert pos[:, 2] == pytest.approx([TABLE_HEIGHT + 5e-4] * 4, abs=1e-6)
    size = env.model.site_size[
        mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "target0")
    ]
    assert size[:2] == pytest.approx([0.1, 0.1])


@pytest.mark.parametrize("task", ["free_play", "flip"])
def test_tasks_without_a_marker_have_no_target_sites(task):
    """goal_marker None (free play, flip: goals are angles) builds no target sites."""
    assert get_task("construction", task).goal_marker is None
    env = _construction(task, 2)
    assert mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "target0") == -1


def test_custom_goal_marker_is_honoured(scratch_registry):
    """A Stack variant with goal_marker "pad" gets pads at table height, None gets none."""

    @register_task
    class PadStack(Stack):
        name = "pad_stack_test"
        goal_marker = "pad"

    @register_task
    class BareStack(Stack):
        name = "bare_stack_test"
        goal_marker = None

    env = _construction("pad_stack_test", 2, seed=1)
    env.reset()
    pos = _marker_positions(env)
    assert pos[:, :2] == pytest.approx(env.goal[:, :2], abs=1e-9)
    assert pos[:, 2] == pytest.approx([TABLE_HEIGHT + 5e-4] * 2, abs=1e-6)
    bare = _construction("bare_stack_test", 2)
    assert mujoco.mj_name2id(bare.model, mujoco.mjtObj.mjOBJ_SITE, "target0") == -1


def test_playground_marker_shows_the_target():
    """PLAYGROUND's target marker shows the push target, and is hidden in free play."""
    env = PlaygroundEnv(task="push", seed=1)
    for _ in range(3):
        env.reset()
        assert env.data.mocap_pos[0, :2] == pytest.approx(env.goal, abs=1e-12)
    free = PlaygroundEnv(task="free_play", seed=1)
    assert free.model.geom_rgba[free.model.geom("target").id, 3] == 0.0
    assert env.model.geom_rgba[env.model.geom("target").id, 3] > 0.0


# ------------------------------------------------------------ sustained success
def _resting_block_successes(env: ConstructionEnv, steps: int) -> list[float]:
    env.reset()
    _set_blocks(env, env.goal)
    return [float(env.step(_zero())["next", SUCCESS]) for _ in range(steps)]


def test_stacking_and_pick_and_place_report_each_steps_success_at_once():
    """The envs report the step's own success; how long it must hold is the scoring's."""
    env = _construction("stack", 1, seed=0)
    assert _resting_block_successes(env, 3) == [1.0, 1.0, 1.0]
    env = _construction("pick_and_place", 1, seed=0)
    for _ in range(30):  # a goal on the table
        env.reset()
        if env.goal[0, 2] < env.height_offset + 1e-6:
            break
    _set_blocks(env, env.goal)
    assert [float(env.step(_zero())["next", SUCCESS]) for _ in range(2)] == [1.0, 1.0]


# ------------------------------------------------------------ forms
def test_push_reward_forms_switch_the_env_and_task_reward():
    """reward_form switches the env's and TaskReward.from_env's push reward (paper vs original)."""
    rewards = {}
    for form in ("paper", "original"):
        env = PlaygroundEnv(task="push", seed=5, reward_form=form)
        torch.manual_seed(0)
        td = env.rollout(10)
        nxt = td["next"]
        want = push_reward(nxt[OBJECTS_OBS][..., :2], nxt[OBJECTS_GOAL], form=form)
        torch.testing.assert_close(nxt["reward"][:, 0], want)
        module = TaskReward.from_env(env, members=False)
        torch.testing.assert_close(module(nxt.clone())["reward"], nxt["reward"])
        rewards[form] = nxt["reward"]
    assert not torch.allclose(rewards["paper"], rewards["original"])


def test_push_success_forms_switch_the_env():
    """success_form switches push success between the 0.35 L2 ball and the 0.35 box."""
    got = {}
    for form in ("paper", "original"):
        env = PlaygroundEnv(task="push", seed=0, success_form=form)
        for _ in range(20):  # the reset success uses the form too
            td = env.reset()
            want = push_success(td[OBJECTS_OBS][:, :2], td[OBJECTS_GOAL], form=form)
            assert td[SUCCESS].item() == pytest.approx(want.item())
        goal = env.goal
        d = np.where(goal > 0, -1.0, 1.0)  # towards the arena centre
        objects = [goal + d * 0.3, goal, goal + d * [1.2, 0.0], goal + d * [0.0, 1.2]]
        _place_playground(env, goal + d * 1.2, objects)
        out = env.step(TensorDict({ACTION: torch.zeros(2)}, []))["next"]
        want = push_success(out[OBJECTS_OBS][:, :2], out[OBJECTS_GOAL], form=form)
        assert out[SUCCESS].item() == pytest.approx(want.item())
        got[form] = out[SUCCESS].item()
    # (0.3, 0.3) off is outside the L2 ball (0.42) but inside the 0.35 box
    assert got == {"paper": pytest.approx(0.25), "original": pytest.approx(0.5)}


def test_throw_reward_forms_switch_the_env_and_task_reward():
    """Throw's reward_form switches the env and TaskReward; original uses the env's resting height."""
    for form in ("paper", "original"):
        env = _construction("throw", 2, seed=1, reward_form=form)
        td = env.rollout(4)["next"]
        want = throw_reward(
            td[OBJECTS_OBS], td[OBJECTS_GOAL], form=form, height_threshold=env.height_offset
        )
        torch.testing.assert_close(td["reward"][:, 0], want)
        module = TaskReward.from_env(env, members=False)
        torch.testing.assert_close(module(td.clone())["reward"], td["reward"])
    # The two forms differ on the same state: block 0 is 0.6 m above its site
    objects = torch.zeros(2, 12)
    objects[0, 2] = 0.6
    goal = torch.zeros(2, 3)
    goal[1, 0] = 0.5
    td = TensorDict(
        {AGENT_OBS: torch.zeros(10), OBJECTS_OBS: objects, OBJECTS_GOAL: goal}, []
    )
    paper = TaskReward("throw", env="construction", form="paper", members=False)(td.clone())["reward"]
    orig = TaskReward("throw", env="construction", form="original", members=False)(td)
    assert float(paper) == pytest.approx(-1.0, abs=1e-3)  # x-y only: block 0 is in
    assert float(orig["reward"]) == pytest.approx(-2.0, abs=1e-3)  # z beyond the tolerance


def test_custom_forms_are_passed_to_reward_and_success(scratch_registry):
    """A task's reward_forms / success_forms are the accepted forms and reach its functions."""

    @register_task
    class Formed(Task):
        name = "formed_test"
        env = "playground"
        num_objects = 1
        episode_steps = 5
        goal_dim = 2
        reward_forms = ("paper", "double")
        success_forms = ("paper", "always")

        def sample_goal(self, env, rng):
            return np.zeros((env.num_objects, 2))

        def reward(self, agent, objects, goal, *, form="paper", **context):
            r = -torch.linalg.vector_norm(objects[..., :2] - goal, dim=-1).sum(-1)
            return 2 * r if form == "double" else r

        def success(self, agent, objects, goal, *, form="paper"):
            return objects.new_full(objects.shape[:-2], 1.0 if form == "always" else 0.0)

    base = PlaygroundEnv(objects=("cube",), task="formed_test", seed=0).rollout(3)
    double = PlaygroundEnv(
        objects=("cube",), task="formed_test", seed=0, reward_form="double",
        success_form="always",
    ).rollout(3)  # fmt: skip
    torch.testing.assert_close(double["next", "reward"], 2 * base["next", "reward"])
    assert (base["next", SUCCESS] == 0).all() and (double["next", SUCCESS] == 1).all()
    assert (double[SUCCESS][0] == 1).all()  # the reset success too
    with pytest.raises(ValueError, match="valid: paper, double"):
        PlaygroundEnv(objects=("cube",), task="formed_test", reward_form="original")
    with pytest.raises(ValueError, match="valid: paper, always"):
        PlaygroundEnv(objects=("cube",), task="formed_test", success_form="original")
    module = TaskReward("formed_test", env="playground", form="double", members=False)
    torch.testing.assert_close(module(base["next"].clone())["reward"], 2 * base["next", "reward"])
    with pytest.raises(ValueError, match="unknown form 'original'"):
        TaskReward("formed_test", env="playground", form="original")


# ------------------------------------------------------------ constants and state context
@pytest.mark.parametrize(("env_name", "task"), GOAL_TASKS)
def test_task_reward_from_env_reproduces_the_env_reward(env_name, task):
    """TaskReward.from_env with reset_context on the pre-step state gives the env's reward."""
    env = PlaygroundEnv(task=task, seed=3) if env_name == "playground" else _construction(task, 3, seed=3)
    torch.manual_seed(3)
    td = env.rollout(12)
    module = TaskReward.from_env(env, members=False)
    assert module.task is env.task_def
    module.reset_context(td)  # each step's real state before the step
    out = module(td["next"].clone())["reward"]
    torch.testing.assert_close(out, td["next", "reward"], rtol=1e-5, atol=1e-5)


def test_flip_constant_is_the_initial_gripper_position():
    """Flip's shaping distance is to env.initial_gripper_pos, via the env and from_env."""
    env = _construction("flip", 2, seed=0)
    consts = get_task("construction", "flip").constants(env)
    assert consts["initial_gripper_pos"].tolist() == pytest.approx(env.initial_gripper_pos.tolist())
    module = TaskReward.from_env(env, members=False)
    agent = torch.zeros(10)
    agent[:3] = torch.as_tensor(env.initial_gripper_pos, dtype=torch.float32)
    goal = torch.zeros(2, 3)
    goal[:, 0] = math.pi / 2
    td = TensorDict({AGENT_OBS: agent, OBJECTS_OBS: torch.zeros(2, 12), OBJECTS_GOAL: goal}, [])
    torch.testing.assert_close(module(td.clone())["reward"], torch.tensor([-2.0]))
    td[AGENT_OBS][1] += 0.1
    torch.testing.assert_close(module(td)["reward"], torch.tensor([-2.0 - 1e-4]))
    # the env: after a step the reward shapes towards the same point
    env.reset()
    nxt = env.step(TensorDict({ACTION: torch.tensor([1.0, 0.0, 0.0, 0.0])}, []))["next"]
    init = torch.as_tensor(env.initial_gripper_pos, dtype=torch.float32)
    want = flip_reward(nxt[AGENT_OBS], nxt[OBJECTS_OBS], nxt[OBJECTS_GOAL], init)
    assert float(nxt["reward"]) == pytest.approx(float(want), abs=1e-6)
    assert float(want) < -2.0 - 1e-3 * 0.01  # the gripper did move away


def test_throw_constant_is_the_resting_height():
    """Throw's original-form z tolerance is the env's resting height."""
    env = _construction("throw", 2)
    assert get_task("construction", "throw").constants(env) == {
        "height_threshold": pytest.approx(env.height_offset)
    }
    # a block 0.3 m above its site: solved only when the tolerance is the height
    objects = torch.zeros(2, 12)
    objects[0, 2] = 0.3
    goal = torch.zeros(2, 3)
    td = TensorDict({AGENT_OBS: torch.zeros(10), OBJECTS_OBS: objects, OBJECTS_GOAL: goal}, [])
    low = TaskReward(
        "throw", env="construction", form="original", members=False,
        constants={"height_threshold": 0.2},
    )(td.clone())["reward"]  # fmt: skip
    high = TaskReward.from_env(env, form="original", members=False)(td)["reward"]
    assert float(high) > -0.01 and float(low) < -1.0


def test_stack_next_block_comes_from_the_real_state():
    """Stack's next block is counted at the real state given to reset_context (and by the env)."""
    env = _construction("stack", 2, seed=2)
    env.reset()
    g = env.goal
    _set_blocks(env, [g[0], g[0] + [0.0, 0.12, 0.0]])  # block 0 in place
    obs = env.step(_zero())["next"]
    state = {k: obs[k].expand(2, *obs[k].shape) for k in (AGENT_OBS, OBJECTS_OBS, OBJECTS_GOAL)}
    module = TaskReward.from_env(env)
    module.reset_context(state)
    assert module.context["next_block"].tolist() == [1, 1]
    assert num_solved_blocks(obs[OBJECTS_OBS], obs[OBJECTS_GOAL]).item() == 1
    # imagined: gripper right at block 1, block 1 not yet stacked -> only the sparse term
    imagined = {k: v.clone().unsqueeze(0) for k, v in state.items()}
    imagined[AGENT_OBS][..., :3] = imagined[OBJECTS_OBS][..., 1, :3]
    td = TensorDict(imagined, [1])
    torch.testing.assert_close(module(td.clone())["reward"], torch.tensor([[-1.0]]))
    # a context from a finished tower would shape towards the resting position instead
    done = {**state, OBJECTS_OBS: state[OBJECTS_OBS].clone()}
    done[OBJECTS_OBS][..., 1, :3] = done[OBJECTS_GOAL][..., 1, :]
    module.reset_context(done)
    assert module.context["next_block"].tolist() == [2, 2]
    assert float(module(td)["reward"]) < -1.0 - 0.01 * 1.0


def test_custom_constants_and_state_context_reach_the_reward(scratch_registry):
    """The env passes constants(env) and the pre-step state_context to reward; so does TaskReward."""

    @register_task
    class Probe(Task):
        name = "probe_test"
        env = "construction"
        num_objects = 1
        episode_steps = 20
        goal_dim = 3

        def sample_goal(self, env, rng):
            return np.zeros((env.num_objects, 3))

        def constants(self, env):
            return {"offset": 100.0 + env.num_objects}

        def state_context(self, agent, objects, goal):
            return {"prev_x": agent[..., 0].clone()}

        def reward(self, agent, objects, goal, *, form="paper", offset, prev_x, **context):
            return offset + 1000.0 * (agent[..., 0] - prev_x)

    env = _construction("probe_test", 1, seed=0)
    td = env.reset()
    xs = [float(td[AGENT_OBS][0])]
    rewards = []
    for _ in range(4):
        td = env.step(td.set(ACTION, torch.tensor([1.0, 0.0, 0.0, 0.0])))["next"]
        xs.append(float(td[AGENT_OBS][0]))
        rewards.append(float(td["reward"]))
    want = [101.0 + 1000.0 * (b - a) for a, b in zip(xs, xs[1:], strict=False)]
    assert rewards == pytest.approx(want, abs=2e-3)
    assert min(rewards) > 110.0  # the gripper moved: the context is the pre-step state
    module = TaskReward.from_env(env)
    assert module.task.uses_state_context
    state = {AGENT_OBS: torch.zeros(2, 10), OBJECTS_OBS: torch.zeros(2, 1, 12),
             OBJECTS_GOAL: torch.zeros(2, 1, 3)}  # fmt: skip
    module.reset_context(state)
    imagined = TensorDict({k: v.clone().unsqueeze(0) for k, v in state.items()}, [1])
    imagined[AGENT_OBS][..., 0] = 0.01
    torch.testing.assert_close(module(imagined)["reward"], torch.tensor([[111.0]]))


# ------------------------------------------------------------ planner settings
_PLANNER = {
    ("playground", "free_play"): (
        {"init_std": 0.8, "keep_elites": False, "shift_elites": False},
        {"init_std": 0.8, "keep_elites": False, "shift_elites": False,
         "fraction_elites_reused": 0.1},
    ),
    ("playground", "push"): (
        {"planning_horizon": 40, "init_std": 0.8},
        {"planning_horizon": 40, "init_std": 0.8},
    ),
    ("construction", "free_play"): ({}, {"init_std": 0.8}),
    ("construction", "stack"): (
        {"use_mean_actions": False, "cost_along_trajectory": "best"},
        {"use_mean_actions": False, "cost_along_trajectory": "best"},
    ),
    ("construction", "multitower"): (
        {"use_mean_actions": False, "cost_along_trajectory": "best"},
        {"use_mean_actions": False, "cost_along_trajectory": "best"},
    ),
    ("construction", "pick_and_place"): (
        {"cost_along_trajectory": "best"},
        {"cost_along_trajectory": "best", "shift_elites": False},
    ),
    ("construction", "throw"): (
        {"planning_horizon": 35, "noise_beta": 2.0},
        {"planning_horizon": 35, "noise_beta": 2.0},
    ),
    ("construction", "flip"): ({"use_mean_actions": False}, {"use_mean_actions": False}),
}  # fmt: skip
"""Tables S3/S4 (paper) and the original configs: the values that differ from ICEMConfig's."""


@pytest.mark.parametrize(("env", "task"), list(_PLANNER))
def test_planner_config_per_profile(env, task):
    """planner_config("paper"/"original") is Table S3 with the task's Table S4 / original values.

    The default is the original profile (the published numbers' settings).
    """
    paper, original = _PLANNER[(env, task)]
    t = get_task(env, task)
    assert t.planner_config() == ICEMConfig(profile="original", **original)
    assert t.planner_config() == ICEMConfig(**original)  # ICEMConfig's default profile too
    assert t.planner_config("original") == ICEMConfig(profile="original", **original)
    assert t.planner_config("paper") == ICEMConfig(profile="paper", **paper)


def test_planner_config_spot_values_and_overrides():
    """Key Table S3/S4 numbers, overrides win over the task's values, bad profiles fail."""
    pg = get_task("playground", "free_play").planner_config()
    assert (pg.init_std, pg.keep_elites, pg.shift_elites) == (0.8, False, False)
    cfp = get_task("construction", "free_play")
    assert cfp.planner_config("paper").init_std == 0.5
    assert cfp.planner_config("original").init_std == 0.8
    push = get_task("playground", "push").planner_config()
    assert (push.planning_horizon, push.init_std) == (40, 0.8)
    for name in ("stack", "multitower"):
        cfg = get_task("construction", name).planner_config()
        assert (cfg.use_mean_actions, cfg.cost_along_trajectory) == (False, "best")
        assert cfg.resolved().execute == "best"
    assert cfp.planner_config().init_std == 0.8  # the default: the original's
    pnp = get_task("construction", "pick_and_place")
    assert pnp.planner_config().cost_along_trajectory == "best"
    assert not pnp.planner_config().shift_elites and not pnp.planner_config("original").shift_elites
    assert pnp.planner_config("paper").shift_elites
    throw = get_task("construction", "throw").planner_config()
    assert (throw.planning_horizon, throw.noise_beta) == (35, 2.0)
    assert not get_task("construction", "flip").planner_config().use_mean_actions
    over = get_task("playground", "push").planner_config("original", planning_horizon=12)
    assert (over.planning_horizon, over.init_std, over.profile) == (12, 0.8, "original")
    over = get_task("playground", "push").planner_config("paper", planning_horizon=12)
    assert (over.planning_horizon, over.init_std, over.profile) == (12, 0.8, "paper")
    with pytest.raises(ValueError, match="unknown profile"):
        get_task("playground", "push").planner_config("fast")


# ------------------------------------------------------------ registry
def test_registry_lists_the_builtin_tasks():
    """task_names lists each env's tasks, and get_task returns them."""
    for env, names in BUILTIN.items():
        assert set(names) <= set(task_names(env))
        for name in names:
            t = get_task(env, name)
            assert (t.env, t.name) == (env, name)
    assert "construction/stack" in task_names() and "playground/push" in task_names()


def test_unknown_task_names_list_the_known_ones():
    """An unknown task name fails naming the env's known tasks (get_task, envs, TaskReward)."""
    with pytest.raises(ValueError, match="unknown construction task 'juggle'") as err:
        get_task("construction", "juggle")
    assert all(name in str(err.value) for name in BUILTIN["construction"])
    with pytest.raises(ValueError, match=r"unknown playground task 'stack'; known: .*push"):
        PlaygroundEnv(task="stack")
    with pytest.raises(ValueError, match=r"unknown construction task 'push'; known: .*flip"):
        ConstructionEnv(task="push")
    with pytest.raises(ValueError, match="unknown playground task 'throw'"):
        TaskReward("throw", env="playground")


def test_task_of_the_other_env_is_rejected():
    """A CONSTRUCTION Task given to PlaygroundEnv (or vice versa) is rejected."""
    with pytest.raises(ValueError, match="not a PLAYGROUND task"):
        PlaygroundEnv(task=get_task("construction", "stack"))
    with pytest.raises(ValueError, match="not a CONSTRUCTION task"):
        ConstructionEnv(task=get_task("playground", "push"))


def test_envs_accept_a_task_instance():
    """Envs accept a Task instance: env.task is its name and env.task_def the instance."""
    stack = get_task("construction", "stack")
    env = _construction(stack, 2)
    assert env.task == "stack" and env.task_def is stack
    push = get_task("playground", "push")
    env = PlaygroundEnv(task=push, seed=0)
    assert env.task == "push" and env.task_def is push


def test_register_task_rejects_bad_and_duplicate_tasks(scratch_registry):
    """register_task rejects duplicates, missing attributes, unknown envs and bad planner values."""
    with pytest.raises(ValueError, match="already exists"):

        @register_task
        class AnotherPush(Task):
            name = "push"
            env = "playground"
            num_objects = 4
            episode_steps = 10

    assert type(get_task("playground", "push")).__name__ == "Push"
    with pytest.raises(ValueError, match="episode_steps"):

        @register_task
        class NoLength(Task):
            name = "no_length_test"
            env = "playground"
            num_objects = 4

    with pytest.raises(ValueError, match="env must be one of"):

        @register_task
        class Elsewhere(Task):
            name = "elsewhere_test"
            env = "kitchen"
            num_objects = 4
            episode_steps = 10

    with pytest.raises(ValueError, match="init_std"):

        @register_task
        class BadPlanner(Task):
            name = "bad_planner_test"
            env = "playground"
            num_objects = 4
            episode_steps = 10
            planner = {"init_std": -1.0}

    for name in ("no_length_test", "elsewhere_test", "bad_planner_test"):
        assert name not in task_names("playground")

    @register_task
    class SameNameOtherEnv(Task):  # names are unique per env only
        name = "push"
        env = "construction"
        num_objects = 2
        episode_steps = 10

    assert get_task("construction", "push").env == "construction"


# ------------------------------------------------------------ user-defined tasks
def test_user_task_end_to_end_in_construction(scratch_registry):
    """A registered user task drives the env's goals, reward, success, length and TaskReward."""

    @register_task
    class Lift(Task):
        name = "lift_test"
        env = "construction"
        num_objects = 2
        episode_steps = 7
        goal_dim = 3
        scoring = "max"
        goal_marker = "sphere"

        def sample_goal(self, env, rng):
            goals = np.repeat(env.initial_gripper_pos[None], env.num_objects, axis=0)
            goals[:, 0] += rng.uniform(-0.1, 0.1, env.num_objects)
            goals[:, 1] += 0.2 * np.arange(env.num_objects) - 0.1
            goals[:, 2] = env.height_offset
            return goals

        def reward(self, agent, objects, goal, *, form="paper", **context):
            return -torch.linalg.vector_norm(objects[..., :3] - goal, dim=-1).sum(-1)

        def success(self, agent, objects, goal, *, form="paper"):
            close = torch.linalg.vector_norm(objects[..., :3] - goal, dim=-1) < 0.05
            return close.to(objects.dtype).mean(-1)

    assert "lift_test" in task_names("construction")
    env = _construction("lift_test", 2, seed=0)
    assert env.max_episode_steps == 7 and env.task_def is get_task("construction", "lift_test")
    torch.manual_seed(0)
    td = env.rollout(20, break_when_any_done=True)
    assert td.shape == (7,)
    goal = td[OBJECTS_GOAL][0].double().numpy()
    g0 = env.initial_gripper_pos
    assert goal[:, 1] == pytest.approx(g0[1] + np.array([-0.1, 0.1]), abs=1e-6)
    assert goal[:, 2] == pytest.approx([env.height_offset] * 2, abs=1e-6)
    assert np.all(np.abs(goal[:, 0] - g0[0]) <= 0.1) and goal[0, 0] != goal[1, 0]
    assert _marker_positions(env) == pytest.approx(env.goal, abs=1e-6)
    nxt = td["next"]
    dist = torch.linalg.vector_norm(nxt[OBJECTS_OBS][..., :3] - nxt[OBJECTS_GOAL], dim=-1)
    torch.testing.assert_close(nxt["reward"][:, 0], -dist.sum(-1))
    torch.testing.assert_close(nxt[SUCCESS][:, 0], (dist < 0.05).float().mean(-1))
    env.reset()
    _set_blocks(env, [env.goal[0], env.goal[1] + [0.0, 0.1, 0.0]])
    assert float(env.step(_zero())["next", SUCCESS]) == pytest.approx(0.5)
    # the same reward on imagined states [B, E, ...]
    module = TaskReward("lift_test", env="construction")
    imagined = TensorDict(
        {AGENT_OBS: nxt[AGENT_OBS].unsqueeze(1).expand(7, 3, 10),
         OBJECTS_OBS: nxt[OBJECTS_OBS].unsqueeze(1).expand(7, 3, 2, 12),
         OBJECTS_GOAL: nxt[OBJECTS_GOAL].unsqueeze(1).expand(7, 3, 2, 3)},
        [7],
    )  # fmt: skip
    torch.testing.assert_close(module(imagined)["reward"], nxt["reward"])
    assert TaskReward.from_env(env).task.name == "lift_test"


def test_user_task_end_to_end_in_playground(scratch_registry):
    """A registered PLAYGROUND user task: per-object goals, reward, reset success and marker."""

    @register_task
    class Corners(Task):
        name = "corners_test"
        env = "playground"
        num_objects = 2
        episode_steps = 30
        goal_dim = 2

        def sample_goal(self, env, rng):
            sign = rng.choice([-1.0, 1.0], size=(env.num_objects, 2))
            return 1.5 * sign

        def reward(self, agent, objects, goal, *, form="paper", **context):
            return -(objects[..., :2] - goal).abs().sum((-1, -2))

        def success(self, agent, objects, goal, *, form="paper"):
            return ((objects[..., :2] - goal).abs().amax(-1) < 0.5).to(objects.dtype).mean(-1)

    env = PlaygroundEnv(objects=("cube", "cylinder"), task="corners_test", seed=0)
    assert env.max_episode_steps == 30
    corners = set()
    for _ in range(10):
        td = env.reset()
        goal = td[OBJECTS_GOAL]
        assert goal.shape == (2, 2) and (goal.abs() == 1.5).all()
        assert env.data.mocap_pos[0, :2] == pytest.approx(goal[0].double().numpy())
        corners.update(tuple(g) for g in goal.tolist())
    assert len(corners) == 4
    _place_playground(env, [0.0, 0.0], [goal[0].tolist(), [0.0, 1.0]])
    out = env.step(TensorDict({ACTION: torch.zeros(2)}, []))["next"]
    assert out[SUCCESS].item() == pytest.approx(0.5)
    want = -(out[OBJECTS_OBS][:, :2] - out[OBJECTS_GOAL]).abs().sum()
    assert out["reward"].item() == pytest.approx(want.item(), abs=1e-6)
    module = TaskReward.from_env(env, members=False)
    torch.testing.assert_close(module(out.clone())["reward"], out["reward"])


def test_construction_success_form_and_success_at_reset(scratch_registry):
    """ConstructionEnv passes success_form to the task, and reports success at reset too."""

    @register_task
    class Near(Task):
        name, env = "near_test", "construction"
        num_objects, episode_steps, goal_dim = 2, 5, 3
        success_forms = ("paper", "lenient")

        def sample_goal(self, env, rng):
            return np.zeros((env.num_objects, 3))

        def success(self, agent, objects, goal, *, form="paper"):
            value = 1.0 if form == "lenient" else 0.25
            return objects.new_full(objects.shape[:-2], value)

    assert float(_construction("near_test", 2).reset()[SUCCESS]) == 0.25
    lenient = _construction("near_test", 2, success_form="lenient")
    assert float(lenient.reset()[SUCCESS]) == 1.0
    assert float(lenient.rollout(2)["next", SUCCESS][-1]) == 1.0
    with pytest.raises(ValueError, match="success_form"):
        _construction("near_test", 2, success_form="strict")
    # A sustained-success task has not held anything at reset.
    assert float(_construction("stack", 2).reset()[SUCCESS]) == 0.0


def test_stacking_success_through_the_registry_is_the_papers_2_cm():
    """The task the env and the evaluation use (not the helper): 1.5 cm off succeeds, 3 cm fails."""
    task = get_task("construction", "stack")
    goal = torch.tensor([[1.3, 0.75, 0.425], [1.3, 0.75, 0.475]])
    for offset, solved in ((0.015, 1.0), (0.03, 0.0)):
        objects = torch.zeros(2, 12)
        objects[:, :3] = goal
        objects[1, 0] += offset  # the top block off its goal
        assert task.success(torch.zeros(10), objects, goal).item() == solved, offset


@pytest.mark.parametrize("env_name, task", [("playground", "push"), ("construction", "throw"),
                                            ("construction", "stack"), ("robodesk", "open_slide")])
def test_envs_and_task_rewards_default_to_the_published_forms_as_the_recipes(env_name, task):
    """A library user's env and planning reward score a model as zero_shot.py does."""
    from ceeus_torchrl.envs import ENV_CLASSES

    definition = get_task(env_name, task)
    env = ENV_CLASSES[env_name](task=task, seed=0)
    assert (env.reward_form, env.success_form) == (definition.published_reward_form,
                                                   definition.published_success_form)
    assert TaskReward(task, env=env_name).module.form == definition.published_reward_form
    env.close()
