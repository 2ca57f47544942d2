"""Tests of PlaygroundEnv and the pure push reward / success functions (tasks.push)."""

from __future__ import annotations

import functools
import math
import os

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from ceeus_torchrl.envs import PlaygroundEnv
from ceeus_torchrl.envs.playground import OBJECT_TYPES, playground_xml
from ceeus_torchrl.keys import (
    ACTION,
    AGENT_OBS,
    OBJECTS_GOAL,
    OBJECTS_OBS,
    OBJECTS_STATIC,
)
from ceeus_torchrl.tasks.push import push_reward, push_solved, push_success

ALL_TYPES = ("cube", "cube_light", "cylinder", "pyramid")


def _action(x: float, y: float) -> TensorDict:
    return TensorDict({ACTION: torch.tensor([x, y], dtype=torch.float32)}, [])


def _place(env: PlaygroundEnv, agent_xy, objects_xy) -> None:
    """Write a hand-built state (zero velocities) into the simulator."""
    d = env.data
    d.qpos[:] = 0.0
    d.qvel[:] = 0.0
    d.qpos[env._agent_qpos] = agent_xy
    for i, xy in enumerate(objects_xy):
        d.qpos[env._obj_qpos[i, :2]] = xy
    mujoco.mj_forward(env.model, d)


# ----------------------------------------------------------------- layout
def test_scene_layout_matches_reference():
    """Arena, agent and object physics match the original scene."""
    env = PlaygroundEnv(seed=0)
    m = env.model
    assert m.opt.timestep == pytest.approx(0.002)
    assert env.n_substeps == 20 and env.dt == pytest.approx(0.04)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    # Walls: inner faces at +-1.9.
    walls = [m.geom(f"wall_{k}").id for k in range(4)]
    inner = sorted(
        float(
            np.abs(m.geom_pos[g]).max()
            - m.geom_size[g][np.abs(m.geom_pos[g][:2]).argmax()]
        )
        for g in walls
    )
    assert inner == pytest.approx([1.9] * 4)
    assert m.geom_size[m.geom("floor").id][:2] == pytest.approx([2.0, 2.0])
    # Agent: sphere of radius 0.1, damping 50, gear 100.
    agent = m.geom("agent")
    assert int(agent.type[0]) == int(mujoco.mjtGeom.mjGEOM_SPHERE)
    assert agent.size[0] == pytest.approx(0.1)
    assert m.body("agent").mass[0] == pytest.approx(4 / 3 * math.pi * 0.1**3 * 1000)
    assert m.dof_damping[env._agent_qvel] == pytest.approx([50.0, 50.0])
    assert m.actuator_gear[:, 0] == pytest.approx([100.0, 100.0])
    assert m.actuator_ctrlrange.tolist() == [[-1.0, 1.0], [-1.0, 1.0]]
    # Objects, in the fixed order, with their masses, damping and colours.
    assert env.object_types == ALL_TYPES
    expected = {
        "cube": (2.0, 0.5, 0.5),
        "cube_light": (0.8, 0.5, 0.5),
        "cylinder": (1.0, 0.5, 0.5),
        "pyramid": (5.0, 100.0, 10.0),
    }
    for i, (name, type_name) in enumerate(
        zip(env.object_names, env.object_types, strict=True)
    ):
        mass, slide, hinge = expected[type_name]
        assert m.body(name).mass[0] == pytest.approx(mass)
        assert m.dof_damping[env._obj_qvel[i]] == pytest.approx([slide, slide, hinge])
        assert m.geom_rgba[m.geom(name).id, :3] == pytest.approx(
            OBJECT_TYPES[type_name].rgb
        )
    # The pyramid is an inline 5-vertex mesh: 0.3 x 0.3 base, height 0.3.
    assert m.nmesh == 1 and m.mesh_vertnum[0] == 5
    pyr = m.geom("pyramid0").id
    assert m.geom_rbound[pyr] > 0.2
    assert "file=" not in env.xml


def test_object_order_and_static_colour():
    """Objects are sorted into the canonical order (unless disabled) with their colours as static features."""
    env = PlaygroundEnv(objects=("pyramid", "cylinder", "cube", "pyramid"), seed=0)
    assert env.object_types == ("cube", "cylinder", "pyramid", "pyramid")
    assert env.object_names == ("cube0", "cylinder0", "pyramid0", "pyramid1")
    td = env.reset()
    static = td[OBJECTS_STATIC]
    want = torch.tensor([OBJECT_TYPES[t].rgb for t in env.object_types])
    torch.testing.assert_close(static, want)
    kept = PlaygroundEnv(objects=("pyramid", "cube"), sort_objects=False, seed=0)
    assert kept.object_types == ("pyramid", "cube")
    torch.testing.assert_close(
        kept.reset()[OBJECTS_STATIC][0], torch.tensor(OBJECT_TYPES["pyramid"].rgb)
    )


@pytest.mark.parametrize("n", [1, 6, 8])
def test_keys_and_dimensions(n):
    """Observation keys and shapes for 1 to 8 objects, and truncation at max_episode_steps."""
    objects = tuple(ALL_TYPES[i % 4] for i in range(n))
    env = PlaygroundEnv(objects=objects, task="push", seed=1, max_episode_steps=4)
    td = env.rollout(4)
    assert td[AGENT_OBS].shape == (4, 4)
    assert td[("next", *OBJECTS_OBS)].shape == (4, n, 6)
    assert td[OBJECTS_STATIC].shape == (4, n, 3)
    assert td[OBJECTS_GOAL].shape == (4, n, 2)
    assert td["action"].shape == (4, 2)
    assert td["next", "success"].shape == (4, 1)
    assert td["next", "reward"].shape == (4, 1)
    assert td["objects"].batch_size == (4, n)
    assert td["next", "truncated"][:, 0].tolist() == [False, False, False, True]
    assert not td["next", "terminated"].any()


def test_free_play_has_no_goal_and_zero_reward():
    """Free play has no goal, zero reward and success, and 200-step episodes (push 500)."""
    env = PlaygroundEnv(seed=0)
    assert env.max_episode_steps == 200
    assert PlaygroundEnv(task="push").max_episode_steps == 500
    td = env.rollout(3)
    assert "goal" not in td["objects"].keys()
    assert (td["next", "reward"] == 0).all()
    assert (td["next", "success"] == 0).all()


# ------------------------------------------------------------------ reset
def test_reset_distribution():
    """Resets place agent and objects per the original's distribution with a shared push target."""
    env = PlaygroundEnv(objects=ALL_TYPES * 2, task="push", seed=3)
    for _ in range(30):
        td = env.reset()
        agent = td[AGENT_OBS]
        obj = td[OBJECTS_OBS]
        assert agent[:2].abs().max() <= 1.6 and (agent[2:] == 0).all()
        radius = obj[:, :2].norm(dim=-1)
        assert ((radius >= 0.3 - 1e-6) & (radius <= 1.4 + 1e-6)).all()
        assert (obj[:, 2:] == 0).all()
        points = torch.cat([agent[None, :2], obj[:, :2]])
        dist = torch.cdist(points, points) + torch.eye(len(points)) * 10
        assert dist.min() > 0.4
        goal = td[OBJECTS_GOAL]
        assert (goal == goal[0]).all() and goal.abs().max() <= 1.7
        # positions live in the slide joints, not in body_pos
        assert np.abs(env.model.body_pos[1:, :2]).max() == 0.0


def test_reset_success_reflects_the_initial_state():
    """The reset success is the push success of the initial state."""
    env = PlaygroundEnv(task="push", seed=0, success_form="paper")
    seen = []
    for _ in range(40):
        td = env.reset()
        want = push_success(td[OBJECTS_OBS][:, :2], td[OBJECTS_GOAL])
        assert td["success"].item() == pytest.approx(want.item())
        seen.append(want.item())
    assert max(seen) > 0  # some reset put an object near the goal


# ---------------------------------------------------------------- seeding
def _trajectory(env: PlaygroundEnv, steps: int = 15) -> torch.Tensor:
    actions = torch.linspace(-1, 1, steps * 2).reshape(steps, 2).flip(0)
    td = env.reset()
    states = [td[OBJECTS_GOAL][0]]
    for a in actions:
        states += [td[AGENT_OBS], td[OBJECTS_OBS].flatten()]
        td = env.step(td.set(ACTION, a))["next"]
    return torch.cat(states)


def test_seeding_reproduces_resets_and_trajectories():
    """The same seed reproduces resets, goals and trajectories exactly."""
    a = PlaygroundEnv(task="push", seed=7)
    b = PlaygroundEnv(task="push", seed=7)
    torch.testing.assert_close(_trajectory(a), _trajectory(b), rtol=0, atol=0)
    c = PlaygroundEnv(task="push", seed=8)
    assert not torch.equal(_trajectory(a), _trajectory(c))
    # set_seed restarts the stream.
    a.set_seed(11)
    first = _trajectory(a)
    a.set_seed(11)
    torch.testing.assert_close(first, _trajectory(a), rtol=0, atol=0)
    b.set_seed(11)
    torch.testing.assert_close(first, _trajectory(b), rtol=0, atol=0)


# ---------------------------------------------------------------- physics
def test_agent_terminal_speed():
    """The agent reaches 2 m/s under full force and actions are clipped to [-1, 1]."""
    env = PlaygroundEnv(objects=("cube",), seed=0)
    env.reset()
    _place(env, [-1.5, 0.0], [[1.5, 1.5]])
    for _ in range(25):
        out = env.step(_action(1.0, 0.0))
    vx, vy = out[("next", *AGENT_OBS)][2:].tolist()
    assert vx == pytest.approx(2.0, abs=0.02) and vy == pytest.approx(0.0, abs=1e-6)
    # clipping: an action of 5 behaves as 1
    env.reset()
    _place(env, [-1.5, 0.0], [[1.5, 1.5]])
    for _ in range(25):
        clipped = env.step(_action(5.0, 0.0))
    torch.testing.assert_close(clipped[("next", *AGENT_OBS)], out[("next", *AGENT_OBS)])


def test_velocity_decay_per_step():
    """Each object type loses velocity per step at the original's rate."""
    env = PlaygroundEnv(seed=0)
    env.reset()
    expected = {"cube": 0.990, "cube_light": 0.975, "cylinder": 0.980, "pyramid": 0.456}
    for i, type_name in enumerate(env.object_types):
        _place(env, [0.0, -1.5], [[-1.2, -0.5], [-0.4, -0.5], [0.4, -0.5], [1.2, -0.5]])
        env.data.qvel[env._obj_qvel[i, 0]] = 0.5
        v0 = 0.5
        v1 = env.step(_action(0.0, 0.0))[("next", *OBJECTS_OBS)][i, 3].item()
        assert v1 / v0 == pytest.approx(expected[type_name], abs=0.005)


def _push_distance(type_name: str) -> float:
    env = PlaygroundEnv(objects=(type_name,), seed=0)
    env.reset()
    _place(env, [-1.0, 0.0], [[-0.4, 0.0]])
    for _ in range(25):
        out = env.step(_action(1.0, 0.0))
    return out[("next", *OBJECTS_OBS)][0, 0].item() + 0.4


def test_pyramid_is_much_harder_to_push_than_a_cube():
    """The heavy, damped pyramid moves far less than a cube under the same push."""
    cube, pyramid = _push_distance("cube"), _push_distance("pyramid")
    assert cube > 1.0
    assert 0.0 < pyramid < 0.5 * cube


def test_objects_stay_inside_walls_under_random_actions():
    """The walls keep the agent and every object inside the arena."""
    # Full-force actions held for 25 steps drive the agent and the objects into the walls.
    env = PlaygroundEnv(objects=ALL_TYPES * 2, seed=5, max_episode_steps=300)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    reached = 0.0
    for k in range(300):
        if k % 25 == 0:
            action = torch.randint(0, 2, (2,), generator=gen).float() * 2 - 1
        td = env.step(td.set(ACTION, action))["next"]
        objects_xy = td[OBJECTS_OBS][:, :2].abs().max().item()
        assert objects_xy < 1.9, "an object centre left the arena"
        assert td[AGENT_OBS][:2].abs().max() < 1.85, "the agent went through a wall"
        reached = max(reached, objects_xy)
    assert reached > 1.7  # the objects were actually pushed against the walls


# ---------------------------------------------------------- push reward
def test_push_reward_paper_and_original_forms():
    """push_reward: Eq. S2 dead zone (paper) and the per-coordinate norm (original)."""
    goal = torch.tensor([[0.5, 0.5]]).expand(3, 2)
    xy = torch.tensor([[0.5, 0.6], [1.5, 0.5], [0.5, -0.5]])
    # distances 0.1 (clipped to 0.23), 1.0, 1.0
    assert push_reward(xy, goal).item() == pytest.approx(-2.23)
    # original: per-coordinate max(|d|, 0.23) -> (0.23, 0.23), (1, 0.23), (0.23, 1)
    want = -math.sqrt(4 * 0.23**2 + 2 * 1.0)
    assert push_reward(xy, goal, form="original").item() == pytest.approx(want)
    # at the goal, the dead zone gives -N * 0.23
    assert push_reward(goal, goal).item() == pytest.approx(-0.69)


def test_push_success_forms_and_thresholds():
    """push_success: L2 0.35 (paper), box 0.35 / 0.40 above five objects (original), custom threshold."""
    goal = torch.zeros(4, 2)
    xy = torch.tensor([[0.3, 0.3], [0.2, 0.0], [0.36, 0.0], [1.0, 1.0]])
    # L2: 0.42 (no), 0.2 (yes), 0.36 (no), 1.41 (no)
    assert push_solved(xy, goal).tolist() == [False, True, False, False]
    assert push_success(xy, goal).item() == pytest.approx(0.25)
    # box 0.35: (0.3, 0.3) yes, 0.2 yes, 0.36 no
    assert push_success(xy, goal, form="original").item() == pytest.approx(0.5)
    six = torch.cat([xy, torch.full((2, 2), 5.0)])
    # more than five objects: box 0.40, so 0.36 is solved too
    assert push_success(
        six, torch.zeros(6, 2), form="original"
    ).item() == pytest.approx(3 / 6)
    assert push_success(xy, goal, threshold=0.5).item() == pytest.approx(0.75)


def test_push_functions_broadcast_over_leading_dims():
    """Push reward and success broadcast over batch/ensemble dims and reject bad input."""
    gen = torch.Generator().manual_seed(0)
    xy = torch.randn(3, 5, 4, 2, generator=gen)  # [B, E, N, 2]
    goal = torch.randn(3, 1, 1, 2, generator=gen).expand(3, 5, 4, 2)
    for form in ("paper", "original"):
        r = push_reward(xy, goal, form=form)
        s = push_success(xy, goal, form=form)
        assert r.shape == (3, 5) and s.shape == (3, 5)
        assert push_reward(xy[1, 2], goal[1, 2], form=form) == pytest.approx(
            r[1, 2].item()
        )
        assert push_success(xy[2, 4], goal[2, 4], form=form) == pytest.approx(
            s[2, 4].item()
        )
    # a goal given once per batch element broadcasts too
    r2 = push_reward(xy, goal[:, :, :1])
    torch.testing.assert_close(r2, push_reward(xy, goal))
    with pytest.raises(ValueError, match="valid forms"):
        push_reward(xy, goal, form="box")
    with pytest.raises(ValueError, match=r"\[..., N, 2\]"):
        push_reward(torch.zeros(4, 3), torch.zeros(4, 3))


@pytest.mark.parametrize("form", ["paper", "original"])
def test_env_reward_and_success_use_the_functions(form):
    """The env's reward and success are the push functions of its chosen forms."""
    env = PlaygroundEnv(task="push", seed=2, reward_form=form, success_form=form)
    td = env.rollout(5)
    xy = td[("next", *OBJECTS_OBS)][..., :2]
    goal = td[("next", *OBJECTS_GOAL)]
    torch.testing.assert_close(
        td["next", "reward"][:, 0], push_reward(xy, goal, form=form)
    )
    torch.testing.assert_close(
        td["next", "success"][:, 0], push_success(xy, goal, form=form)
    )
    # A hand-built state: three objects within 0.3 of the goal, one far away.
    g = np.array([0.5, 0.5])
    env._goal = np.broadcast_to(g, (4, 2)).copy()  # the task's goal is [N, 2]
    far = np.array([-1.2, -1.2])
    _place(env, [-1.5, 1.5], [g + [0.15, 0.0], g - [0.15, 0.0], g + [0.0, 0.3], far])
    out = env.step(_action(0.0, 0.0))["next"]
    d_far = float(np.linalg.norm(far - g))
    if form == "paper":
        want = -(0.23 + 0.23 + 0.3 + d_far)
    else:
        want = -math.sqrt(5 * 0.23**2 + 0.3**2 + 2 * 1.7**2)
    assert out["reward"].item() == pytest.approx(want, abs=1e-4)
    assert out["success"].item() == pytest.approx(0.75)
    torch.testing.assert_close(out[OBJECTS_GOAL], torch.tensor([[0.5, 0.5]] * 4))


# ---------------------------------------------------------- batched envs
def test_check_env_specs_single():
    """PlaygroundEnv passes TorchRL's spec check for free play and push."""
    check_env_specs(PlaygroundEnv(seed=0))
    check_env_specs(PlaygroundEnv(task="push", seed=0))


def test_serial_env_seeding_and_specs():
    """A seeded SerialEnv is reproducible and gives its workers different seeds."""
    make = functools.partial(PlaygroundEnv, task="push", max_episode_steps=10)
    env = SerialEnv(2, make)
    env.set_seed(4)
    check_env_specs(env, seed=4)
    env.set_seed(4)
    first = env.rollout(5, break_when_any_done=False)
    env.set_seed(4)
    again = env.rollout(5, break_when_any_done=False)
    assert first.batch_size == (2, 5)
    assert first[("next", *OBJECTS_OBS)].shape == (2, 5, 4, 6)
    torch.testing.assert_close(
        first[OBJECTS_OBS][:, 0], again[OBJECTS_OBS][:, 0], rtol=0, atol=0
    )
    # the two workers get different seeds
    assert not torch.equal(first[OBJECTS_OBS][0, 0], first[OBJECTS_OBS][1, 0])
    env.close()


@pytest.mark.slow
def test_parallel_env_specs():
    """PlaygroundEnv works inside a ParallelEnv."""
    make = functools.partial(PlaygroundEnv, objects=("cube", "pyramid"), task="push")
    env = ParallelEnv(2, make)
    try:
        env.set_seed(0)
        check_env_specs(env, seed=0)
        td = env.rollout(3)
        assert td[("next", *OBJECTS_OBS)].shape == (2, 3, 2, 6)
        assert td[("next", *OBJECTS_GOAL)].shape == (2, 3, 2, 2)
    finally:
        env.close()


# ------------------------------------------------------------- bad input
def test_bad_constructor_arguments():
    """Bad objects, tasks, forms and lengths are rejected with clear messages."""
    with pytest.raises(ValueError, match="cube_light"):
        PlaygroundEnv(objects=("cube", "sphere"))
    with pytest.raises(ValueError, match="1 to 8"):
        PlaygroundEnv(objects=())
    with pytest.raises(ValueError, match="1 to 8"):
        PlaygroundEnv(objects=("cube",) * 9)
    with pytest.raises(ValueError, match="free_play"):
        PlaygroundEnv(task="stack")
    with pytest.raises(ValueError, match="reward_form 'sum' for push; valid: paper, original"):
        PlaygroundEnv(task="push", reward_form="sum")
    with pytest.raises(ValueError, match="success_form 'l1' for push; valid: paper, original"):
        PlaygroundEnv(task="push", success_form="l1")
    with pytest.raises(ValueError, match="max_episode_steps"):
        PlaygroundEnv(max_episode_steps=0)
    assert PlaygroundEnv(objects="pyramid").object_types == ("pyramid",)


@pytest.mark.parametrize(
    "action, match",
    [
        (torch.tensor([float("nan"), 0.0]), "NaN"),
        (torch.tensor([0.0, float("inf")]), "NaN or inf"),
        (torch.zeros(3), "shape"),
        (torch.zeros(1, 2), "shape"),
    ],
)
def test_bad_actions_raise_before_simulating(action, match):
    """Malformed or non-finite actions raise before the simulator is touched."""
    env = PlaygroundEnv(seed=0)
    env.reset()
    time_before, qpos_before = env.data.time, env.data.qpos.copy()
    with pytest.raises(ValueError, match=match):
        env._step(TensorDict({ACTION: action}, []))
    assert env.data.time == time_before
    np.testing.assert_array_equal(env.data.qpos, qpos_before)
    with pytest.raises(KeyError, match="action"):
        env._step(TensorDict({}, []))


def test_xml_is_self_contained():
    """The generated MJCF loads without external files."""
    xml = playground_xml(("cylinder",))
    model = mujoco.MjModel.from_xml_string(xml)
    assert model.nq == 2 + 3 and model.nu == 2


# -------------------------------------------------------------- rendering
def _gl_problem() -> str | None:
    """Why no offscreen GL context can be made here, or ``None`` if one can."""
    try:
        context = mujoco.GLContext(16, 16)
        context.make_current()
        context.free()
    except Exception as err:  # missing libEGL / libOSMesa, no display, ...
        backend = os.environ.get("MUJOCO_GL", "default")
        return f"no headless GL backend for MuJoCo (MUJOCO_GL={backend}): {err!r}"
    return None


def test_render_headless():
    """Offscreen rendering returns a non-blank RGB frame."""
    problem = _gl_problem()
    if problem is not None:
        pytest.skip(problem)
    env = PlaygroundEnv(task="push", seed=0)
    env.reset()
    try:
        image = env.render(height=48, width=64, camera="top")
        assert image.shape == (48, 64, 3) and image.dtype == np.uint8
        assert image.std() > 5  # not a blank frame
        free = env.render(height=48, width=64, camera=-1)  # MuJoCo's free camera
        assert free.shape == (48, 64, 3)
        overview = env.render(height=48, width=64)  # the default: the overview camera
        assert overview.shape == (48, 64, 3) and overview.std() > 5
    finally:
        env.close()
