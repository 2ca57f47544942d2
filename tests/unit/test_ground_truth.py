"""The simulator as the world model (``ceeus_torchrl.envs.GroundTruthModelEnv``).

An imagined step from a state must be the real env's step from that state, for
every env, with several objects; planning with it is seeded and plugs into
``ICEMPlanner`` like a learned model.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs import InitTracker, TransformedEnv, check_env_specs

from ceeus_torchrl.envs import (
    ConstructionEnv,
    GroundTruthModelEnv,
    PlaygroundEnv,
    RoboDeskEnv,
)
from ceeus_torchrl.keys import SIM_STATE
from ceeus_torchrl.planners import ICEMPlanner
from ceeus_torchrl.rewards import TaskReward

ENVS = {
    "playground": lambda: PlaygroundEnv(
        objects=("cube", "cube", "cylinder", "pyramid"), task="push", seed=3,
        observe_sim_state=True),
    "construction": lambda: ConstructionEnv(num_blocks=3, task="stack", seed=3,
                                            observe_sim_state=True),
    "robodesk": lambda: RoboDeskEnv(task="open_drawer", seed=3, observe_sim_state=True),
}


@pytest.fixture(scope="module", params=sorted(ENVS))
def env(request):
    env = ENVS[request.param]()
    yield env
    env.close()


def _model_env(env, threads=1):
    return GroundTruthModelEnv(env, TaskReward.from_env(env, member_mean=False), threads=threads)


def test_the_sim_state_is_an_observation_that_passes_the_spec_check(env):
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td[SIM_STATE].dtype == torch.float64
    assert td[SIM_STATE].shape == (env.sim_state_size,)


@pytest.mark.parametrize("threads", [1, 2])
def test_an_imagined_step_is_the_real_step_from_the_same_state(env, threads):
    """Several steps from states along a real random rollout, three candidates at once."""
    model_env = _model_env(env, threads)
    rng = np.random.default_rng(0)
    td = env.reset()
    for _ in range(4):  # move away from the reset state: objects in motion
        td = env.step(td.set("action", torch.as_tensor(
            rng.uniform(-1, 1, env.action_dim), dtype=torch.float32)))["next"]
    saved = env.get_sim_state()
    actions = torch.as_tensor(rng.uniform(-1, 1, (3, env.action_dim)), dtype=torch.float32)
    state = model_env.expand_state(td.expand(3).contiguous())
    model_env.reward_model.reset_context(state)  # as imagine() does (Stacking's next block)
    nxt, reward = model_env.imagine_step(state, actions)
    assert reward.shape == (3, 1)
    for i in range(3):
        env.set_sim_state(saved)
        env.sync_task_state()
        real = env.step(td.clone().set("action", actions[i]))["next"]
        torch.testing.assert_close(nxt["agent", "observation"][i, 0],
                                   real["agent", "observation"], rtol=0, atol=0)
        torch.testing.assert_close(nxt["objects", "observation"][i, 0],
                                   real["objects", "observation"], rtol=0, atol=0)
        torch.testing.assert_close(nxt[SIM_STATE][i, 0], real[SIM_STATE], rtol=0, atol=0)
        torch.testing.assert_close(reward[i, 0], real["reward"][0], rtol=1e-6, atol=1e-6)
    # Imagination never touched the real env's simulator.
    env.set_sim_state(saved)
    np.testing.assert_array_equal(env.get_sim_state(), saved)


def test_a_planning_call_is_seeded_and_leaves_the_real_env_alone(env):
    model_env = _model_env(env)
    td = env.reset()
    before = env.get_sim_state()
    actions = []
    for _ in range(2):
        planner = ICEMPlanner(model_env, num_samples=6, num_elites=2, planning_horizon=3,
                              iterations=2, seed=5, compile=False)
        actions.append(planner(td.clone())["action"])
    torch.testing.assert_close(actions[0], actions[1], rtol=0, atol=0)
    np.testing.assert_array_equal(env.get_sim_state(), before)


def test_planning_with_the_simulator_pushes_an_object_to_its_goal():
    """PLAYGROUND push, one object next to its goal: the simulator-planned episode solves it."""
    env = TransformedEnv(PlaygroundEnv(objects=("cube",), task="push", seed=0,
                                       max_episode_steps=40, observe_sim_state=True),
                         InitTracker())
    base = env.base_env
    td = env.reset()
    qpos = base.data.qpos
    # Goal at (0, 0); the box 0.8 to its right (outside the 0.35 success radius), the
    # agent behind it.
    base._goal[:] = 0.0
    qpos[base._obj_qpos[0, 0]], qpos[base._obj_qpos[0, 1]] = 0.8, 0.0
    qpos[base._agent_qpos[0]], qpos[base._agent_qpos[1]] = 1.2, 0.0
    base.set_sim_state(base.get_sim_state())
    base.sync_task_state()
    td.update(base._observation_td()[0])
    planner = ICEMPlanner(_model_env(base), base.task_def.planner_config(
        num_samples=32, num_elites=5, planning_horizon=15), seed=0, compile=False)
    with torch.no_grad():
        rollout = env.rollout(40, planner, tensordict=td, auto_reset=False)
    assert rollout["next", "success"][-1].item() == 1.0


def test_an_env_without_the_simulator_state_is_refused_in_one_line():
    env = PlaygroundEnv(task="push", seed=0)
    with pytest.raises(ValueError, match="observe_sim_state=True"):
        _model_env(env)


def test_the_planner_never_compiles_the_simulator_step():
    env = PlaygroundEnv(task="push", seed=0, observe_sim_state=True)
    with pytest.warns(UserWarning, match="nothing to compile"):
        planner = ICEMPlanner(_model_env(env), num_samples=4, num_elites=2,
                              planning_horizon=2, compile=True)
    assert not planner.compiled
