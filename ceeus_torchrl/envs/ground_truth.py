"""The simulator itself as the planner's world model.

:class:`GroundTruthModelEnv` is an :class:`~ceeus_torchrl.envs.ObjectCentricModelEnv`
whose transition is the real physics (the original code's ``GroundTruthModel``):
each imagined step writes every candidate's MuJoCo state into a simulator,
applies the action with the env's own code and reads the next state and
observation back. The reward is the same task reward module as for a learned
model, so planning with it bounds from above what any learned model can do with
the same task, planner settings and episodes.

The real env must observe its simulator state (``observe_sim_state=True``); the
planner starts each imagined rollout from that ``"sim_state"`` entry.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torchrl.data import Composite
from torchrl.envs import EnvBase
from torchrl.modules import WorldModelWrapper

from ceeus_torchrl.envs._mujoco_base import ObjectCentricMujocoEnv
from ceeus_torchrl.envs.model_based import ObjectCentricModelEnv, _unbatch
from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, SIM_STATE

__all__ = ["GroundTruthModelEnv", "SimulatorTransition"]


def _base_env(env: EnvBase) -> EnvBase:
    while hasattr(env, "base_env"):  # TransformedEnv
        env = env.base_env
    return env


class SimulatorTransition(torch.nn.Module):
    """The real physics as a transition: ``(sim_state, action) -> (sim_state, agent, objects)``.

    Every row of the batch is one candidate: its state is written into one of
    ``threads`` simulators (:meth:`ObjectCentricMujocoEnv.physics_twin` of the
    env, which share its model), stepped once with the env's own action code
    and read back. With ``threads > 1`` the rows are split among the
    simulators, each on its own thread (MuJoCo releases the GIL while it steps).

    Args:
        env: the real env (an :class:`ObjectCentricMujocoEnv`); it is not touched.
        threads: simulators stepping in parallel.
    """

    ensemble_size = 1

    def __init__(self, env: ObjectCentricMujocoEnv, threads: int = 1) -> None:
        super().__init__()
        if int(threads) < 1:
            raise ValueError(f"SimulatorTransition: threads must be >= 1, got {threads}")
        self._twins = [env.physics_twin() for _ in range(int(threads))]
        self._pool = ThreadPoolExecutor(int(threads)) if int(threads) > 1 else None
        self.state_size = env.sim_state_size
        self.agent_dim, self.object_dim = env.agent_dim, env.object_dim
        self.num_objects = env.num_objects

    def forward(
        self, sim_state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step of every candidate.

        Args:
            sim_state: ``[*B, 1, S]`` float64 (the ensemble dim is the single "member").
            action: ``[*B, A]``.

        Returns:
            The next ``sim_state`` ``[*B, 1, S]``, agent ``[*B, 1, d_agent]`` and
            objects ``[*B, 1, N, d_obj]`` (float32, as the real env reports them).
        """
        lead = action.shape[:-1]
        states = sim_state.detach().to("cpu", torch.float64).reshape(-1, self.state_size).numpy()
        # As the real env: float64 actions clipped to the bounds.
        actions = np.clip(action.detach().to("cpu", torch.float64).reshape(states.shape[0], -1)
                          .numpy(), -1.0, 1.0)
        rows = states.shape[0]
        next_states = np.empty_like(states)
        agent = np.empty((rows, self.agent_dim), dtype=np.float32)
        objects = np.empty((rows, self.num_objects, self.object_dim), dtype=np.float32)

        def run(twin: ObjectCentricMujocoEnv, chunk: range) -> None:
            for i in chunk:
                twin.set_sim_state(states[i])
                twin._simulate(actions[i])
                obs = twin._observation()
                agent[i], objects[i] = obs["agent"], obs["objects"]
                next_states[i] = twin.get_sim_state()

        if self._pool is None:
            run(self._twins[0], range(rows))
        else:
            bounds = np.linspace(0, rows, len(self._twins) + 1).astype(int)
            jobs = [self._pool.submit(run, twin, range(lo, hi))
                    for twin, lo, hi in zip(self._twins, bounds[:-1], bounds[1:], strict=True)]
            for job in jobs:
                job.result()
        device = action.device
        return (
            torch.from_numpy(next_states).reshape(*lead, 1, self.state_size).to(device),
            torch.from_numpy(agent).reshape(*lead, 1, self.agent_dim).to(device),
            torch.from_numpy(objects).reshape(*lead, 1, self.num_objects, self.object_dim)
            .to(device),
        )


class GroundTruthModelEnv(ObjectCentricModelEnv):
    """A model env that imagines with the real simulator (one "member", ``E = 1``).

    The state holds the real env's agent and object entries (which the reward
    reads) and ``"sim_state"`` (which the physics reads); static features and
    goals are carried along. It plugs into :class:`~ceeus_torchrl.planners.ICEMPlanner`
    like any model env; its step runs NumPy and MuJoCo, so it is never compiled.

    Args:
        env: the real env, built with ``observe_sim_state=True`` (it may be
            wrapped in transforms; it is not stepped by the planner).
        reward: the task reward module, e.g. ``TaskReward.from_env(env, member_mean=False)``.
        threads: simulators stepping candidates in parallel.

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.envs import PlaygroundEnv
        >>> from ceeus_torchrl.planners import ICEMPlanner
        >>> from ceeus_torchrl.rewards import TaskReward
        >>> env = PlaygroundEnv(task="push", seed=0, observe_sim_state=True)
        >>> model_env = GroundTruthModelEnv(env, TaskReward.from_env(env, member_mean=False))
        >>> planner = ICEMPlanner(model_env, num_samples=8, num_elites=2, planning_horizon=3,
        ...                       seed=0)
        >>> planner(env.reset())["action"].shape
        torch.Size([2])
    """

    compilable = False
    """The step is NumPy and MuJoCo: :class:`~ceeus_torchrl.planners.ICEMPlanner` plans it eagerly."""

    def __init__(self, env: EnvBase, reward: torch.nn.Module, *, threads: int = 1) -> None:
        base = _base_env(env)
        if not isinstance(base, ObjectCentricMujocoEnv):
            raise ValueError(
                f"GroundTruthModelEnv: {type(base).__name__} is not a MuJoCo env of this "
                "library (PlaygroundEnv, ConstructionEnv, RoboDeskEnv); it has no simulator "
                "to plan with"
            )
        if not base.observe_sim_state:
            raise ValueError(
                f"GroundTruthModelEnv: build the {type(base).__name__} with "
                "observe_sim_state=True, so that its observations carry the simulator state"
            )
        nb = len(env.batch_size)
        obs = _unbatch(env.observation_spec, nb)
        state = Composite()
        for key in (AGENT_OBS, OBJECTS_OBS, ("objects", "static"), ("objects", "goal"),
                    SIM_STATE):
            if key in obs.keys(True, True):
                state[key] = obs[key]
        transition = TensorDictModule(SimulatorTransition(base, threads),
                                      in_keys=[SIM_STATE, ACTION],
                                      out_keys=[SIM_STATE, AGENT_OBS, OBJECTS_OBS])
        super().__init__(
            WorldModelWrapper(transition, reward),
            state_spec=state,
            action_spec=_unbatch(env.action_spec, nb),
            ensemble_size=1,
            done_spec=_unbatch(env.full_done_spec, nb),
            device="cpu",
        )
        self.threads = int(threads)
