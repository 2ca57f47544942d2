"""Tests of ConstructionEnv, the Fetch asset loading and the construction task rewards."""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from ceeus_torchrl.envs import ConstructionEnv
from ceeus_torchrl.envs.construction import ORIGINAL_GRIPPER_INIT, mat2euler
from ceeus_torchrl.envs.fetch_assets import (
    BASE_BODIES_WITHOUT_CONTACT,
    apply_mujoco2_semantics,
    construction_scene_xml,
    fetch_assets,
)
from ceeus_torchrl.keys import (
    ACTION,
    AGENT_OBS,
    OBJECTS_GOAL,
    OBJECTS_OBS,
    OBJECTS_STATIC,
)
from ceeus_torchrl.metrics import episode_score
from ceeus_torchrl.tasks import get_task, task_names
from ceeus_torchrl.tasks.flip import flip_reward, flip_success
from ceeus_torchrl.tasks.pick_and_place import (
    pick_and_place_reward,
    pick_and_place_success,
)
from ceeus_torchrl.tasks.stack import num_solved_blocks, stack_reward, stack_success
from ceeus_torchrl.tasks.throw import (
    MANIPULABILITY_RADIUS,
    ROBOT_BASE_XY,
    throw_reward,
    throw_success,
)

TASKS = ("free_play", "stack", "multitower", "pick_and_place", "throw", "flip")
"""The built-in CONSTRUCTION tasks."""

H = 0.4246  # resting block-centre z


def _act(a) -> TensorDict:
    return TensorDict({ACTION: torch.as_tensor(a, dtype=torch.float32)}, [])


def _set_blocks(env: ConstructionEnv, positions, quats=None) -> None:
    """Write block poses (zero velocity) into the simulator."""
    d = env.data
    for i, adr in enumerate(env._object_qpos):
        d.qpos[adr : adr + 3] = positions[i]
        d.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0) if quats is None else quats[i]
        dof = env.model.jnt_dofadr[
            env.model.body_jntadr[env.model.body(f"object{i}").id]
        ]
        d.qvel[dof : dof + 6] = 0.0
    mujoco.mj_forward(env.model, d)


def _objects(positions, eulers=None) -> torch.Tensor:
    positions = torch.as_tensor(positions, dtype=torch.float32)
    obj = torch.zeros(*positions.shape[:-1], 12)
    obj[..., :3] = positions
    if eulers is not None:
        obj[..., 3:6] = torch.as_tensor(eulers, dtype=torch.float32)
    return obj


# ----------------------------------------------------------------- layout
@pytest.mark.parametrize("n", [1, 4, 6])
def test_keys_and_dimensions(n):
    """Model sizes, observation keys and shapes for 1, 4 and 6 blocks."""
    env = ConstructionEnv(num_blocks=n, task="stack", seed=0)
    assert (
        env.model.nq == 15 + 7 * n and env.model.nv == 15 + 6 * n and env.model.nu == 2
    )
    assert env.n_substeps == 20 and env.dt == pytest.approx(0.04)
    td = env.reset()
    assert td[AGENT_OBS].shape == (10,)
    assert td[OBJECTS_OBS].shape == (n, 12)
    assert td[OBJECTS_GOAL].shape == (n, 3)
    assert td["objects"].batch_size == torch.Size([n])
    assert OBJECTS_STATIC not in td.keys(True)
    assert env.action_spec.shape == (4,)
    roll = env.rollout(3)
    assert roll["next", "objects", "observation"].shape == (3, n, 12)
    assert roll["next", "success"].shape == (3, 1)
    assert roll["next", "reward"].shape == (3, 1)


def test_free_play_has_no_goal_and_zero_reward():
    """Free play: four blocks, 100 steps, no goal, zero reward and success."""
    env = ConstructionEnv(task="free_play", seed=0)
    assert env.max_episode_steps == 100 and env.num_objects == 4
    td = env.rollout(4)
    assert OBJECTS_GOAL not in td.keys(True)
    assert torch.all(td["next", "reward"] == 0) and torch.all(
        td["next", "success"] == 0
    )


def test_default_episode_lengths_and_truncation():
    """Each task's episode length is the env default, and episodes truncate there."""
    expected = {
        "free_play": 100,
        "stack": 600,
        "multitower": 600,
        "pick_and_place": 400,
        "throw": 200,
        "flip": 500,
    }
    assert set(expected) <= set(task_names("construction"))
    for task, steps in expected.items():
        for n in (1, 4, 8):
            assert get_task("construction", task).episode_length(n) == steps
        env = ConstructionEnv(num_blocks=2, task=task, seed=0, backend="simple")
        assert env.max_episode_steps == steps
    env = ConstructionEnv(num_blocks=1, task="throw", max_episode_steps=3, seed=0)
    td = env.rollout(10, break_when_any_done=True)
    assert td.shape == (3,) and bool(td["next", "truncated"][-1])


def test_scene_assets_and_porting_fixes():
    """The Fetch assets load from the package cache with the MuJoCo porting fixes applied."""
    assets = fetch_assets()
    xml = construction_scene_xml(2)
    assert f'file="{assets.robot_xml}"' in xml and f'file="{assets.shared_xml}"' in xml
    assert os.path.isabs(assets.robot_xml) and os.path.isabs(assets.meshdir)
    repo = Path(__file__).resolve().parents[2]
    assert not list(repo.glob("ceeus_torchrl/**/*.stl")) and not list(
        repo.glob("ceeus_torchrl/**/*.xml")
    )
    env = ConstructionEnv(num_blocks=2, seed=0)
    m = env.model
    for j in range(m.njnt):
        name = m.joint(j).name
        if name.startswith("robot0:"):
            assert bool(m.jnt_limited[j]) == ("gripper_finger" in name), name
    assert m.eq_data[0, 3:10] == pytest.approx([0, 0, 0, 1, 0, 0, 0])
    # Table plane at z = 0.4, blocks 5 cm / 2 kg.
    assert m.geom("table0").type[0] == int(mujoco.mjtGeom.mjGEOM_PLANE)
    assert env.data.geom_xpos[m.geom("table0").id][2] == pytest.approx(0.4)
    assert m.geom_size[m.geom("object0").id] == pytest.approx([0.025] * 3)
    assert m.body("object1").mass[0] == pytest.approx(2.0)


def _base_geoms(model) -> list[np.ndarray]:
    return [np.flatnonzero(model.geom_bodyid == model.body(body).id)
            for body in BASE_BODIES_WITHOUT_CONTACT]


def test_base_contacts_kept_by_default_and_removable():
    """The below-table robot-base contacts are kept, as the original (D28), unless disabled."""
    kept = ConstructionEnv(num_blocks=2, seed=0).model
    for geoms in _base_geoms(kept):
        assert len(geoms) and kept.geom_contype[geoms].any() and kept.geom_conaffinity[geoms].any()
    removed = ConstructionEnv(num_blocks=2, seed=0, disable_base_contacts=True).model
    for geoms in _base_geoms(removed):
        assert (
            len(geoms)
            and not removed.geom_contype[geoms].any()
            and not removed.geom_conaffinity[geoms].any()
        )
    # The other robot geoms keep their contacts either way.
    gripper = np.flatnonzero(removed.geom_bodyid == removed.body("robot0:r_gripper_finger_link").id)
    assert len(gripper) and removed.geom_contype[gripper].any()
    # The porting function itself: kept by default, removed on request.
    model = mujoco.MjModel.from_xml_string(construction_scene_xml(2))
    apply_mujoco2_semantics(model)
    assert all(model.geom_contype[g].any() for g in _base_geoms(model))
    apply_mujoco2_semantics(model, disable_base_contacts=True)
    assert not any(model.geom_contype[g].any() for g in _base_geoms(model))


def test_one_time_setup_matches_reference():
    """The one-time setup puts the gripper and blocks where the original does."""
    env = ConstructionEnv(num_blocks=4, seed=0)  # base contacts kept, as the original
    removed = ConstructionEnv(num_blocks=4, seed=0, disable_base_contacts=True)
    # Hard-coded MuJoCo 2.0 value of the original, within 5 mm (either way).
    for e in (env, removed):
        assert (
            np.abs(e.initial_gripper_pos - np.array(ORIGINAL_GRIPPER_INIT)).max() < 5e-3
        )
        assert e.height_offset == pytest.approx(0.4245, abs=1e-3)
    # With the below-table base contacts kept (the default), the reference reproduction
    # (MuJoCo 4.0.1, plane table, unlimited arm joints) is matched to 1 mm.
    assert env.initial_gripper_pos == pytest.approx([1.3439, 0.7491, 0.5325], abs=1e-3)
    full = ConstructionEnv(num_blocks=4, seed=0, disable_base_contacts=False)
    np.testing.assert_array_equal(full.initial_gripper_pos, env.initial_gripper_pos)
    assert removed.initial_gripper_pos == pytest.approx([1.3419, 0.7491, 0.5348], abs=1e-3)

    def base_contacts(e):
        bodies = {e.model.body(b).id for b in BASE_BODIES_WITHOUT_CONTACT}
        return sum(
            int(e.model.geom_bodyid[c.geom1]) in bodies
            or int(e.model.geom_bodyid[c.geom2]) in bodies
            for c in e.data.contact[: e.data.ncon]
        )

    env.reset(), removed.reset()
    assert base_contacts(removed) == 0 and base_contacts(env) >= 10


def test_reset_distribution():
    """Blocks reset within 0.15 of the gripper, 0.1 from it and 0.06 apart, at rest."""
    env = ConstructionEnv(num_blocks=6, task="free_play", seed=3)
    g = env.initial_gripper_pos
    for _ in range(5):
        td = env.reset()
        pos = td[OBJECTS_OBS][:, :3].double().numpy()
        assert np.all(np.abs(pos[:, :2] - g[:2]) <= 0.15 + 1e-6)
        assert np.all(np.linalg.norm(pos[:, :2] - g[:2], axis=1) >= 0.1 - 1e-6)
        dists = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1) + np.eye(6)
        assert dists.min() >= 0.06 - 1e-6
        assert pos[:, 2] == pytest.approx([env.height_offset] * 6, abs=1e-5)
        assert float(td[OBJECTS_OBS][:, 3:].abs().max()) < 1e-2
        assert td[AGENT_OBS][:3].double().numpy() == pytest.approx(g, abs=1e-6)


def test_seeding_reproduces_resets_goals_and_trajectories():
    """The same seed reproduces resets, goals and trajectories; set_seed restarts the stream."""
    def run(env):
        td = env.reset()
        out = [td[OBJECTS_OBS].clone(), td[OBJECTS_GOAL].clone()]
        for a in ([1, 0, 0, 1], [0, 1, -1, -1], [0.3, -0.5, 0.2, 0.5]):
            td.set(ACTION, torch.tensor(a, dtype=torch.float32))
            td = step_mdp(env.step(td))
            out += [td[AGENT_OBS].clone(), td[OBJECTS_OBS].clone()]
        return out

    a = run(ConstructionEnv(num_blocks=3, task="pick_and_place", seed=7))
    b = run(ConstructionEnv(num_blocks=3, task="pick_and_place", seed=7))
    c = run(ConstructionEnv(num_blocks=3, task="pick_and_place", seed=8))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not torch.equal(a[0], c[0])
    env = ConstructionEnv(num_blocks=3, task="pick_and_place")
    env.set_seed(7)
    assert all(torch.equal(x, y) for x, y in zip(a, run(env), strict=True))


# ----------------------------------------------------------------- action
def test_gripper_moves_about_3cm_per_step_and_fingers_respond():
    """Full actions move the gripper about 3 cm per step and open or close the fingers."""
    env = ConstructionEnv(num_blocks=1, task="free_play", seed=0)
    td = env.reset()
    for axis, sign in ((0, 1.0), (1, -1.0), (2, 1.0)):
        steps = []
        for _ in range(6):
            a = [0.0, 0.0, 0.0, 0.0]
            a[axis] = sign
            before = td[AGENT_OBS][:3].clone()
            td = step_mdp(env.step(td.set(ACTION, torch.tensor(a))))
            steps.append(float(sign * (td[AGENT_OBS][axis] - before[axis])))
        assert all(0.024 < s < 0.038 for s in steps[1:]), (axis, steps)
    q0 = td[AGENT_OBS][3:5].clone()
    for _ in range(3):
        td = step_mdp(env.step(td.set(ACTION, torch.tensor([0.0, 0.0, 0.0, 1.0]))))
    assert torch.all(td[AGENT_OBS][3:5] > q0 + 0.01)
    for _ in range(5):
        td = step_mdp(env.step(td.set(ACTION, torch.tensor([0.0, 0.0, 0.0, -1.0]))))
    assert torch.all(td[AGENT_OBS][3:5] < 0.005)


def test_observation_velocities_are_scaled_by_dt():
    """Observed velocities are multiplied by dt."""
    env = ConstructionEnv(num_blocks=1, task="free_play", seed=0)
    td = env.reset()
    prev = td[AGENT_OBS][:3].clone()
    for _ in range(4):
        td = step_mdp(env.step(td.set(ACTION, torch.tensor([1.0, 0.0, 0.0, 0.0]))))
    # grip velocity x dt ~ displacement per step
    step = float(td[AGENT_OBS][0] - prev[0]) / 4
    assert float(td[AGENT_OBS][5]) == pytest.approx(step, rel=0.35)


def test_mat2euler_matches_intrinsic_xyz():
    """mat2euler gives intrinsic XYZ angles as scipy does."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b, c = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        ca, sa, cb, sb, cc, sc = (
            math.cos(a),
            math.sin(a),
            math.cos(b),
            math.sin(b),
            math.cos(c),
            math.sin(c),
        )
        rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
        ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
        rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
        assert mat2euler(rx @ ry @ rz) == pytest.approx([a, b, c], abs=1e-9)
    scipy_rot = pytest.importorskip("scipy.spatial.transform").Rotation
    mats = scipy_rot.random(16, random_state=1).as_matrix()
    assert mat2euler(mats) == pytest.approx(
        scipy_rot.from_matrix(mats).as_euler("XYZ"), abs=1e-9
    )


# ----------------------------------------------------------------- goals
def test_goal_sampling_per_task():
    """Stack, multitower, throw, flip and pick & place goals follow their samplers' geometry."""
    for seed in range(4):
        env = ConstructionEnv(num_blocks=4, task="stack", seed=seed)
        env.reset()
        g, h, g0 = env.goal, env.height_offset, env.initial_gripper_pos
        assert np.allclose(g[:, :2], g[0, :2]) and g[:, 2] == pytest.approx(
            h + 0.05 * np.arange(4)
        )
        assert np.all(np.abs(g[0, :2] - (g0[:2] + [-0.05, 0.0])) <= 0.15 + 1e-9)

        env = ConstructionEnv(num_blocks=4, task="multitower", seed=seed)
        env.reset()
        g = env.goal
        assert np.allclose(g[0, :2], g[2, :2]) and np.allclose(g[1, :2], g[3, :2])
        assert np.linalg.norm(g[0, :2] - g[1, :2]) >= 0.06
        assert g[:, 2] == pytest.approx([h, h, h + 0.05, h + 0.05])

        env = ConstructionEnv(num_blocks=4, task="throw", seed=seed)
        env.reset()
        g = env.goal
        r = np.linalg.norm(g[:, :2] - np.array(ROBOT_BASE_XY), axis=1)
        assert np.all(
            (r >= MANIPULABILITY_RADIUS + 0.16) & (r <= MANIPULABILITY_RADIUS + 0.2)
        )
        assert np.all(g[:, 0] > 1.4) and g[:, 2] == pytest.approx([h] * 4)

    env = ConstructionEnv(num_blocks=6, task="multitower", seed=0)
    env.reset()
    assert len({tuple(np.round(x, 6)) for x in env.goal[:, :2]}) == 3
    env = ConstructionEnv(num_blocks=2, task="flip", seed=0)
    env.reset()
    assert env.goal == pytest.approx(np.array([[math.pi / 2, 0, 0]] * 2))

    env = ConstructionEnv(num_blocks=3, task="pick_and_place", seed=0)
    h = env.height_offset
    in_air = 0
    for _ in range(20):
        env.reset()
        g = env.goal
        assert g[:2, 2] == pytest.approx([h, h])
        assert h - 1e-9 <= g[2, 2] <= h + 0.45
        in_air += g[2, 2] > h + 0.09
        xy = g[:, :2]
        assert (
            np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(3)
        ).min() > 0.071
    assert 3 <= in_air <= 17


# ----------------------------------------------------------------- rewards
def test_stack_reward_and_success_on_a_built_tower():
    """Stack reward and success on built towers, including the D17 shaping mask."""
    goal = torch.tensor([[1.3, 0.7, H], [1.3, 0.7, H + 0.05], [1.3, 0.7, H + 0.1]])
    objects = _objects(goal)
    agent = torch.zeros(10)
    agent[:3] = torch.tensor([1.3, 0.7, 0.7])
    assert float(stack_success(objects, goal)) == 1.0
    assert int(num_solved_blocks(objects, goal)) == 3
    # Complete: shaping towards the resting position (0, 0, 0).
    rest = float(torch.linalg.vector_norm(agent[:3]))
    assert float(stack_reward(agent, objects, goal, 3)) == pytest.approx(-0.01 * rest)
    # Top block off by 3 cm: one unsolved, shaping towards block k = 2.
    off = objects.clone()
    off[2, 0] += 0.03
    assert float(stack_success(off, goal)) == 0.0
    d = float(torch.linalg.vector_norm(agent[:3] - off[2, :3]))
    assert float(stack_reward(agent, off, goal, 2)) == pytest.approx(
        -1.0 - 0.01 * d, rel=1e-5
    )
    # Masking: more blocks solved than at the real state -> no shaping.
    assert float(stack_reward(agent, objects, goal, 1)) == 0.0
    assert float(stack_reward(agent, objects, goal, 1, mask_shaping=False)) < 0.0


def test_pick_and_place_reward_and_success():
    """Pick & place reward -sum max(d, 0.025) and success at 0.05."""
    goal = torch.tensor([[1.3, 0.7, H], [1.2, 0.8, H + 0.2]])
    objects = _objects(goal + torch.tensor([[0.01, 0.0, 0.0], [0.0, 0.04, 0.0]]))
    assert float(pick_and_place_reward(objects, goal)) == pytest.approx(
        -(0.025 + 0.04), abs=1e-6
    )
    assert float(pick_and_place_success(objects, goal)) == 1.0
    objects[1, 1] += 0.02
    assert float(pick_and_place_success(objects, goal)) == 0.5


def test_throw_reward_forms_and_success_in_a_goal_site():
    """Throw reward in both forms and success inside the 0.2 x 0.2 site."""
    goal = torch.tensor([[1.6, 0.9, H], [1.5, 0.3, H]])
    objects = _objects([[1.6 + 0.09, 0.9 - 0.05, H], [1.2, 0.3, H]])
    assert float(throw_success(objects, goal)) == 0.5
    paper = (math.exp(-0.045) - 1 + math.exp(-0.025) - 1) + (math.exp(-0.15) - 1 + 0.0)
    assert float(throw_reward(objects, goal)) == pytest.approx(
        -1 + 1e-3 * paper, abs=1e-6
    )
    # Original: dense term flat inside the site, includes z with tolerance h.
    orig = float(throw_reward(objects, goal, form="original", height_threshold=H))
    flat = (1 - math.exp(-0.05)) * 2 / 3 + (1 - math.exp(-0.5 * H)) / 3
    far = ((1 - math.exp(-0.15)) + (1 - math.exp(-0.05)) + (1 - math.exp(-0.5 * H))) / 3
    assert orig == pytest.approx(-(1 + 1e-3 * (flat + far)), abs=1e-6)
    with pytest.raises(ValueError, match="form"):
        throw_reward(objects, goal, form="bogus")


def test_flip_reward_and_success_on_a_flipped_block():
    """Flip success counts only +90 deg; reward has the initial-gripper shaping."""
    goal = torch.tensor([[math.pi / 2, 0, 0]] * 3)
    objects = _objects(
        torch.zeros(3, 3),
        [[math.pi / 2 - 0.05, 0.3, 1.0], [-math.pi / 2, 0, 0], [0, 0, 0]],
    )
    init = torch.tensor([1.34, 0.75, 0.53])
    agent = torch.zeros(10)
    agent[:3] = init + torch.tensor([0.0, 0.1, 0.0])
    assert float(flip_success(objects, goal)) == pytest.approx(1 / 3)
    assert float(flip_reward(agent, objects, goal, init)) == pytest.approx(
        -2 - 1e-3 * 0.1, abs=1e-6
    )


def test_reward_functions_broadcast_over_leading_dims():
    """The block reward and success functions broadcast and reject bad shapes."""
    B, E, N = 5, 3, 4
    objects = torch.randn(B, E, N, 12)
    agent = torch.randn(B, E, 10)
    goal = torch.randn(N, 3)
    k = torch.tensor([0, 1, 2, 3, 4])[:, None]
    r = stack_reward(agent, objects, goal, k)
    assert r.shape == (B, E)
    for b in range(B):
        for e in range(E):
            ref = stack_reward(agent[b, e], objects[b, e], goal, int(k[b, 0]))
            assert float(r[b, e]) == pytest.approx(float(ref), abs=1e-6)
    assert pick_and_place_reward(objects, goal).shape == (B, E)
    assert throw_reward(objects, goal).shape == (B, E)
    assert throw_reward(objects, goal, form="original").shape == (B, E)
    assert flip_reward(agent, objects, goal, torch.zeros(3)).shape == (B, E)
    for fn in (stack_success, pick_and_place_success, throw_success, flip_success):
        assert fn(objects, goal.expand(B, E, N, 3)).shape == (B, E)
    with pytest.raises(ValueError, match="goal"):
        pick_and_place_reward(objects, torch.zeros(N + 1, 3))
    with pytest.raises(ValueError, match="objects"):
        pick_and_place_reward(torch.zeros(N, 3), goal)


# ------------------------------------------------ env success on built states
def test_env_stack_success_is_the_steps_own_and_the_episode_needs_a_stable_tower():
    """The env reports the tower at each step; the episode scores 1 once it stood > 5 steps."""
    env = ConstructionEnv(num_blocks=2, task="stack", seed=1)
    env.reset()
    _set_blocks(env, env.goal)
    succ, rewards = [], []
    for _ in range(8):
        td = env.step(_act([0, 0, 0, 0]))
        succ.append(float(td["next", "success"]))
        rewards.append(float(td["next", "reward"]))
    assert succ == [1.0] * 8
    assert episode_score(torch.tensor(succ[:6]), "tower").item() == 0.0  # 5 held pairs
    assert episode_score(torch.tensor(succ), "tower").item() == 1.0
    # All blocks in place since the first step: the reward has only the shaping term.
    assert all(-0.03 < r <= 0.0 for r in rewards)
    # Knock the top block away: success drops at once.
    _set_blocks(env, [env.goal[0], env.goal[0] + [0.1, 0.0, -0.05]])
    td = env.step(_act([0, 0, 0, 0]))
    assert float(td["next", "success"]) == 0.0


def test_env_stack_reward_uses_blocks_solved_before_the_step():
    """The env's stack reward aims the shaping at the block after those solved before the step."""
    env = ConstructionEnv(num_blocks=2, task="stack", seed=2)
    env.reset()
    far = env.goal[0] + [0.0, 0.12, 0.0]
    _set_blocks(env, [env.goal[0], far])
    env.sync_task_state()
    td = env.step(_act([0, 0, 0, 0]))["next"]
    grip = td[AGENT_OBS][:3]
    expected = -1.0 - 0.01 * float(
        torch.linalg.vector_norm(grip - td[OBJECTS_OBS][1, :3])
    )
    assert float(td["reward"]) == pytest.approx(expected, abs=1e-5)


def test_env_throw_and_flip_success_on_built_states():
    """The env scores throw and flip success on hand-built states."""
    env = ConstructionEnv(num_blocks=2, task="throw", seed=0)
    env.reset()
    g = env.goal
    _set_blocks(env, [g[0] + [0.05, -0.05, 0.0], g[1] + [0.0, 0.15, 0.0]])
    td = env.step(_act([0, 0, 0, 0]))
    assert float(td["next", "success"]) == 0.5

    env = ConstructionEnv(num_blocks=2, task="flip", seed=0)
    td = env.reset()
    pos = td[OBJECTS_OBS][:, :3].double().numpy()
    s = math.sqrt(0.5)
    _set_blocks(
        env, pos, quats=[(s, s, 0.0, 0.0), (s, -s, 0.0, 0.0)]
    )  # +90 and -90 deg about x
    td = env.step(_act([0, 0, 0, 0]))["next"]
    assert float(td[OBJECTS_OBS][0, 3]) == pytest.approx(math.pi / 2, abs=0.02)
    assert float(td["success"]) == 0.5
    assert float(td["reward"]) == pytest.approx(-1.0, abs=0.01)


# ------------------------------------------------------- scripted controller
def _move(grip: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.clip((target - grip) * 20.0, -1.0, 1.0)


def _pick_and_place(
    env, td, block: int, goal: np.ndarray, release: bool, max_steps: int = 150
):
    """Observation-only scripted grasp of ``block`` and placement at ``goal``."""
    phase, wait = 0, 0
    for _ in range(max_steps):
        grip = td[AGENT_OBS][:3].double().numpy()
        b = td[OBJECTS_OBS][block, :3].double().numpy()
        a = np.zeros(4)
        if phase == 0:  # above the block, gripper open
            target = b + [0.0, 0.0, 0.06]
            a[:3], a[3] = _move(grip, target), 1.0
            if (
                np.linalg.norm(grip[:2] - b[:2]) < 0.006
                and abs(grip[2] - target[2]) < 0.02
            ):
                phase = 1
        elif phase == 1:  # descend around it
            a[:3], a[3] = _move(grip, b), 1.0
            if np.linalg.norm(grip - b) < 0.008:
                phase, wait = 2, 0
        elif phase == 2:  # close
            a[:3], a[3] = _move(grip, b), -1.0
            wait += 1
            phase = 3 if wait >= 4 else 2
        elif phase == 3:  # carry above the goal
            target = np.array([goal[0], goal[1], max(goal[2], b[2]) + 0.05]) + grip - b
            a[:3], a[3] = _move(grip, target), -1.0
            if np.linalg.norm(b[:2] - goal[:2]) < 0.004:
                phase = 4
        elif phase == 4:  # lower onto the goal
            a[:3], a[3] = _move(grip, goal + grip - b), -1.0
            if np.linalg.norm(b - goal) < 0.006:
                if not release:
                    return td
                phase, wait = 5, 0
        elif phase == 5:  # open
            a[3] = 1.0
            wait += 1
            phase = 6 if wait >= 3 else 5
        else:  # retreat upwards
            a[:3], a[3] = _move(grip, b + [0.0, 0.0, 0.08]), 1.0
            if grip[2] > b[2] + 0.06:
                return td
        td = step_mdp(env.step(td.set(ACTION, torch.as_tensor(a, dtype=torch.float32))))
    return td


def test_scripted_pick_and_place_reaches_the_goal():
    """A scripted grasp solves pick & place on most seeds (Fetch backend)."""
    solved = 0
    for seed in range(5):
        env = ConstructionEnv(num_blocks=1, task="pick_and_place", seed=seed)
        td = env.reset()
        goal = env.goal[0]
        td = _pick_and_place(
            env, td, 0, goal, release=goal[2] < env.height_offset + 0.01
        )
        solved += float(td["success"]) == 1.0
    assert solved >= 4


def test_scripted_stacking_of_two_blocks():
    """A scripted controller stacks two blocks stably on most seeds.

    Without the below-table base contacts: this controller's millimetre
    tolerances were set for that scene (with them, the default, the block
    sits higher in the grasp and the fingers reach the table first).
    """
    solved = 0
    for seed in range(5):
        env = ConstructionEnv(num_blocks=2, task="stack", seed=seed, disable_base_contacts=True)
        td = env.reset()
        goal = env.goal
        td = _pick_and_place(env, td, 0, goal[0], release=True)
        td = _pick_and_place(env, td, 1, goal[1], release=True)
        for _ in range(6):
            td = step_mdp(env.step(td.set(ACTION, torch.tensor([0.0, 0.0, 0.5, 1.0]))))
        solved += float(td["success"]) == 1.0
    assert solved >= 4


# ----------------------------------------------------------------- TorchRL
@pytest.mark.parametrize(
    ("task", "backend"),
    [("free_play", "fetch"), ("flip", "fetch"), ("multitower", "simple")],
)
def test_check_env_specs(task, backend):
    """ConstructionEnv passes TorchRL's spec check on both backends."""
    check_env_specs(ConstructionEnv(num_blocks=2, task=task, seed=0, backend=backend))


def test_serial_env_with_partial():
    """A SerialEnv of ConstructionEnvs gives its workers different goals."""
    make = functools.partial(ConstructionEnv, num_blocks=2, task="pick_and_place")
    env = SerialEnv(2, make)
    env.set_seed(3)
    td = env.rollout(3)
    assert td["next", "objects", "observation"].shape == (2, 3, 2, 12)
    assert not torch.equal(td[OBJECTS_GOAL][0, 0], td[OBJECTS_GOAL][1, 0])
    env.close()


@pytest.mark.slow
def test_parallel_env_specs():
    """ConstructionEnv works inside a ParallelEnv."""
    env = ParallelEnv(2, functools.partial(ConstructionEnv, num_blocks=2, task="stack"))
    check_env_specs(env, seed=0)
    env.close()


@pytest.mark.slow
def test_render_headless():
    """Offscreen rendering returns a non-blank RGB frame."""
    env = ConstructionEnv(num_blocks=2, task="stack", seed=0)
    env.reset()
    img = env.render(height=48, width=64, camera="fixed")
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 0
    env.close()


# --------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"task": "push"}, r"unknown construction task 'push'; known: .*stack"),
        ({"num_blocks": 0}, "1..8"),
        ({"num_blocks": 9}, "1..8"),
        ({"num_blocks": 2.5}, "1..8"),
        ({"num_blocks": None}, "1..8"),
        ({"task": "stack", "reward_form": "dense"}, "paper, original"),
        ({"backend": "mjx"}, "fetch, simple"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    """Bad tasks, block counts, forms, backends and lengths are rejected clearly."""
    with pytest.raises(ValueError, match=match):
        ConstructionEnv(**kwargs)


@pytest.mark.parametrize(
    ("action", "match"),
    [([0.0, 0.0, 0.0], "shape"), ([0.0, float("nan"), 0.0, 0.0], "NaN")],
)
def test_bad_actions_are_rejected(action, match):
    """Malformed or NaN actions are rejected."""
    env = ConstructionEnv(num_blocks=1, seed=0)
    env.reset()
    with pytest.raises(ValueError, match=match):
        env.step(_act(action))


@pytest.mark.parametrize("n", [2, 8])
def test_all_tasks_construct_and_step(n):
    """Every built-in task builds and steps with 2 and 8 blocks."""
    for task in TASKS:
        env = ConstructionEnv(num_blocks=n, task=task, seed=0)
        td = env.rollout(2)
        assert td["next", "objects", "observation"].shape == (2, n, 12)
        assert torch.isfinite(td["next", "reward"]).all()
        assert ((td["next", "success"] >= 0) & (td["next", "success"] <= 1)).all()


# ------------------------------------------------------- simple backend
def test_simple_backend_same_interface_and_behaviour():
    """The simple backend has the Fetch interface, start pose and step size."""
    env = ConstructionEnv(num_blocks=3, task="stack", seed=0, backend="simple")
    assert "include" not in env.xml and "file=" not in env.xml
    fetch = ConstructionEnv(num_blocks=3, task="stack", seed=0)
    assert (
        env.observation_spec == fetch.observation_spec
        and env.action_spec == fetch.action_spec
    )
    # SIMPLE_GRIPPER_START is the Fetch setup's without the base contacts (2.3 mm from
    # the default's, which keeps them).
    removed = ConstructionEnv(num_blocks=3, task="stack", seed=0, disable_base_contacts=True)
    assert env.initial_gripper_pos == pytest.approx(removed.initial_gripper_pos, abs=2e-3)
    assert env.initial_gripper_pos == pytest.approx(fetch.initial_gripper_pos, abs=3e-3)
    td = env.reset()
    assert td[OBJECTS_OBS].shape == (3, 12) and td[AGENT_OBS].shape == (10,)
    moves = []
    for _ in range(5):
        before = float(td[AGENT_OBS][0])
        td = step_mdp(env.step(td.set(ACTION, torch.tensor([1.0, 0.0, 0.0, 0.0]))))
        moves.append(float(td[AGENT_OBS][0]) - before)
    assert all(0.024 < s < 0.038 for s in moves[1:]), moves


def test_simple_backend_reach_envelope():
    """The simple backend keeps the gripper within Fetch's reach and above the table."""
    env = ConstructionEnv(num_blocks=1, task="free_play", seed=0, backend="simple")
    td = env.reset()
    for _ in range(50):
        td = step_mdp(env.step(td.set(ACTION, torch.tensor([1.0, 0.0, -1.0, 0.0]))))
    grip = td[AGENT_OBS][:3].double().numpy()
    # Fetch reaches about 1.03-1.09 m from its base; the grip stays above the table.
    assert 1.0 < np.linalg.norm(grip[:2] - np.array(ROBOT_BASE_XY)) < 1.15
    assert grip[2] > 0.4


def test_simple_backend_scripted_pick_and_place():
    """The scripted grasp also solves pick & place on the simple backend."""
    solved = 0
    for seed in range(3):
        env = ConstructionEnv(
            num_blocks=1, task="pick_and_place", seed=seed, backend="simple"
        )
        td = env.reset()
        goal = env.goal[0]
        td = _pick_and_place(
            env, td, 0, goal, release=goal[2] < env.height_offset + 0.01
        )
        solved += float(td["success"]) == 1.0
    assert solved >= 2


@pytest.mark.parametrize(
    ("task", "form"),
    [
        ("pick_and_place", "paper"),
        ("throw", "paper"),
        ("throw", "original"),
        ("flip", "paper"),
    ],
)
def test_env_reward_and_success_are_the_pure_functions(task, form):
    """The env's reward and success are the task functions with the env's constants."""
    env = ConstructionEnv(num_blocks=3, task=task, seed=4, reward_form=form)
    td = env.rollout(5)["next"]
    obj, goal, agent = td[OBJECTS_OBS], td[OBJECTS_GOAL], td[AGENT_OBS]
    if task == "pick_and_place":
        reward, success = (
            pick_and_place_reward(obj, goal),
            pick_and_place_success(obj, goal),
        )
    elif task == "throw":
        reward = throw_reward(obj, goal, form=form, height_threshold=env.height_offset)
        success = throw_success(obj, goal)
    else:
        init = torch.as_tensor(env.initial_gripper_pos, dtype=torch.float32)
        reward, success = flip_reward(agent, obj, goal, init), flip_success(obj, goal)
    assert torch.allclose(td["reward"].squeeze(-1), reward, atol=1e-6)
    assert torch.allclose(td["success"].squeeze(-1), success)
