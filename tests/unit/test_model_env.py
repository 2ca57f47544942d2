"""Tests of the object-centric model env (ceeus_torchrl.envs.ObjectCentricModelEnv)."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import check_env_specs
from torchrl.modules import WorldModelWrapper
from torchrl.modules.planners import CEMPlanner
from torchrl.modules.planners.cem import _PrecomputedActionsSequentialSetter

from ceeus_torchrl import keys
from ceeus_torchrl.envs import REWARD_PER_MEMBER, ObjectCentricModelEnv
from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_GOAL, OBJECTS_OBS, OBJECTS_STATIC
from ceeus_torchrl.models import GNNEnsemble, MLPEnsemble
from ceeus_torchrl.planners import ImaginationEnv

E = 5


class AgentToOrigin(nn.Module):
    """Test-only reward following the key conventions: -||agent xy||, member mean, [*B, 1]."""

    def __init__(self, per_member: bool = False) -> None:
        super().__init__()
        self.per_member = per_member
        self.contexts = []

    def reset_context(self, state):
        self.contexts.append({k: v.clone() for k, v in state.items()})

    def forward(self, agent: torch.Tensor) -> torch.Tensor:
        r = -agent[..., :2].norm(dim=-1, keepdim=True)  # [*B, E, 1]
        return r if self.per_member else r.mean(dim=-2)


class GoalDistance(nn.Module):
    """Test-only reward reading a goal key the transition does not touch."""

    def forward(self, objects: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        d = (objects[..., :2] - goal).norm(dim=-1).sum(-1, keepdim=True)  # [*B, E, 1]
        return -d.mean(dim=-2)


def _spec(n=3, goal=True):
    objects = {"observation": Unbounded((n, 6)), "static": Unbounded((n, 3))}
    if goal:
        objects["goal"] = Unbounded((n, 2))
    return Composite(
        agent=Composite(observation=Unbounded((4,))),
        objects=Composite(objects, shape=(n,)),
    )


def _env(per_member=False, model=None, reward=None):
    torch.manual_seed(0)
    model = model or GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    reward = reward or TensorDictModule(
        AgentToOrigin(per_member), [AGENT_OBS], ["reward"]
    )
    return ObjectCentricModelEnv(
        WorldModelWrapper(model, reward),
        state_spec=_spec(),
        action_spec=Bounded(-1.0, 1.0, (2,)),
    )


def _real_td(batch=(7,), seed=0):
    torch.manual_seed(seed)
    spec = _spec()
    spec["success"] = Unbounded((1,))
    td = spec.rand()
    return td.expand(*batch).clone() if batch else td


def test_reset_expands_to_members():
    """reset() copies a real state to every member and drops non-state entries."""
    env = _env()
    real = _real_td()
    td = env.reset(real)
    assert td.batch_size == (7,)
    assert td[AGENT_OBS].shape == (7, E, 4)
    assert td[OBJECTS_OBS].shape == (7, E, 3, 6)
    assert td[OBJECTS_GOAL].shape == (7, E, 3, 2)
    for m in range(E):
        torch.testing.assert_close(td[OBJECTS_OBS][:, m], real[OBJECTS_OBS])
    assert not td["done"].any()
    assert "success" not in td.keys()


def test_imagine_equals_rollout_rewards():
    """The tensor fast path gives the rewards of env.rollout from a real or a reset td."""
    env = _env()
    real = _real_td()
    actions = torch.rand(7, 6, 2) * 2 - 1
    with torch.no_grad():
        fast = env.imagine(env.expand_state(real), actions)
        for start in (real.clone(), env.reset(real)):
            ro = env.rollout(
                6,
                _PrecomputedActionsSequentialSetter(actions),
                auto_reset=False,
                tensordict=start,
                break_when_any_done=False,
            )
            torch.testing.assert_close(ro["next", "reward"].squeeze(-1), fast)
    assert fast.shape == (7, 6)
    # the members really diverge in imagination, and the model state moves
    td = env.reset(real)
    td["action"] = actions[:, 0]
    nxt = env.step(td)["next"]
    assert (nxt[AGENT_OBS][:, 0] - nxt[AGENT_OBS][:, 1]).abs().max() > 1e-5


def test_imagine_unbatched_and_per_member_rewards():
    """Unbatched imagination keeps per-member rewards [H, E]; the TensorDict step reports their mean."""
    env = _env(per_member=True)
    real = _real_td(batch=())
    actions = torch.rand(4, 2) * 2 - 1
    with torch.no_grad():
        fast = env.imagine(env.expand_state(real), actions)
        assert fast.shape == (4, E)
        td = env.reset(real)
        td["action"] = actions[0]
        out = env.step(td)["next"]
    assert REWARD_PER_MEMBER is keys.REWARD_PER_MEMBER  # moved to keys, still re-exported
    assert out[REWARD_PER_MEMBER].shape == (E, 1)
    torch.testing.assert_close(out["reward"], out[REWARD_PER_MEMBER].mean(-2))
    torch.testing.assert_close(out[REWARD_PER_MEMBER].squeeze(-1), fast[0])
    torch.testing.assert_close(out["reward"].squeeze(-1), fast[0].mean(-1))


def test_per_member_imagine_equals_rollout():
    """Batched per-member imagination [*B, H, E] equals env.rollout's reward_per_member."""
    env = _env(per_member=True)
    real = _real_td()
    actions = torch.rand(7, 5, 2) * 2 - 1
    with torch.no_grad():
        fast = env.imagine(env.expand_state(real), actions)
        ro = env.rollout(
            5,
            _PrecomputedActionsSequentialSetter(actions),
            auto_reset=False,
            tensordict=real.clone(),
            break_when_any_done=False,
        )
    assert fast.shape == (7, 5, E)
    torch.testing.assert_close(ro["next", REWARD_PER_MEMBER].squeeze(-1), fast)
    torch.testing.assert_close(ro["next", "reward"].squeeze(-1), fast.mean(-1))


def test_imagine_step_and_step_drop_in():
    """imagine is imagine_step looped over the horizon; a ``step=`` drop-in replaces it."""
    env = _env()
    assert isinstance(env, ImaginationEnv)
    real = _real_td()
    actions = torch.rand(7, 3, 2) * 2 - 1
    state = env.expand_state(real)
    with torch.no_grad():
        full = env.imagine(state, actions)
        tensors, manual = dict(state), []
        for t in range(3):
            tensors, reward = env.imagine_step(tensors, actions[:, t])
            manual.append(reward)
        assert set(tensors) == set(state) and tensors[AGENT_OBS].shape == (7, E, 4)
        torch.testing.assert_close(full, torch.stack(manual, -1))
        calls = []

        def step(tensors, action):
            calls.append(action)
            return env.imagine_step(tensors, action)

        torch.testing.assert_close(env.imagine(state, actions, step=step), full)
    assert len(calls) == 3
    torch.testing.assert_close(calls[1], actions[:, 1])
    with env.prepared(), env.prepared():  # nestable, results unchanged
        torch.testing.assert_close(env.imagine(state, actions), full)


def test_expand_state_covers_reward_keys_and_resets_context():
    """expand_state includes the reward's inputs; imagine resets the reward context once."""
    reward = TensorDictModule(GoalDistance(), [OBJECTS_OBS, OBJECTS_GOAL], ["reward"])
    env = _env(reward=reward)
    real = _real_td()
    state = env.expand_state(real)
    assert set(state) == {AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC, OBJECTS_GOAL}
    assert state[OBJECTS_GOAL].shape == (7, E, 3, 2)
    with pytest.raises(KeyError, match="goal"):
        env.expand_state(real.exclude(OBJECTS_GOAL))
    rewards = env.imagine(state, torch.zeros(7, 3, 2))
    assert rewards.shape == (7, 3)

    ctx_env = _env()
    ctx_env.imagine(ctx_env.expand_state(real), torch.zeros(7, 2, 2))
    contexts = ctx_env.reward_model.module.contexts
    assert len(contexts) == 1
    torch.testing.assert_close(contexts[0][AGENT_OBS], state[AGENT_OBS])


def test_cem_planner_runs_on_model_env():
    """TorchRL's own CEMPlanner drives the model env from real tds."""
    env = _env()
    planner = CEMPlanner(
        env, planning_horizon=4, optim_steps=2, num_candidates=16, top_k=4
    )
    real = _real_td()
    with torch.no_grad():
        action = planner(real.clone())["action"]
        single = planner(_real_td(batch=()))["action"]
    assert action.shape == (7, 2) and single.shape == (2,)
    assert action.abs().max() <= 1.0


def test_never_done_and_specs():
    """The model env is batch-unlocked, never done and passes check_env_specs."""
    env = _env()
    assert env.batch_size == () and not env.batch_locked
    assert env.any_done(env.reset(_real_td())) is False
    td = env.reset(_real_td())
    assert env.maybe_reset(td) is td
    check_env_specs(env)


def test_wrong_member_count_is_rejected():
    """A state with the wrong member count, or missing a model input, is refused."""
    env = _env()
    td = env.reset(_real_td())
    td.set(AGENT_OBS, td[AGENT_OBS][:, :3])
    with pytest.raises(ValueError, match="ensemble dim"):
        env.expand_state(td)
    with pytest.raises(KeyError, match="observation"):
        env.imagine(
            {AGENT_OBS: env.expand_state(_real_td())[AGENT_OBS]}, torch.zeros(7, 2, 2)
        )


def test_from_playground_env_and_mlp():
    """from_env builds the model env from a real env and plans with an MLP ensemble."""
    pytest.importorskip("mujoco")
    from ceeus_torchrl.envs import PlaygroundEnv

    real_env = PlaygroundEnv(seed=0)
    model = MLPEnsemble.preset("playground", num_objects=4, hidden=16)
    reward = TensorDictModule(AgentToOrigin(), [AGENT_OBS], ["reward"])
    env = ObjectCentricModelEnv.from_env(real_env, WorldModelWrapper(model, reward))
    real_keys = {
        k for k in real_env.observation_spec.keys(True, True) if k != "success"
    }
    assert set(env.observation_spec.keys(True, True)) == real_keys
    assert env.observation_spec[OBJECTS_OBS].shape == (E, 4, 6)
    assert env.action_spec.shape == real_env.action_spec.shape
    obs = real_env.reset()
    with torch.no_grad():
        r = env.imagine(env.expand_state(obs), torch.zeros(3, 2).clamp(-1, 1))
        planner = CEMPlanner(
            env, planning_horizon=3, optim_steps=1, num_candidates=8, top_k=2
        )
        action = planner(obs.clone())["action"]
    assert r.shape == (3,) and action.shape == (2,)
    nxt = real_env.step(obs.set("action", action))
    assert nxt[("next", *AGENT_OBS)].shape == (4,)


def test_rollout_from_a_real_state_resets_the_reward_context():
    """env.rollout from a real state gives a stateful task reward its context, as imagine does."""
    from ceeus_torchrl.envs import ConstructionEnv
    from ceeus_torchrl.rewards import TaskReward

    real_env = ConstructionEnv(2, "stack", seed=0, backend="simple")
    torch.manual_seed(0)
    model = GNNEnsemble(agent_dim=10, object_dim=12, action_dim=4, hidden=16, ensemble_size=E)
    reward = TaskReward.from_env(real_env)
    env = ObjectCentricModelEnv.from_env(real_env, WorldModelWrapper(model, reward))
    real = real_env.reset().unsqueeze(0).expand(3).clone()
    actions = torch.rand(3, 4, 4) * 2 - 1
    with torch.no_grad():
        fast = env.imagine(env.expand_state(real), actions)
        reward.reset()  # the rollout below must capture the context itself
        ro = env.rollout(4, _PrecomputedActionsSequentialSetter(actions), auto_reset=False,
                         tensordict=real.clone(), break_when_any_done=False)
    torch.testing.assert_close(ro["next", "reward"].squeeze(-1), fast)
