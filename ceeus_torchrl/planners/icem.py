"""The iCEM planner as a TorchRL :class:`~torchrl.modules.planners.MPCPlannerBase`.

:class:`ICEMPlanner` keeps what a TorchRL policy needs around the pure loop of
:mod:`ceeus_torchrl.planners.icem_loop`: the planning state of every env of a
batch (warm-started mean, kept elites) and its resets, seeded generators,
the state an exact resume needs, and the evaluation of candidates. With an
env that implements :class:`ImaginationEnv` (the
:class:`~ceeus_torchrl.envs.ObjectCentricModelEnv`), candidates are rolled out
on plain tensors with static shapes, optionally ``torch.compile``'d; any
other env that ``MPCPlannerBase`` accepts is rolled out with ``env.rollout``,
rewards after the first ``done`` ignored.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase

from ceeus_torchrl.planners.colored_noise import noise_sampler
from ceeus_torchrl.planners.config import ICEMConfig
from ceeus_torchrl.planners.icem_loop import icem_optimize
from ceeus_torchrl.planners.imagination import (
    MATMUL_DTYPES,
    checked_matmul_dtype,
    imagined_step,
    implements_imagination,
    rollout_rewards,
    trajectory_costs,
)
from ceeus_torchrl.planners.plan_state import PlanState, action_bounds

__all__ = ["MATMUL_DTYPES", "ICEMPlanner"]

logger = logging.getLogger(__name__)


class ICEMPlanner(MPCPlannerBase):
    """iCEM model-predictive controller (CEE-US Algorithm S1; the loop is :func:`icem_optimize`).

    Each call plans from the state in the input tensordict and writes the action
    to execute. The warm start persists across calls, separately for every env
    of a leading batch, and is forgotten where the input carries ``"is_init"``
    (TorchRL's ``InitTracker``), ``"_reset"``, ``"reset"`` or a root ``"done"``,
    by :meth:`reset_plan`, and when the batch shape changes. :meth:`reset` is
    the env's, as for TorchRL's planners (``CEMPlanner(env).reset(td)`` is
    ``env.reset(td)`` through ``TensorDictModule``'s attribute fallback).

    Costs are the negative rewards reduced over the horizon (``sum``, or the
    best single step); per-member rewards ``[*B, E, 1]`` are reduced per member
    first, then averaged (paper §B). NaN costs become ``+inf``, are counted in
    :attr:`nan_cost_count` and logged. Env ``i`` of a batch draws from a
    generator seeded ``seed + i``, so a batch plans as each env alone would.

    Args:
        env: a batch-unlocked env (a model env); its action spec gives the bounds.
            An :class:`ImaginationEnv` (``ObjectCentricModelEnv``) is planned on
            plain tensors, any other env through ``env.rollout``.
        config: the settings (:class:`ICEMConfig`; default: Table S3; a task's:
            ``get_task(env, name).planner_config()``).
        seed: base seed of the generators; ``None`` draws one from torch's global generator.
        compile: ``torch.compile`` the imagined step (a dict: ``torch.compile``'s
            keyword arguments; ``None``: on CUDA only; see
            :func:`~ceeus_torchrl.planners.imagination.imagined_step`). On a CPU the
            first call compiles for 20-30 s, later calls run about twice as fast.
        matmul_dtype: ``"float32"`` (the paper's) or ``"bfloat16"``: the world model's
            hidden GEMMs in bf16 while planning (docs/deviations.md D32).
        ensemble_size: E for ``elite_std_over_ensemble_copies`` (``None``: ``env.ensemble_size`` or 1).
        reward_key: reward key of the ``env.rollout`` path.
        action_key: where the action is written.
        **settings: :class:`ICEMConfig` fields overriding ``config``.

    Attributes:
        last_plan: diagnostics of the latest call (flattened batch ``Bf``):
            ``"actions"`` ``[Bf, n, H, A]`` and ``"costs"`` ``[Bf, n]`` of the last
            iteration's pool, ``"elite_mean"`` ``[Bf, H, A]``, ``"best_costs"``
            ``[iterations, Bf]``.
        nan_cost_count, last_nan_cost_count: NaN candidate costs so far, and in the latest call.
        compiled: whether the imagined step is compiled.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl.envs.model_based import ModelBasedEnvBase
        >>> from torchrl.modules import CEMPlanner, WorldModelWrapper
        >>> class PointEnv(ModelBasedEnvBase):  # a point moving by 0.1 x action towards (1, 1)
        ...     def __init__(self):
        ...         super().__init__(WorldModelWrapper(
        ...             TensorDictModule(lambda p, a: p + 0.1 * a, ["pos", "action"], ["pos"]),
        ...             TensorDictModule(lambda p: -(p - 1).norm(dim=-1, keepdim=True),
        ...                              ["pos"], ["reward"])))
        ...         self.observation_spec = Composite(pos=Unbounded((2,)))
        ...         self.action_spec = Bounded(-1.0, 1.0, (2,))
        ...         self.reward_spec = Unbounded((1,))
        ...     def _reset(self, td):
        ...         return td.select("pos").clone()
        >>> planner = ICEMPlanner(PointEnv(), ICEMConfig(planning_horizon=10, num_samples=32), seed=0)
        >>> start = TensorDict(pos=torch.zeros(2))
        >>> planner(start)["action"].shape
        torch.Size([2])
        >>> cem = CEMPlanner(PointEnv(), planning_horizon=2, optim_steps=1, num_candidates=8, top_k=2)
        >>> bool((planner.reset(start) == cem.reset(start)).all())  # the env's reset, as TorchRL's
        True
        >>> planner.reset_plan()  # forget the warm start
        >>> planner.planning_state()["mean"] is None
        True
    """

    def __init__(
        self, env: EnvBase, config: ICEMConfig | None = None, *, seed: int | None = None,
        compile: bool | Mapping[str, Any] | None = None,
        matmul_dtype: str | torch.dtype | None = "float32", ensemble_size: int | None = None,
        reward_key: NestedKey = ("next", "reward"), action_key: NestedKey = "action",
        **settings: Any,
    ) -> None:
        super().__init__(env=env, action_key=action_key)
        if config is not None and not isinstance(config, ICEMConfig):
            raise TypeError(f"ICEMPlanner: config must be an ICEMConfig, got {type(config).__name__} "
                            "(pass single settings as keywords, e.g. planning_horizon=40)")
        self.config = (config or ICEMConfig()).replace(**settings)
        self._cfg = self.config.resolved()
        self.reward_key = reward_key
        self.fast_path = implements_imagination(env)
        self.ensemble_size = int(ensemble_size or getattr(env, "ensemble_size", 1))
        self._action_shape = tuple(self.action_spec.shape)
        for name, value in action_bounds(self.action_spec).items():  # buffers: .to(device) moves them
            self.register_buffer(f"_{name}", value, persistent=False)
        self._action_numel, self._dtype = self._mid.numel(), self._mid.dtype
        self._step = imagined_step(env, compile, self._device)
        self.compiled = self._step is not None
        self.matmul_dtype = checked_matmul_dtype(env, matmul_dtype)
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64).item())
        self.plan_state = PlanState(seed, self._cfg.planning_horizon, self._cfg.num_reused,
                                    self._initial_mean)
        self.nan_cost_count = self.last_nan_cost_count = 0
        self._warned_nan = False
        self.last_plan: dict[str, torch.Tensor] = {}

    # ------------------------------------------------------------------ state
    @property
    def _device(self) -> torch.device:
        return self._mid.device

    @property
    def _seed(self) -> int:
        return self.plan_state.seed

    def reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        """``self.env.reset(...)``, as TorchRL's ``CEMPlanner(env).reset`` (through
        ``TensorDictModule``'s attribute fallback); the plan stays: see :meth:`reset_plan`."""
        return self.env.reset(tensordict, **kwargs)

    def reset_plan(self, mask: torch.Tensor | None = None) -> None:
        """Forget the warm-started mean and the kept elites of the envs where the bool
        ``mask`` over the (flattened) batch is True (``None``: of all): their next call
        plans from scratch, as at the start of an episode (what ``"is_init"`` does)."""
        self.plan_state.forget(mask)

    def set_seed(self, seed: int) -> None:
        """Re-seed the generators (env ``i`` of a batch uses ``seed + i``)."""
        self.plan_state.reseed(seed)

    def planning_state(self) -> dict[str, Any]:
        """Everything an exact resume needs: generator states and the warm start
        (tensors, numbers and ``None`` only: ``torch.load(weights_only=True)`` reads it)."""
        return self.plan_state.state_dict()

    def load_planning_state(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`planning_state` returned (on the planner's device)."""
        self.plan_state.load_state_dict(state, self._device)

    def _initial_mean(self, batch: int) -> torch.Tensor:
        return self._mid.expand(batch, self._cfg.planning_horizon, self._action_numel).clone()

    # ------------------------------------------------------------- evaluation
    def _evaluator(self, tensordict: TensorDictBase, batch: int) -> Callable[[torch.Tensor], torch.Tensor]:
        if not self.fast_path:
            rewards = rollout_rewards(self.env, tensordict, batch, action_key=self.action_key,
                                      action_shape=self._action_shape, reward_key=self.reward_key)
            return lambda actions: trajectory_costs(rewards(actions), self._cfg)
        state = self.env.expand_state(tensordict)

        def imagined(actions: torch.Tensor) -> torch.Tensor:
            num = actions.shape[1]
            start = {key: value.unsqueeze(1).expand(batch, num, *value.shape[1:])
                     for key, value in state.items()}
            return trajectory_costs(self.env.imagine(start, actions, step=self._step), self._cfg)

        return imagined

    # --------------------------------------------------------------- planning
    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Plan from every state of ``tensordict`` and return the actions ``[*B, *action_shape]``."""
        if not self.fast_path:
            return self._plan(tensordict)
        # The models' inference weights (e.g. the GNN's folded layers) are
        # prepared once for the whole call instead of at every model step.
        with self.env.prepared(matmul_dtype=self.matmul_dtype):
            return self._plan(tensordict)

    def _plan(self, tensordict: TensorDictBase) -> torch.Tensor:
        batch_shape = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch_shape) != 1 else tensordict
        batch = flat.batch_size[0]
        plan = self.plan_state
        began = plan.prepare(tensordict, batch, self._action_numel, self._device, self._dtype)
        if began is not None:
            self.reset_plan(began)
        result = icem_optimize(
            self._cfg, self._evaluator(flat, batch),
            noise_sampler(self._cfg, self.plan_state, batch, self._action_numel, self._device,
                          self._dtype),
            mean=plan.mean, elites=plan.elites, has_elites=plan.has_elites,
            low=self._low, high=self._high, half_range=self._half,
            ensemble_copies=self.ensemble_size,
        )
        if self._cfg.num_reused > 0:
            plan.elites = result.elites.clone()
            plan.has_elites = torch.ones_like(plan.has_elites)
        plan.mean = result.mean.clone()
        self.last_plan = {"actions": result.pool, "costs": result.pool_costs,
                          "elite_mean": result.elite_mean, "best_costs": result.best_costs}
        self._record_nans(int(result.nan_count))
        return result.action.reshape(*batch_shape, *self._action_shape)

    def _record_nans(self, count: int) -> None:
        self.last_nan_cost_count = count
        if count == 0:
            return
        self.nan_cost_count += count
        msg = (f"ICEMPlanner: {count} candidate cost(s) were NaN in this call and were "
               f"excluded from the elites ({self.nan_cost_count} so far)")
        logger.warning(msg)
        if not self._warned_nan:
            warnings.warn(msg, RuntimeWarning, stacklevel=3)
            self._warned_nan = True

    def extra_repr(self) -> str:
        return f"{self.config}, fast_path={self.fast_path}, compiled={self.compiled}"
