"""Tests of the disagreement and task reward modules (ceeus_torchrl.rewards)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_GOAL, OBJECTS_OBS
from ceeus_torchrl.rewards import EnsembleDisagreementReward, TaskReward
from ceeus_torchrl.tasks import get_task
from ceeus_torchrl.tasks.pick_and_place import pick_and_place_reward
from ceeus_torchrl.tasks.push import push_reward
from ceeus_torchrl.tasks.stack import stack_reward
from ceeus_torchrl.tasks.throw import throw_reward


def state_td(
    agent: torch.Tensor, objects: torch.Tensor, goal: torch.Tensor | None = None
) -> TensorDict:
    batch = agent.shape[:-2]
    td = TensorDict({AGENT_OBS: agent, OBJECTS_OBS: objects}, batch_size=batch)
    if goal is not None:
        td.set(OBJECTS_GOAL, goal)
    return td


# --------------------------------------------------------------------------
# Disagreement
def test_disagreement_zero_when_members_agree():
    """Identical member predictions give zero disagreement."""
    agent = torch.randn(3, 1, 10).expand(3, 5, 10)
    objects = torch.randn(3, 1, 4, 12).expand(3, 5, 4, 12)
    out = EnsembleDisagreementReward()(state_td(agent, objects))["reward"]
    assert out.shape == (3, 1)
    assert torch.equal(out, torch.zeros(3, 1))


def test_disagreement_is_unbiased_std_summed_and_grows():
    """Disagreement is the summed unbiased std (or var) and scales with the spread."""
    torch.manual_seed(0)
    agent = torch.randn(2, 5, 10)
    objects = torch.randn(2, 5, 4, 12)
    out = EnsembleDisagreementReward()(state_td(agent, objects))["reward"]
    expected = agent.std(1).sum(-1) + objects.std(1).sum((-1, -2))
    torch.testing.assert_close(out.squeeze(-1), expected)
    var = EnsembleDisagreementReward("var")(state_td(agent, objects))["reward"]
    torch.testing.assert_close(
        var.squeeze(-1), agent.var(1).sum(-1) + objects.var(1).sum((-1, -2))
    )
    # Scaling the spread scales the reward (std linearly, var quadratically).
    centre_a, centre_o = agent.mean(1, keepdim=True), objects.mean(1, keepdim=True)
    wide = state_td(
        centre_a + 3 * (agent - centre_a), centre_o + 3 * (objects - centre_o)
    )
    torch.testing.assert_close(EnsembleDisagreementReward()(wide)["reward"], 3 * out)
    torch.testing.assert_close(
        EnsembleDisagreementReward("var")(wide)["reward"], 9 * var
    )


def test_disagreement_normalized_space_and_options():
    """Normalized space, use_agent and the argument checks of the disagreement reward."""
    torch.manual_seed(1)
    agent = torch.randn(4, 5, 10)
    objects = torch.randn(4, 5, 3, 12)
    a_scale, o_scale = torch.rand(10) + 0.5, torch.rand(12) + 0.5
    out = EnsembleDisagreementReward(
        space="normalized", agent_scale=a_scale, object_scale=o_scale
    )
    expected = (agent / a_scale).std(1).sum(-1) + (objects / o_scale).std(1).sum(
        (-1, -2)
    )
    torch.testing.assert_close(
        out(state_td(agent, objects))["reward"].squeeze(-1), expected
    )
    only_objects = EnsembleDisagreementReward(use_agent=False)
    assert only_objects.in_keys == [OBJECTS_OBS]
    torch.testing.assert_close(
        only_objects.module(objects).squeeze(-1), objects.std(1).sum((-1, -2))
    )
    with pytest.raises(ValueError, match="agent_scale"):
        EnsembleDisagreementReward(space="normalized")
    with pytest.raises(ValueError, match="disagreement"):
        EnsembleDisagreementReward("iqr")
    with pytest.raises(ValueError, match="member"):
        EnsembleDisagreementReward().module(agent[:, :1], objects[:, :1])


def test_disagreement_reads_normaliser_modules_at_every_call():
    """Given the normalisers, the reward follows their scales, also when a weight sync
    replaces their buffers (new tensors) instead of updating them in place."""
    from ceeus_torchrl.models import RunningNormalizer

    torch.manual_seed(2)
    agent, objects = torch.randn(4, 5, 10), torch.randn(4, 5, 3, 12)
    a_norm, o_norm = RunningNormalizer(10), RunningNormalizer(12)
    reward = EnsembleDisagreementReward(space="normalized", agent_scale=a_norm,
                                        object_scale=o_norm)
    assert not list(reward.parameters()) and not list(reward.buffers())  # the model's, not its
    torch.testing.assert_close(reward.module(agent, objects),
                               EnsembleDisagreementReward().module(agent, objects))
    a_scale, o_scale = torch.rand(10) + 0.5, torch.rand(12) + 0.5
    a_norm.scale, o_norm.scale = a_scale, o_scale  # replaced, as TensorDict.to_module does
    expected = EnsembleDisagreementReward(space="normalized", agent_scale=a_scale,
                                          object_scale=o_scale).module(agent, objects)
    torch.testing.assert_close(reward.module(agent, objects), expected)


def test_disagreement_fast_path_signature():
    """The inner module takes the in_keys tensors positionally (the fast path calls it so)."""
    reward = EnsembleDisagreementReward()
    assert reward.in_keys == [AGENT_OBS, OBJECTS_OBS] and reward.out_keys == ["reward"]
    agent, objects = torch.randn(7, 2, 5, 10), torch.randn(7, 2, 5, 4, 12)
    assert reward.module(agent, objects).shape == (7, 2, 1)


# --------------------------------------------------------------------------
# Task rewards on hand-built states (E = 2 members)
def test_push_reward_member_mean():
    """TaskReward(push) is the member mean of push_reward, in both forms."""
    objects = torch.zeros(3, 2, 4, 6)
    objects[:, 1, :, 0] = 1.0  # member 1 predicts every object 1 m away in x
    goal = torch.zeros(3, 2, 4, 2)
    td = state_td(torch.zeros(3, 2, 4), objects, goal)
    out = TaskReward("push", env="playground", form="paper")(td)["reward"]
    # member 0: 4 * -0.23; member 1: 4 * -1.
    torch.testing.assert_close(out, torch.full((3, 1), (-0.92 - 4.0) / 2))
    torch.testing.assert_close(
        out.squeeze(-1), push_reward(objects[..., :2], goal).mean(-1)
    )
    orig = TaskReward("push", env="playground", form="original")(td)["reward"]
    expected = (
        -(torch.tensor(0.23**2 * 8).sqrt() + torch.tensor(1.0 * 4 + 0.23**2 * 4).sqrt())
        / 2
    )
    torch.testing.assert_close(orig, expected.expand(3, 1))


def test_pick_and_place_reward():
    """TaskReward(pick_and_place) is the member mean of -sum max(d, 0.025)."""
    objects = torch.zeros(2, 4, 12)
    objects[0, 0, 2] = 0.5  # member 0: block 0 half a metre above its goal
    goal = torch.zeros(2, 4, 3)
    td = TensorDict(
        {AGENT_OBS: torch.zeros(2, 10), OBJECTS_OBS: objects, OBJECTS_GOAL: goal},
        batch_size=[],
    )
    out = TaskReward("pick_and_place", env="construction")(td)["reward"]
    torch.testing.assert_close(
        out, torch.tensor([(-(0.5 + 3 * 0.025) - 4 * 0.025) / 2])
    )
    torch.testing.assert_close(
        out, pick_and_place_reward(objects, goal).mean(-1, keepdim=True)
    )


def test_throw_reward():
    """TaskReward(throw) gives the sparse site term plus the 0.001 exp kernel."""
    objects = torch.zeros(1, 2, 12)
    goal = torch.zeros(1, 2, 3)
    goal[..., 1, 0] = 1.0  # block 1 is 1 m short of its site in x
    td = TensorDict(
        {AGENT_OBS: torch.zeros(1, 10), OBJECTS_OBS: objects, OBJECTS_GOAL: goal},
        batch_size=[],
    )
    out = TaskReward("throw", env="construction", form="paper")(td)["reward"]
    expected = -1.0 + 1e-3 * (math.exp(-0.5) - 1.0)
    torch.testing.assert_close(out, torch.tensor([expected]))
    orig = TaskReward(
        "throw", env="construction", form="original", constants={"height_threshold": 0.4}
    )(td)["reward"]
    torch.testing.assert_close(
        orig, throw_reward(objects, goal, form="original", height_threshold=0.4)
    )


def test_stack_reward_next_block_context():
    """TaskReward(stack) takes the next block from reset_context's real state (D17 mask)."""
    n = 3
    goal = torch.zeros(2, n, 3)
    goal[..., :, 2] = torch.tensor([0.0, 0.05, 0.10])  # one tower
    real = torch.zeros(2, n, 12)
    real[..., :, 0] = torch.tensor([0.0, 0.3, 0.6])  # block 0 in place, 1 and 2 aside
    real[..., 1:, 2] = 0.0
    agent = torch.zeros(2, 10)
    agent[..., :3] = torch.tensor([0.3, 0.0, 0.2])
    reward = TaskReward("stack", env="construction")
    assert reward.context is None
    state = {AGENT_OBS: agent, OBJECTS_OBS: real, OBJECTS_GOAL: goal}
    reward.reset_context(state)
    # next block to stack is block 1 (for every member)
    assert reward.context["next_block"].tolist() == [1, 1]
    out = reward(state_td(agent.unsqueeze(0), real.unsqueeze(0), goal.unsqueeze(0)))[
        "reward"
    ]
    # two unsolved blocks; gripper 0.2 m above block 1.
    torch.testing.assert_close(out, torch.tensor([[-2.0 - 0.01 * 0.2]]))
    # A predicted state with block 1 stacked: the shaping is masked (D17).
    pred = real.clone()
    pred[..., 1, :3] = torch.tensor([0.0, 0.0, 0.05])
    out = reward(state_td(agent.unsqueeze(0), pred.unsqueeze(0), goal.unsqueeze(0)))[
        "reward"
    ]
    torch.testing.assert_close(out, torch.tensor([[-1.0]]))
    unmasked = stack_reward(agent, pred, goal, 1, mask_shaping=False)
    torch.testing.assert_close(
        unmasked, torch.full((2,), -1.0 - 0.01 * math.sqrt(0.3**2 + 0.15**2))
    )
    # A complete tower: the shaping target is the resting position (0, 0, 0).
    done = torch.zeros(2, n, 12)
    done[..., :, 2] = goal[..., :, 2]
    reward.reset_context({AGENT_OBS: agent, OBJECTS_OBS: done, OBJECTS_GOAL: goal})
    assert reward.context["next_block"].tolist() == [n, n]
    out = reward(state_td(agent.unsqueeze(0), done.unsqueeze(0), goal.unsqueeze(0)))[
        "reward"
    ]
    torch.testing.assert_close(
        out, torch.tensor([[-0.01 * math.sqrt(0.3**2 + 0.2**2)]])
    )
    reward.reset()
    assert reward.context is None
    with pytest.raises(RuntimeError, match="reset_context"):
        reward(state_td(agent.unsqueeze(0), done.unsqueeze(0), goal.unsqueeze(0)))
    with pytest.raises(KeyError, match="lacks"):
        reward.reset_context({AGENT_OBS: agent, OBJECTS_OBS: done})


def test_flip_reward_and_context():
    """TaskReward(flip) needs the initial gripper constant and never captures it."""
    objects = torch.zeros(2, 2, 12)
    objects[..., 0, 3] = math.pi / 2  # block 0 flipped
    goal = torch.zeros(2, 2, 3)
    goal[..., 0] = math.pi / 2
    agent = torch.zeros(2, 10)
    agent[..., :3] = torch.tensor([0.1, 0.0, 0.0])
    td = state_td(agent.unsqueeze(0), objects.unsqueeze(0), goal.unsqueeze(0))
    given = TaskReward(
        "flip", env="construction", constants={"initial_gripper_pos": (0.0, 0.0, 0.0)}
    )
    torch.testing.assert_close(given(td)["reward"], torch.tensor([[-1.0 - 0.001 * 0.1]]))
    at_start = TaskReward(
        "flip", env="construction", constants={"initial_gripper_pos": (0.1, 0.0, 0.0)}
    )
    torch.testing.assert_close(at_start(td)["reward"], torch.tensor([[-1.0]]))
    missing = TaskReward("flip", env="construction")
    missing.reset_context({AGENT_OBS: agent, OBJECTS_OBS: objects, OBJECTS_GOAL: goal})
    with pytest.raises(ValueError, match="initial_gripper_pos"):
        missing(td)


def test_task_reward_factory_and_real_states():
    """TaskReward resolves names through the registry and scores real states."""
    push = TaskReward("push", env="playground")
    assert push.task is get_task("playground", "push")
    multitower = TaskReward("multitower", env="construction")
    assert multitower.task is get_task("construction", "multitower")
    assert TaskReward(get_task("construction", "stack")).task.name == "stack"
    with pytest.raises(ValueError, match="unknown construction task 'juggle'"):
        TaskReward("juggle", env="construction")
    with pytest.raises(ValueError, match="env="):
        TaskReward("push")
    with pytest.raises(ValueError, match="no goal"):
        TaskReward("free_play", env="construction")
    with pytest.raises(ValueError, match="unknown form 'dense'"):
        TaskReward("push", env="playground", form="dense")
    # members=False scores real states [*B, N, d] directly.
    objects, goal = torch.zeros(6, 4, 12), torch.zeros(6, 4, 3)
    td = TensorDict(
        {AGENT_OBS: torch.zeros(6, 10), OBJECTS_OBS: objects, OBJECTS_GOAL: goal},
        batch_size=[6],
    )
    out = TaskReward("pick_and_place", env="construction", members=False)(td)["reward"]
    torch.testing.assert_close(out, torch.full((6, 1), -0.1))


@pytest.mark.parametrize(
    ("env", "task"),
    [
        ("playground", "push"),
        ("construction", "stack"),
        ("construction", "multitower"),
        ("construction", "pick_and_place"),
        ("construction", "throw"),
        ("construction", "flip"),
    ],
)
def test_task_reward_in_keys_are_agent_objects_goal(env, task):
    """Every task reward reads agent, objects and goal, and writes "reward"."""
    reward = TaskReward(task, env=env)
    assert reward.in_keys == [AGENT_OBS, OBJECTS_OBS, OBJECTS_GOAL]
    assert reward.out_keys == ["reward"]


def test_per_member_output_option():
    """member_mean=False writes per-member rewards whose mean is the default output."""
    objects = torch.zeros(3, 2, 4, 12)
    objects[:, 1, 0, 0] = 1.0
    goal = torch.zeros(3, 2, 4, 3)
    td = TensorDict(
        {AGENT_OBS: torch.zeros(3, 2, 10), OBJECTS_OBS: objects, OBJECTS_GOAL: goal},
        batch_size=[3],
    )
    per_member = TaskReward("pick_and_place", env="construction", member_mean=False)(
        td
    )["reward"]
    assert per_member.shape == (3, 2, 1)
    torch.testing.assert_close(
        per_member.mean(-2), TaskReward("pick_and_place", env="construction")(td)["reward"]
    )


@pytest.mark.parametrize("space", ["raw", "normalized"])
def test_the_disagreement_settings_reach_the_reward_the_recipes_build(space):
    """intrinsic_reward.space and .disagreement through builders.make_intrinsic_reward:
    in normalised space the reward divides by the model's delta normalisers' scales."""
    from ceeus_torchrl import builders
    from ceeus_torchrl.envs import PlaygroundEnv
    from ceeus_torchrl.models import GNNEnsemble
    from ceeus_torchrl.sections import DisagreementSection

    env = PlaygroundEnv(seed=0)
    model = GNNEnsemble(4, 6, 2, static_dim=5, hidden=8)
    model.module.agent_delta_norm.scale = torch.full((4,), 3.0)
    model.module.object_delta_norm.scale = torch.full((6,), 3.0)
    reward = builders.make_intrinsic_reward(DisagreementSection(disagreement="var", space=space),
                                            model, env)
    assert (reward.disagreement, reward.space) == ("var", space)
    torch.manual_seed(0)
    agent, objects = torch.randn(5, 7, 4), torch.randn(5, 7, 3, 6)
    raw = EnsembleDisagreementReward("var").module(agent, objects)
    # The variance of deltas divided by scale 3 is a ninth of the raw one.
    expected = raw / 9 if space == "normalized" else raw
    torch.testing.assert_close(reward.module(agent, objects), expected)
