"""Tests of the ROBODESK tasks: open_drawer, open_slide, push_green, flat_block_off_table.

Two kinds: the success and reward of each task on hand-made state tensors
(thresholds, broadcasting over ``[N, d]``, ``[B, N, d]`` and ``[B, E, N, d]``,
the direction of each reward term), and physics checks in which a scripted
controller that reads only the observation tensordict (the agent, objects and
goal entries; never ``env.physics``) solves each task in
:class:`~ceeus_torchrl.envs.RoboDeskEnv`, judged by the task's own success.

The controllers steer the end effector with a proportional law on
``a[:3]`` and leave ``a[3:7]`` at 0: the arm's actuators, which hold control
0, outweigh the weld's rotational pull, so the hand's orientation follows
the arm's posture rather than the commanded quaternion. What each one does:

* drawer: a detour to the right of the desk (x = 0.25), which turns the
  wrist over so that the hand can come close to the robot's base, then the
  closed fingers go down between the handle's bar and the drawer's front and
  pull towards the robot (without the detour the arm stays in its plane, the
  elbow folds to its limit with the hand at y ~0.42, 0.32 m in front of the
  base, and the drawer stops ~0.12 m open);
* slide: from in front of the handle to its left side, then push it right;
* green button: above the button, then down onto it;
* flat block: above the desk's front edge, over to just behind the block
  (at a point along it that keeps the hand clear of the ball and the upright
  block), down, then push it towards the robot, over the front edge; when
  the fingers slip past the block, it starts again. It solves 92 of seeds
  0-99: the hand, ~0.2 m wide and tilted back over the fingers, hits the
  upright block when that stands within ~5 cm (in x) right behind the
  flat block (e.g. seeds 3, 13, 44).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch

from ceeus_torchrl.envs import RoboDeskEnv
from ceeus_torchrl.envs.robodesk import POSITION_SCALE
from ceeus_torchrl.explorers import DeskExplorer
from ceeus_torchrl.explorers.base import Waypoint, WaypointExplorer
from ceeus_torchrl.explorers.robodesk import open_drawer, open_slide, press_button
from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_GOAL, OBJECTS_OBS, SUCCESS
from ceeus_torchrl.metrics import episode_score
from ceeus_torchrl.tasks import desk, get_task
from ceeus_torchrl.tasks.robodesk_flat_block_off_table import (
    flat_block_off_table_reward,
)
from ceeus_torchrl.tasks.robodesk_open_drawer import (
    open_drawer_original_reward,
    open_drawer_reward,
)
from ceeus_torchrl.tasks.robodesk_open_slide import open_slide_reward
from ceeus_torchrl.tasks.robodesk_push_green import push_button_reward

TASKS = ("open_drawer", "open_slide", "push_green", "flat_block_off_table")
SHAPES = [(), (3,), (2, 4)]
"""Leading dims of the state tensors: one state, a batch, a batch of ensembles."""


# ------------------------------------------------------------------ helpers
def _state(lead: tuple[int, ...] = ()) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A resting desk: every entity at a plausible reset position, the goal = those positions."""
    goal = torch.tensor(
        [
            [0.0, desk.DRAWER_CLOSED_Y - 0.05, 0.655],
            [desk.SLIDE_CLOSED_X + 0.1, 0.89, 0.935],
            [-0.45, 0.625, desk.BUTTON_REST_Z],
            [-0.25, 0.625, desk.BUTTON_REST_Z],
            [-0.05, 0.625, desk.BUTTON_REST_Z],
            [-0.1, 0.74, 0.8],
            [0.35, 0.8, 0.85],
            [0.25, 0.65, 0.775],
        ]
    )
    objects = torch.zeros(*lead, desk.NUM_ENTITIES, desk.ENTITY_DIM)
    objects[..., desk.POS] = goal
    objects[..., desk.QUAT.start] = 1.0
    agent = torch.zeros(*lead, desk.AGENT_DIM)
    agent[..., desk.EE_POS] = torch.tensor([0.0, 0.45, 0.8])
    return agent, objects, goal.expand(*lead, desk.NUM_ENTITIES, 3).clone()


def _ee_at(agent: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    agent = agent.clone()
    agent[..., desk.EE_POS] = point
    return agent


# ------------------------------------------------------- the declarations
ORIGINAL_EPISODE_STEPS = {"open_drawer": 250, "open_slide": 250, "push_green": 150,
                          "flat_block_off_table": 300}
"""The task_horizon of the original's per-task zero-shot configs."""

@pytest.mark.parametrize("name", TASKS)
def test_declaration(name: str) -> None:
    task = get_task("robodesk", name)
    assert (task.env, task.num_objects, task.goal_dim, task.scoring) == ("robodesk", 8, 3, "max")
    # The original code's cost (the published default) and RoboDesk's dense terms.
    assert task.reward_forms == ("paper", "original") and task.published_reward_form == "original"
    # The flat-block task also has RoboDesk's effective check (D49), the published form.
    forms = ("paper", "original") if name == "flat_block_off_table" else ("paper",)
    assert task.success_forms == forms and task.published_success_form == forms[-1]
    # The original's per-task episode lengths and zero-shot controller (horizon 40).
    assert task.episode_steps == ORIGINAL_EPISODE_STEPS[name]
    config = task.planner_config()
    assert (config.num_samples, config.num_elites, config.planning_horizon) == (64, 5, 40)
    assert isinstance(task.eval_seed, int)


@pytest.mark.parametrize("name", TASKS)
def test_goal_is_the_reset_positions_and_draws_nothing(name: str) -> None:
    env = RoboDeskEnv(task=name, seed=3)
    td = env.reset()
    np.testing.assert_allclose(td[OBJECTS_GOAL].numpy(), env.initial_positions, atol=1e-6)
    np.testing.assert_allclose(
        td[OBJECTS_GOAL].numpy(), td[OBJECTS_OBS][:, desk.POS].numpy(), atol=1e-6
    )
    # The sampler draws nothing: a free-play env with the same seed resets identically.
    free = RoboDeskEnv(task="free_play", seed=3).reset()
    torch.testing.assert_close(td[OBJECTS_OBS], free[OBJECTS_OBS])
    assert td[SUCCESS].item() == 0.0


@pytest.mark.parametrize("seed", [0, 1])
def test_handle_offsets_match_the_scene(seed: int) -> None:
    env = RoboDeskEnv(task="open_drawer", seed=seed)
    objects = env.reset()[OBJECTS_OBS].double()
    named = env.physics.named.data
    np.testing.assert_allclose(
        desk.drawer_handle(objects).numpy(), named.geom_xpos["drawer_handle"], atol=1e-5
    )
    np.testing.assert_allclose(
        desk.slide_handle(objects).numpy(), named.site_xpos["slide_handle"], atol=1e-5
    )


def test_unknown_task_names_the_known_ones() -> None:
    with pytest.raises(ValueError, match="unknown robodesk task 'nope'") as info:
        RoboDeskEnv(task="nope")
    for name in ("free_play", *TASKS):
        assert name in str(info.value)


# ------------------------------------------------------------- success
@pytest.mark.parametrize("lead", SHAPES)
def test_open_drawer_success(lead: tuple[int, ...]) -> None:
    task = get_task("robodesk", "open_drawer")
    agent, objects, goal = _state(lead)
    objects[..., desk.DRAWER, 1] = desk.DRAWER_CLOSED_Y - 0.199
    assert task.success(agent, objects, goal).shape == lead
    assert (task.success(agent, objects, goal) == 0).all()
    objects[..., desk.DRAWER, 1] = desk.DRAWER_CLOSED_Y - 0.201
    assert (task.success(agent, objects, goal) == 1).all()


@pytest.mark.parametrize("lead", SHAPES)
def test_open_slide_success(lead: tuple[int, ...]) -> None:
    task = get_task("robodesk", "open_slide")
    agent, objects, goal = _state(lead)
    objects[..., desk.SLIDE, 0] = desk.SLIDE_CLOSED_X + 0.549
    assert task.success(agent, objects, goal).shape == lead
    assert (task.success(agent, objects, goal) == 0).all()
    objects[..., desk.SLIDE, 0] = desk.SLIDE_CLOSED_X + 0.551
    assert (task.success(agent, objects, goal) == 1).all()


@pytest.mark.parametrize("lead", SHAPES)
def test_push_green_success(lead: tuple[int, ...]) -> None:
    task = get_task("robodesk", "push_green")
    agent, objects, goal = _state(lead)
    objects[..., desk.GREEN_BUTTON, 2] = desk.BUTTON_REST_Z + desk.BUTTON_PRESSED + 0.0002
    assert task.success(agent, objects, goal).shape == lead
    assert (task.success(agent, objects, goal) == 0).all()
    # Only the green button counts.
    objects[..., desk.RED_BUTTON, 2] = desk.BUTTON_REST_Z - 0.01
    objects[..., desk.BLUE_BUTTON, 2] = desk.BUTTON_REST_Z - 0.01
    assert (task.success(agent, objects, goal) == 0).all()
    objects[..., desk.GREEN_BUTTON, 2] = desk.BUTTON_REST_Z + desk.BUTTON_PRESSED - 0.0002
    assert (task.success(agent, objects, goal) == 1).all()


@pytest.mark.parametrize("lead", SHAPES)
def test_flat_block_off_table_success(lead: tuple[int, ...]) -> None:
    task = get_task("robodesk", "flat_block_off_table")
    agent, objects, goal = _state(lead)
    objects[..., desk.FLAT_BLOCK, 2] = 0.601
    assert task.success(agent, objects, goal).shape == lead
    assert (task.success(agent, objects, goal) == 0).all()
    objects[..., desk.FLAT_BLOCK, 2] = 0.599
    assert (task.success(agent, objects, goal) == 1).all()
    # The others must stay within 0.01 m (3-D) of their reset positions ...
    for index in (desk.BALL, desk.UPRIGHT_BLOCK):
        for axis, delta, solved in ((0, 0.0099, 1), (1, 0.0101, 0), (2, -0.0101, 0)):
            moved = objects.clone()
            moved[..., index, axis] += delta
            assert (task.success(agent, moved, goal) == solved).all(), (index, axis, delta)
    moved = objects.clone()
    moved[..., desk.BALL, :2] += 0.0075  # 0.0106 m diagonally
    assert (task.success(agent, moved, goal) == 0).all()
    # ... while the drawer, slide and buttons may move.
    moved = objects.clone()
    moved[..., desk.DRAWER, 1] -= 0.2
    moved[..., desk.GREEN_BUTTON, 2] -= 0.01
    assert (task.success(agent, moved, goal) == 1).all()


def test_success_per_element_of_a_batch() -> None:
    task = get_task("robodesk", "flat_block_off_table")
    agent, objects, goal = _state((2, 3))
    objects[0, 1, desk.FLAT_BLOCK, 2] = 0.1
    objects[1, 2, desk.FLAT_BLOCK, 2] = 0.1
    objects[1, 2, desk.UPRIGHT_BLOCK, 0] += 0.05
    expected = torch.zeros(2, 3)
    expected[0, 1] = 1.0
    torch.testing.assert_close(task.success(agent, objects, goal), expected)
    # A goal without the batch dims broadcasts.
    torch.testing.assert_close(task.success(agent, objects, goal[0, 0]), expected)


# -------------------------------------------------------------- rewards
@pytest.mark.parametrize("name", TASKS)
@pytest.mark.parametrize("lead", SHAPES)
def test_reward_shape_and_range(name: str, lead: tuple[int, ...]) -> None:
    task = get_task("robodesk", name)
    agent, objects, goal = _state(lead)
    objects = objects + 0.05 * torch.randn(objects.shape, generator=torch.Generator().manual_seed(0))
    reward = task.reward(agent, objects, goal)
    assert reward.shape == lead and reward.dtype == torch.float32
    assert ((reward >= 0) & (reward <= 1)).all()


def test_open_drawer_reward() -> None:
    agent, objects, _ = _state((2,))
    handle = desk.drawer_handle(objects)
    # Nearer the handle is better; the reach term alone is worth 0.25.
    near = _ee_at(agent, handle + torch.tensor([0.0, -0.05, 0.0]))
    far = _ee_at(agent, handle + torch.tensor([0.0, -0.3, 0.0]))
    assert (open_drawer_reward(near, objects) > open_drawer_reward(far, objects)).all()
    torch.testing.assert_close(
        open_drawer_reward(_ee_at(agent, handle), objects)
        - open_drawer_reward(_ee_at(agent, handle + torch.tensor([2.0, 0.0, 0.0])), objects),
        torch.full((2,), 0.25),
    )
    # Further open is better, up to 0.3 m (0.75 at the ee's fixed distance).
    openings = torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4])
    states = objects[:1].expand(5, -1, -1).clone()
    states[:, desk.DRAWER, 1] = desk.DRAWER_CLOSED_Y - openings
    ee = _ee_at(agent[:1].expand(5, -1), desk.drawer_handle(states))
    reward = open_drawer_reward(ee, states)
    torch.testing.assert_close(reward, 0.25 + 0.75 * torch.tensor([0.0, 1 / 3, 2 / 3, 1.0, 1.0]))
    # RoboDesk clips the sum: 0.4 m open with the ee 0.5 m away is 0.75 * 4/3 + 0.125 -> 1.
    away = _ee_at(agent[:1].expand(5, -1),
                  desk.drawer_handle(states) + torch.tensor([0.0, -0.5, 0.0]))
    torch.testing.assert_close(open_drawer_reward(away, states)[-1], torch.tensor(1.0))
    # The handle sits at its measured offset from the drawer body.
    offset = desk.drawer_handle(states) - states[:, desk.DRAWER, desk.POS]
    torch.testing.assert_close(offset, torch.tensor(desk.DRAWER_HANDLE_OFFSET).expand(5, 3))


def test_open_slide_reward() -> None:
    agent, objects, goal = _state((2,))
    target = desk.slide_handle(objects) - torch.tensor([0.15, 0.0, 0.0])
    at_target = open_slide_reward(_ee_at(agent, target), objects, goal)
    at_handle = open_slide_reward(_ee_at(agent, target + torch.tensor([0.15, 0.0, 0.0])), objects, goal)
    assert (at_target > at_handle).all()  # the target is left of the handle, where it is pushed from
    # Further open is better.
    wider = objects.clone()
    wider[..., desk.SLIDE, 0] += 0.2
    ee = _ee_at(agent, desk.slide_handle(wider) - torch.tensor([0.15, 0.0, 0.0]))
    torch.testing.assert_close(
        open_slide_reward(ee, wider, goal) - at_target, torch.full((2,), 0.9 * 0.75 * 0.2 / 0.6)
    )
    # Each free body that left its reset position costs its stay-put share.
    for index, share in ((desk.FLAT_BLOCK, 0.033), (desk.UPRIGHT_BLOCK, 0.033), (desk.BALL, 0.034)):
        moved = objects.clone()
        moved[..., index, 1] += 0.02
        torch.testing.assert_close(
            at_target - open_slide_reward(_ee_at(agent, target), moved, goal), torch.full((2,), share)
        )
    nudged = objects.clone()
    nudged[..., desk.BALL, 1] += 0.005  # within 0.01 m: stayed put
    torch.testing.assert_close(open_slide_reward(_ee_at(agent, target), nudged, goal), at_target)


def test_push_green_reward() -> None:
    agent, objects, _ = _state((2,))
    button = objects[..., desk.GREEN_BUTTON, desk.POS]
    near = push_button_reward(_ee_at(agent, button + torch.tensor([0.0, 0.0, 0.05])), objects)
    far = push_button_reward(_ee_at(agent, button + torch.tensor([0.0, 0.0, 0.3])), objects)
    assert (near > far).all()
    # Pressing deeper is better, up to the threshold.
    rewards = []
    for depth in (0.0, 0.002, 0.004, 0.006):
        pressed = objects.clone()
        pressed[..., desk.GREEN_BUTTON, 2] = desk.BUTTON_REST_Z - depth
        ee = _ee_at(agent, pressed[..., desk.GREEN_BUTTON, desk.POS] + torch.tensor([0.0, 0.0, 0.03]))
        rewards.append(push_button_reward(ee, pressed))
    rewards = torch.stack(rewards)
    assert (rewards[1:3] > rewards[0:2]).all()
    torch.testing.assert_close(rewards[3] - rewards[0], torch.full((2,), 0.25))
    # Another button does not count.
    red = objects.clone()
    red[..., desk.RED_BUTTON, 2] = desk.BUTTON_REST_Z - 0.006
    ee = _ee_at(agent, button + torch.tensor([0.0, 0.0, 0.03]))
    torch.testing.assert_close(push_button_reward(ee, red), push_button_reward(ee, objects))


def test_flat_block_off_table_reward() -> None:
    agent, objects, goal = _state((2,))
    block = objects[..., desk.FLAT_BLOCK, desk.POS]
    near = flat_block_off_table_reward(_ee_at(agent, block + torch.tensor([0.0, 0.05, 0.0])), objects, goal)
    far = flat_block_off_table_reward(_ee_at(agent, block + torch.tensor([0.0, 0.5, 0.0])), objects, goal)
    assert (near > far).all()
    # Lower is better: on the floor the pushed term is worth 0.75 · 0.8 (the ee at the block).
    fallen = objects.clone()
    fallen[..., desk.FLAT_BLOCK, 2] = 0.0
    base = flat_block_off_table_reward(_ee_at(agent, block), objects, goal)
    ee = _ee_at(agent, fallen[..., desk.FLAT_BLOCK, desk.POS])
    torch.testing.assert_close(
        flat_block_off_table_reward(ee, fallen, goal) - base, torch.full((2,), 0.75 * 0.8)
    )
    # Moving the others costs, in proportion to how far (5 m costs all of a 0.1 share).
    for index in (desk.BALL, desk.UPRIGHT_BLOCK):
        moved = fallen.clone()
        moved[..., index, 0] += 0.5
        torch.testing.assert_close(
            flat_block_off_table_reward(ee, fallen, goal) - flat_block_off_table_reward(ee, moved, goal),
            torch.full((2,), 0.75 * 0.1 * 0.5 / 5.0),
        )


def test_reward_in_the_env_is_the_task_reward() -> None:
    """By default the published form (the original's cost), ``reward_form="paper"`` the dense one."""
    for form, reward in ((None, open_drawer_original_reward), ("paper", open_drawer_reward)):
        env = RoboDeskEnv(task="open_drawer", seed=1, reward_form=form)
        td = env.reset()
        td[ACTION] = torch.zeros(8)
        out = env.step(td)["next"]
        expected = reward(out[AGENT_OBS], out[OBJECTS_OBS])
        torch.testing.assert_close(out["reward"], expected.reshape(1))


# ------------------------------------------------ scripted controllers
# The drawer, door and button controllers are the scripted explorer's skills
# (ceeus_torchrl.explorers.robodesk), repeated without noise.


def _observation(td) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The agent ``[24]``, entity ``[8, 13]`` and goal ``[8, 3]`` observations as float64."""
    return (
        td[AGENT_OBS].double().numpy(),
        td[OBJECTS_OBS].double().numpy(),
        td[OBJECTS_GOAL].double().numpy(),
    )


class _Skill(WaypointExplorer):
    """One skill of the explorer, again and again, with no noise; ``policy(td)`` -> action."""

    hand, step_scale, action = desk.EE_POS, POSITION_SCALE, DeskExplorer.action

    def __init__(self, make_plan: Callable[[], list[Waypoint]]) -> None:
        super().__init__(action_dim=desk.ACTION_DIM, noise_std=0.0)
        self.make_plan = make_plan

    def plan(self, state, rng, objects) -> list[Waypoint]:
        return self.make_plan()

    def __call__(self, td) -> torch.Tensor:
        return self.forward(td.clone()).get(ACTION)


def _action(agent: np.ndarray, target: np.ndarray) -> torch.Tensor:
    action = np.zeros(8)
    action[:3] = np.clip((target - agent[desk.EE_POS]) / POSITION_SCALE, -1.0, 1.0)
    return torch.as_tensor(action, dtype=torch.float32)  # a[7] = 0: fingers closed


def _drawer_controller() -> _Skill:
    return _Skill(lambda: open_drawer(pull_steps=60))


def _slide_controller() -> _Skill:
    return _Skill(lambda: open_slide(push_steps=80))


def _button_controller() -> _Skill:
    return _Skill(lambda: press_button(desk.GREEN_BUTTON))


class _FlatBlockController:
    """Push the flat block towards the robot, over the desk's front edge.

    Phases: up to a safe height; over the desk's front edge at the push
    point's x; back to just behind the block and down (these two with a
    target that moves at most ``slow`` m a step, so that the full action
    range stays available to hold the path); then push. When the fingers
    slip past the block while it is still on the desk, it starts again.
    """

    high = 0.95  # above the upright block's top (0.94 m)
    push_z = 0.81  # the fingertips ~4 cm below the end effector, at the block's height
    behind = 0.06  # from the block's centre to where the fingers go down (its half-depth is 0.035)
    slow = 0.01
    hand = 0.12  # half the hand's width and some room

    def __init__(self) -> None:
        self.phase = "up"
        self.push_x = None
        self.carrot = None

    def choose_push_x(self, objects: np.ndarray) -> float:
        """The point along the block whose x keeps the hand farthest from the ball and the upright block."""
        xb, yb = objects[desk.FLAT_BLOCK, 0], objects[desk.FLAT_BLOCK, 1]
        candidates = np.linspace(xb - 0.07, xb + 0.07, 15)
        clearance = np.full_like(candidates, self.hand)
        for index, radius in ((desk.UPRIGHT_BLOCK, 0.023), (desk.BALL, 0.04)):
            if objects[index, 1] - radius < yb + 0.17:  # close enough behind to meet the hand
                clearance = np.minimum(clearance, np.abs(objects[index, 0] - candidates) - radius)
        return float(candidates[np.argmax(clearance - 0.05 * np.abs(candidates - xb))])

    def __call__(self, td) -> torch.Tensor:
        agent, objects, _ = _observation(td)
        ee = agent[desk.EE_POS]
        if self.push_x is None:
            self.push_x = self.choose_push_x(objects)
        x, yb = self.push_x, objects[desk.FLAT_BLOCK, 1]
        slow = False
        if self.phase == "up":
            target = np.array([ee[0], min(ee[1], yb - 0.1), self.high])
            if abs(ee[2] - self.high) < 0.03:
                self.phase = "front"
        if self.phase == "front":
            target = np.array([x, min(0.55, yb - 0.1), self.high])
            if np.linalg.norm(ee - target) < 0.03:
                self.phase, self.carrot = "over", ee.copy()
        if self.phase == "over":
            target, slow = np.array([x, yb + self.behind, self.high]), True
            if np.linalg.norm(ee - target) < 0.02:
                self.phase, self.carrot = "down", ee.copy()
        if self.phase == "down":
            target, slow = np.array([x, yb + self.behind, self.push_z]), True
            if np.linalg.norm(ee - target) < 0.015:
                self.phase = "push"
        if self.phase == "push":
            target = np.array([x, yb - 0.1, self.push_z])
            if ee[1] < yb + 0.01 and objects[desk.FLAT_BLOCK, 2] > 0.7:  # slipped past it
                self.phase, self.push_x = "up", self.choose_push_x(objects)
        if slow:
            self.carrot = self.carrot + np.clip(target - self.carrot, -self.slow, self.slow)
            target = self.carrot
        return _action(agent, target)


CONTROLLERS = {
    "open_drawer": _drawer_controller,
    "open_slide": _slide_controller,
    "push_green": _button_controller,
    "flat_block_off_table": _FlatBlockController,
}


def solve(task: str, seed: int) -> int | None:
    """Steps the scripted controller needs until the task's success is 1 (``None``: never in an episode)."""
    env = RoboDeskEnv(task=task, seed=seed)
    policy = CONTROLLERS[task]()
    td = env.reset()
    try:
        for step in range(env.max_episode_steps):
            td[ACTION] = policy(td)
            td = env.step(td)["next"]
            if td[SUCCESS].item() >= 1.0:
                return step + 1
    finally:
        env.close()
    return None


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("task", TASKS)
def test_scripted_controller_solves_the_task(task: str, seed: int) -> None:
    episode = get_task("robodesk", task).episode_steps
    steps = solve(task, seed)
    assert steps is not None, f"{task}, seed {seed}: not solved in {episode} steps"
    assert steps <= 0.6 * episode, steps  # the episodes leave room: about twice what these need


def test_a_pressed_button_springs_back_so_episodes_score_their_best_step() -> None:
    env = RoboDeskEnv(task="push_green", seed=0)
    policy = _button_controller()
    td, success = env.reset(), []
    while not success or success[-1] < 1.0:
        assert len(success) < env.max_episode_steps, "the button controller did not press it"
        td[ACTION] = policy(td)
        td = env.step(td)["next"]
        success.append(td[SUCCESS].item())
    for _ in range(25):  # up, away from the button
        td[ACTION] = _action(td[AGENT_OBS].double().numpy(),
                             td[OBJECTS_OBS][desk.GREEN_BUTTON, desk.POS].double().numpy()
                             + [0, 0, 0.15])
        td = env.step(td)["next"]
        success.append(td[SUCCESS].item())
    scores = torch.tensor(success)
    assert episode_score(scores, "final").item() == 0.0
    assert episode_score(scores, get_task("robodesk", "push_green").scoring).item() == 1.0


# ------------------------------------------------ the original's costs (the published default)
def _episode_return(task: str, policy, steps: int = 80) -> float:
    """Summed original-form reward of a short episode (seed 0) under ``policy``."""
    env = RoboDeskEnv(task=task, seed=0, reward_form="original")
    td, total = env.reset(), 0.0
    for _ in range(steps):
        td[ACTION] = policy(td)
        td = env.step(td)["next"]
        total += td["reward"].item()
    env.close()
    return total


@pytest.mark.parametrize("task", TASKS)
def test_a_solving_controller_earns_more_original_reward_than_a_still_arm(task: str) -> None:
    solving = _episode_return(task, CONTROLLERS[task]())
    still = _episode_return(task, lambda td: torch.zeros(desk.ACTION_DIM))
    assert solving > still + 1.0, (solving, still)


@pytest.mark.parametrize("task, index, axis, sign", [
    ("open_drawer", desk.DRAWER, 1, -1.0),  # the drawer opens towards -y
    ("open_slide", desk.SLIDE, 0, 1.0),  # the door opens towards +x
    ("push_green", desk.GREEN_BUTTON, 2, -1.0),  # the button goes down
    ("flat_block_off_table", desk.FLAT_BLOCK, 2, -1.0),  # the block falls
])
def test_each_original_cost_rises_with_progress_at_a_fixed_hand(task, index, axis, sign) -> None:
    agent, objects, goal = _state()
    objects.requires_grad_(True)
    reward = get_task("robodesk", task).reward(agent, objects, goal, form="original")
    (grad,) = torch.autograd.grad(reward, objects)
    # Progress is worth a unit of reward per metre; the hand's pull is weak beside it.
    assert sign * grad[index, axis].item() > 0.9
    assert grad.abs().sum().item() - abs(grad[index, axis].item()) < 0.11
