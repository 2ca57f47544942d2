"""RoboDeskEnv: specs, bad input, reset distribution, action semantics, the free-play task."""

from __future__ import annotations

import importlib.metadata
import os

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from ceeus_torchrl.envs import ENV_CLASSES, RoboDeskEnv
from ceeus_torchrl.envs import robodesk as robodesk_module
from ceeus_torchrl.metrics import heldout_episodes, robodesk_interaction_metrics
from ceeus_torchrl.tasks import desk, get_task

HAS_GL = os.environ.get("MUJOCO_GL") not in (None, "disable")  # set by conftest


@pytest.fixture(scope="module")
def env() -> RoboDeskEnv:
    return RoboDeskEnv(seed=0)


def _step(env: RoboDeskEnv, td: TensorDict, action) -> TensorDict:
    td = td.set("action", torch.as_tensor(action, dtype=torch.float32))
    return env.step(td)["next"]


def test_specs_pass_check_env_specs(env):
    check_env_specs(env)
    assert ENV_CLASSES["robodesk"] is RoboDeskEnv
    td = env.reset()
    assert td["agent", "observation"].shape == (24,)
    assert td["objects", "observation"].shape == (8, 13)
    assert "goal" not in td["objects"].keys()  # free play has none
    # One-hot entity types, the three buttons sharing one.
    static = td["objects", "static"]
    assert torch.equal(static.sum(-1), torch.ones(8))
    assert static.argmax(-1).tolist() == [0, 1, 2, 2, 2, 3, 4, 5]


def test_bad_input_is_refused_with_one_clear_line(env):
    td = env.reset()
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(td.clone().set("action", torch.full((8,), float("nan"))))
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        env.step(td.clone().set("action", torch.zeros(4)))
    with pytest.raises(KeyError, match="no 'action' entry"):
        env.step(td.clone().exclude("action"))
    with pytest.raises(ValueError, match="unknown robodesk task 'nope'; known: .*free_play"):
        RoboDeskEnv(task="nope")
    with pytest.raises(ValueError, match="not a ROBODESK task"):
        RoboDeskEnv(task=get_task("construction", "stack"))


def test_missing_robodesk_distribution_names_the_install(monkeypatch):
    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "distribution", missing)
    with pytest.raises(ModuleNotFoundError, match=r'pip install -e "\.\[robodesk\]"'):
        RoboDeskEnv()


def test_scene_constants_are_checked_against_the_installed_scene(monkeypatch):
    monkeypatch.setattr(desk, "DRAWER_CLOSED_Y", 0.8)
    with pytest.raises(RuntimeError, match="DRAWER_CLOSED_Y = 0.85, not 0.8 "):
        RoboDeskEnv()
    monkeypatch.undo()
    monkeypatch.setattr(robodesk_module.mujoco.MjSpec, "compile", _flip_drawer_axis)
    with pytest.raises(RuntimeError, match=r"the axis of drawer_joint = \[0.0, -1.0, 0.0\]"):
        RoboDeskEnv()


_compile = mujoco.MjSpec.compile


def _flip_drawer_axis(spec):
    model = _compile(spec)
    model.jnt_axis[model.joint("drawer_joint").id] = (0, -1, 0)
    return model


def test_the_observation_matches_the_simulator(env):
    td = env.reset()
    for _ in range(3):  # moving, so that the velocities are not all zero
        td = _step(env, td, [0.5, -1, 0.3, 0, 0, 0, 0, 1.0])
    m, d = env.model, env.data
    agent, obj64 = td["agent", "observation"].double(), td["objects", "observation"].double()
    vel = np.zeros(6)
    for i, name in enumerate(desk.ENTITIES):
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, m.body(name).id, vel, 0)
        expected = np.concatenate([d.xquat[m.body(name).id], vel[3:], vel[:3]])
        if name.endswith("_button"):
            expected[4 + 2] += env.physics.named.data.qvel[name][0]
        np.testing.assert_allclose(obj64[i, 3:].numpy(), expected, atol=1e-5, err_msg=name)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, m.site("end_effector").id, vel, 0)
    assert np.abs(vel[3:]).max() > 1e-3
    np.testing.assert_allclose(agent[desk.EE_VEL].numpy(), vel[3:], atol=1e-5)
    named = env.physics.named.data
    fingers = list(robodesk_module.FINGER_JOINTS)
    np.testing.assert_allclose(agent[desk.FINGER_QPOS].numpy(), named.qpos[fingers], atol=1e-6)
    np.testing.assert_allclose(agent[desk.FINGER_QVEL].numpy(), named.qvel[fingers], atol=1e-5)
    np.testing.assert_allclose(agent[desk.ARM_QVEL].numpy(),
                               named.qvel[list(robodesk_module.ARM_JOINTS)], atol=1e-5)
    td = env.reset()
    named = env.physics.named.data
    obj = td["objects", "observation"].double()
    torch.testing.assert_close(desk.drawer_opening(obj), -torch.tensor(named.qpos["drawer_joint"][0]))
    torch.testing.assert_close(desk.slide_opening(obj), torch.tensor(named.qpos["slide_joint"][0]))
    for color in desk.BUTTONS:
        torch.testing.assert_close(
            desk.button_press(obj, color), torch.tensor(named.qpos[f"{color}_button"][0]))
    for i, name in enumerate(desk.ENTITIES):
        if name in ("ball", "upright_block", "flat_block"):
            np.testing.assert_allclose(obj[i, :3].numpy(), named.xpos[name], atol=1e-6)
    np.testing.assert_allclose(td["agent", "observation"][:3].numpy(),
                               named.site_xpos["end_effector"], atol=1e-6)
    np.testing.assert_allclose(td["agent", "observation"][desk.ARM_QPOS].numpy(),
                               named.qpos[list(robodesk_module.ARM_JOINTS)], atol=1e-6)


def test_reset_follows_robodesk_and_the_seed():
    a, b, c = RoboDeskEnv(seed=3), RoboDeskEnv(seed=3), RoboDeskEnv(seed=4)
    first = [a.reset()["objects", "observation"] for _ in range(20)]
    assert torch.equal(first[0], b.reset()["objects", "observation"])
    assert not torch.equal(first[0], c.reset()["objects", "observation"])
    obj = torch.stack(first).double()
    drawer, slide = desk.drawer_opening(obj), desk.slide_opening(obj)
    assert (drawer >= -1e-6).all() and (drawer <= 0.1 + 1e-6).all() and drawer.std() > 0.01
    assert (slide >= -1e-6).all() and (slide <= 0.2 + 1e-6).all() and slide.std() > 0.02
    flat_x = obj[:, desk.FLAT_BLOCK, 0]
    assert (flat_x >= 0.15 - 1e-3).all() and (flat_x <= 0.45 + 1e-3).all()
    upright_x = obj[:, desk.UPRIGHT_BLOCK, 0]
    assert (upright_x >= 0.2 - 1e-3).all() and (upright_x <= 0.5 + 1e-3).all()
    ball_x = obj[:, desk.BALL, 0]
    assert (ball_x >= -0.4 - 1e-3).all() and (ball_x <= 0.08 + 1e-3).all()
    assert np.allclose(a.initial_positions, obj[-1, :, :3].numpy(), atol=1e-6)
    # The draws in RoboDesk's order: drawer, slide, the (x, y) shifts, the arm's noise.
    a.set_rng_state(a.last_reset_rng_state)
    u = np.random.default_rng()
    u.bit_generator.state = a.last_reset_rng_state
    drawer, slide = -0.1 * u.random(), 0.2 * u.random()
    shifts = {body: (sx * u.random() + ox, sy * u.random())
              for body, (sx, ox, sy) in (("flat_block", (0.3, 0, 0.07)), ("ball", (0.48, 0, 0.08)),
                                          ("upright_block", (0.3, 0.05, 0.05)))}
    ranges = a.model.actuator_ctrlrange[:9]
    robot = np.asarray(robodesk_module.ROBOT_INIT_QPOS) + 0.15 * u.uniform(ranges[:, 0], ranges[:, 1])
    mujoco.mj_setState(a.model, a.data, a._initial_state, robodesk_module._STATE_SPEC)
    settled = {body: a.physics.named.data.qpos[body][:2].copy() for body in shifts}
    a.reset()
    qpos = a.physics.named.data.qpos
    assert qpos["drawer_joint"][0] == pytest.approx(drawer) and qpos["slide_joint"][0] == pytest.approx(slide)
    for body, shift in shifts.items():
        np.testing.assert_allclose(qpos[body][:2], settled[body] + shift, atol=1e-12)
    names = [*robodesk_module.ARM_JOINTS, *robodesk_module.FINGER_JOINTS]
    np.testing.assert_allclose(qpos[names], robot, atol=1e-12)
    # Restoring the generator state of a reset reproduces it exactly.
    a.set_rng_state(a.last_reset_rng_state)
    assert torch.equal(a.reset()["objects", "observation"], first[-1])


def test_actions_move_the_mocap_and_the_gripper():
    env = RoboDeskEnv(seed=1)
    td = env.reset()
    # Each step re-anchors the mocap at the link's pose and moves it by 0.02 a.
    link = env.model.body("panda0_link7").id
    for a in ([1, -0.5, 0.2, 0.3, 0, -1, 0.5, 0.5], [0, 0, 0, 0, 0, 0, 0, 0]):
        pos, quat = env.data.xpos[link].copy(), env.data.xquat[link].copy()
        td = _step(env, td, a)
        np.testing.assert_allclose(env.data.mocap_pos[0], pos + 0.02 * np.asarray(a[:3]), atol=1e-12)
        np.testing.assert_allclose(env.data.mocap_quat[0], quat + 0.02 * np.asarray(a[3:7]), atol=1e-12)
        assert np.all(env.data.ctrl[7:9] == np.clip(a[7], 0, 0.04))
    # The scene as compiled loads from its XML alone.
    assert mujoco.MjModel.from_xml_string(env.xml).nmocap == 1
    ee0 = td["agent", "observation"][desk.EE_POS].clone()
    for _ in range(10):
        td = _step(env, td, [0, 0, -1, 0, 0, 0, 0, 1.0])
    obs = td["agent", "observation"]
    assert obs[2] < ee0[2] - 0.1  # 10 steps of 2 cm down
    assert (obs[desk.FINGER_QPOS] > 0.03).all()  # a[7] >= 0.04: fingers open
    for _ in range(10):
        td = _step(env, td, [0, 0, 0, 0, 0, 0, 0, -1.0])
    assert (td["agent", "observation"][desk.FINGER_QPOS] < 0.01).all()  # a[7] <= 0: closed
    # The arm's position actuators stay at 0 (the original's); the fingers get a[7] clipped.
    assert np.all(env.data.ctrl[:7] == 0) and np.all(env.data.ctrl[7:9] == 0)
    model = env.model
    mocap = model.body("mocap")
    assert mocap.mocapid[0] == 0
    weld = next(e for e in range(model.neq) if int(model.eq_type[e]) == int(mujoco.mjtEq.mjEQ_WELD))
    np.testing.assert_array_equal(model.eq_data[weld, 3:10], [0, 0, 0, 1, 0, 0, 0])
    np.testing.assert_allclose(model.eq_solref[weld], robodesk_module.WELD_SOLREF)


def test_episodes_are_fixed_length(env):
    td = env.rollout(env.max_episode_steps + 5, break_when_any_done=True,
                     policy=lambda td: td.set("action", torch.zeros(8)))
    assert td.shape == (200,) and td["next", "truncated"][-1] and not td["next", "truncated"][:-1].any()
    assert not td["next", "terminated"].any()


def test_free_play_task_and_its_held_out_set():
    task = get_task("robodesk", "free_play")
    assert (task.num_objects, task.episode_steps, task.episodes_per_iteration, task.iterations) == (
        8, 200, 10, 300)
    config = task.planner_config()
    assert (config.num_samples, config.num_elites) == (64, 5)
    held = heldout_episodes("robodesk", 1, seed=5, max_episode_steps=30)
    again = heldout_episodes("robodesk", 1, seed=5, max_episode_steps=30)
    assert held.shape == (1, 30) and torch.equal(held["action"], again["action"])
    assert torch.equal(held["next", "objects", "observation"], again["next", "objects", "observation"])


def test_interaction_metrics_count_each_entity_type():
    obj = torch.zeros(5, 8, 13)
    obj[..., 2] = desk.BUTTON_REST_Z
    nxt = obj.clone()
    nxt[0, desk.SLIDE, 0] += 0.01
    nxt[1, desk.UPRIGHT_BLOCK, 1] += 0.002
    nxt[2, desk.RED_BUTTON, 2] += desk.BUTTON_PRESSED - 1e-4  # pressed
    nxt[3, desk.BLUE_BUTTON, 2] += -0.002  # moving, not pressed: no count
    nxt[4, desk.BALL, 0] += 5e-4  # below the 1 mm threshold
    td = TensorDict({("objects", "observation"): obj, ("next", "objects", "observation"): nxt}, [5])
    m = robodesk_interaction_metrics(td)
    assert m == pytest.approx({
        "rel_drawer_time": 0.0, "rel_slide_time": 0.2, "rel_button_time": 0.2,
        "rel_ball_time": 0.0, "rel_upright_block_time": 0.2, "rel_flat_block_time": 0.0,
        "rel_any_entity_time": 0.6})


@pytest.mark.skipif(not HAS_GL, reason="no headless GL backend for MuJoCo (MUJOCO_GL=disable)")
def test_render_shows_the_desk(env):
    env.reset()
    image = env.render()
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8
    assert image.std() > 10  # not a blank frame
    small = env.render(height=120, width=160, camera="fixed")
    assert small.shape == (120, 160, 3)
