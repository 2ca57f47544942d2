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
import math
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Bounded
from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase

from ceeus_torchrl.compile import compile_or_none, warn_compile_fallback
from ceeus_torchrl.keys import REWARD_PER_MEMBER
from ceeus_torchrl.planners.colored_noise import colored_noise_actions
from ceeus_torchrl.planners.config import ICEMConfig
from ceeus_torchrl.planners.icem_loop import icem_optimize
from ceeus_torchrl.planners.imagination import implements_imagination

__all__ = ["MATMUL_DTYPES", "ICEMPlanner"]

logger = logging.getLogger(__name__)

_RESET_KEYS: tuple[NestedKey, ...] = ("is_init", "_reset", "reset", "done")
MATMUL_DTYPES = {"float32": None, "bfloat16": torch.bfloat16}
"""``matmul_dtype`` names and the GEMM dtype each selects (``None``: the model's own)."""


class _ActionSequence:
    """``env.rollout`` policy that writes step ``t`` of precomputed actions."""

    def __init__(self, actions: torch.Tensor, action_key: NestedKey) -> None:
        self.actions, self.action_key, self.step = actions, action_key, 0

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.action_key, self.actions[:, :, self.step])
        self.step += 1
        return tensordict


class ICEMPlanner(MPCPlannerBase):
    """iCEM model-predictive controller (CEE-US Algorithm S1).

    Each call plans from the state in the input tensordict and writes the
    action to execute. The planning state persists across calls within an
    episode, separately for every env of a leading batch, and is reset (i)
    where the input carries ``"is_init"`` (TorchRL's ``InitTracker``),
    ``"_reset"``, ``"reset"`` or a root ``"done"`` set to True, (ii) by
    :meth:`reset_plan`, and (iii) whenever the batch shape changes.

    :meth:`reset` is the env's, as in TorchRL's planners: ``MPCPlannerBase``
    is a ``TensorDictModule`` wrapping the env, whose attribute fallback
    makes ``CEMPlanner(env).reset(td)`` return ``env.reset(td)``. So a
    generic helper may call ``policy.reset()`` on either; the planning state
    is forgotten by :meth:`reset_plan` (or ``"is_init"`` in the input).

    Costs are the negative rewards reduced over the horizon (``sum``, or the
    best single step). Where the reward module returns per-member rewards
    ``[*B, E, 1]``, each member's trajectory is reduced first and the members
    are averaged (paper §B); member-mean rewards are reduced as they are.
    NaN costs become ``+inf`` (never an elite nor executed while K finite
    costs exist), are counted in :attr:`nan_cost_count` and logged.

    Randomness comes from the planner's own generators: env ``i`` of a batch
    draws from a generator seeded ``seed + i``, so planning a batch gives the
    same actions as planning each env alone with seed ``seed + i``.

    Args:
        env: a batch-unlocked env (a model env); its action spec gives the bounds.
        config: the settings (:class:`ICEMConfig`; default: Table S3). A
            task's come from ``get_task(env, name).planner_config()``.
        seed: base seed of the generators; ``None`` draws one from torch's
            global generator (so ``torch.manual_seed`` makes it reproducible).
        compile: ``torch.compile`` one imagined step of an
            :class:`ImaginationEnv` (a dict is passed to
            ``torch.compile`` as keyword arguments, over
            :func:`~ceeus_torchrl.compile.default_compile_kwargs`: static
            shapes, and CUDA graphs on CUDA). ``None`` compiles on CUDA
            only; on CPU the first call compiles for 20-30 s and later calls
            run about twice as fast (``benchmarks/bench_planner.py``). Where
            compiling cannot apply (an env without the fast path,
            ``torch.compile`` unavailable or failing), the planner warns once
            (:class:`~ceeus_torchrl.compile.CompileFallbackWarning`, a
            ``UserWarning``) and plans eagerly.
        matmul_dtype: ``"float32"`` (the paper's precision) or ``"bfloat16"``:
            the world model's hidden GEMMs in bfloat16 while planning, through
            ``env.prepared(matmul_dtype=...)`` (not the paper's; docs/deviations.md D32).
        ensemble_size: E for ``elite_std_over_ensemble_copies``; ``None``
            reads ``env.ensemble_size`` where the env has one, else 1.
        reward_key: reward key of the ``env.rollout`` path.
        action_key: where the action is written.
        **settings: :class:`ICEMConfig` fields overriding ``config``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl.envs.model_based import ModelBasedEnvBase
        >>> from torchrl.modules import WorldModelWrapper
        >>> class Step(torch.nn.Module):
        ...     def forward(self, pos, action):
        ...         return pos + 0.1 * action
        >>> class Reward(torch.nn.Module):
        ...     def forward(self, pos):
        ...         return -(pos - 1.0).norm(dim=-1, keepdim=True)
        >>> class PointEnv(ModelBasedEnvBase):
        ...     def __init__(self):
        ...         super().__init__(WorldModelWrapper(
        ...             TensorDictModule(Step(), ["pos", "action"], ["pos"]),
        ...             TensorDictModule(Reward(), ["pos"], ["reward"])))
        ...         self.observation_spec = Composite(pos=Unbounded((2,)))
        ...         self.action_spec = Bounded(-1.0, 1.0, (2,))
        ...         self.reward_spec = Unbounded((1,))
        ...     def _reset(self, td):
        ...         return td.select("pos").clone()
        >>> env = PointEnv()
        >>> planner = ICEMPlanner(env, ICEMConfig(planning_horizon=10, num_samples=32), seed=0)
        >>> planner(TensorDict(pos=torch.zeros(2)))["action"].shape
        torch.Size([2])

        ``reset`` is the env's, as for TorchRL's planners; ``reset_plan``
        forgets the warm start:

        >>> from torchrl.modules import CEMPlanner
        >>> cem = CEMPlanner(env, planning_horizon=2, optim_steps=1, num_candidates=8, top_k=2)
        >>> start = TensorDict(pos=torch.ones(2))
        >>> bool((planner.reset(start) == cem.reset(start)).all())
        True
        >>> planner.planning_state()["mean"] is None
        False
        >>> planner.reset_plan()
        >>> planner.planning_state()["mean"] is None
        True
    """

    def __init__(
        self,
        env: EnvBase,
        config: ICEMConfig | None = None,
        *,
        seed: int | None = None,
        compile: bool | Mapping[str, Any] | None = None,
        matmul_dtype: str | torch.dtype | None = "float32",
        ensemble_size: int | None = None,
        reward_key: NestedKey = ("next", "reward"),
        action_key: NestedKey = "action",
        **settings: Any,
    ) -> None:
        super().__init__(env=env, action_key=action_key)
        if config is not None and not isinstance(config, ICEMConfig):
            raise TypeError(
                f"ICEMPlanner: config must be an ICEMConfig, got {type(config).__name__} "
                "(pass single settings as keywords, e.g. planning_horizon=40)"
            )
        config = (config or ICEMConfig()).replace(**settings)
        self.config = config
        self._cfg = config.resolved()
        self.reward_key = reward_key
        self.fast_path = implements_imagination(env)
        if ensemble_size is None:
            ensemble_size = getattr(env, "ensemble_size", 1)
        self.ensemble_size = int(ensemble_size)

        spec = self.action_spec
        self._action_shape = tuple(spec.shape)
        adim = int(math.prod(self._action_shape)) if self._action_shape else 1
        self._action_numel = adim
        device = spec.device if spec.device is not None else torch.device("cpu")
        self._dtype = spec.dtype if spec.dtype.is_floating_point else torch.get_default_dtype()
        if isinstance(spec, Bounded):
            low = spec.space.low.to(device, self._dtype).reshape(-1)
            high = spec.space.high.to(device, self._dtype).reshape(-1)
            mid, half = (low + high) / 2, (high - low) / 2
        else:
            low = torch.full((adim,), -math.inf, device=device, dtype=self._dtype)
            high = -low
            mid, half = torch.zeros_like(low), torch.ones_like(low)
        # Buffers, so that ``planner.to(device)`` moves them.
        for name, value in (("_low", low), ("_high", high), ("_mid", mid), ("_half", half)):
            self.register_buffer(name, value, persistent=False)

        if compile is None:
            compile = (self._device.type == "cuda" and self.fast_path
                       and getattr(env, "compilable", True))
        elif compile and not self.fast_path:
            # Asked for, not possible: say so once, here, rather than ignore it.
            warn_compile_fallback(
                "ICEMPlanner",
                f"{type(env).__name__} does not implement ImaginationEnv (e.g. "
                "ObjectCentricModelEnv), so candidates are rolled out with "
                "env.rollout, which has no step to compile",
                stacklevel=2,
            )
            compile = False
        elif compile and not getattr(env, "compilable", True):
            warn_compile_fallback(
                "ICEMPlanner",
                f"{type(env).__name__} steps a simulator outside torch, so there is nothing "
                "to compile",
                stacklevel=2,
            )
            compile = False
        self._step: Callable | None = None
        if compile:  # only an ImaginationEnv (checked above) has an imagine_step
            self._step = compile_or_none(
                env.imagine_step, compile, self._device, owner="ICEMPlanner"
            )
        self.compiled = self._step is not None
        """Whether the imagined step is compiled."""

        self.matmul_dtype = self._matmul_dtype(matmul_dtype)
        if self.matmul_dtype is not None:
            if not self.fast_path:
                raise ValueError(
                    f"ICEMPlanner: matmul_dtype={matmul_dtype!r} needs an ImaginationEnv "
                    "with prepared(matmul_dtype=...) (ObjectCentricModelEnv)"
                )
            with env.prepared(matmul_dtype=self.matmul_dtype):  # fails early if unsupported
                pass

        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64).item())
        self._seed = int(seed)
        self._generators: list[torch.Generator] = []
        self.nan_cost_count = 0
        """Total number of candidate costs that were NaN (and replaced by +inf)."""
        self.last_nan_cost_count = 0
        """NaN candidate costs in the most recent call."""
        self._warned_nan = False
        self.last_plan: dict[str, torch.Tensor] = {}
        """Diagnostics of the latest call (flattened batch ``Bf``): ``"actions"``
        ``[Bf, n, H, A]`` and ``"costs"`` ``[Bf, n]`` of the last iteration's
        pool, ``"elite_mean"`` ``[Bf, H, A]`` and ``"best_costs"``
        ``[iterations, Bf]``, the lowest cost of every iteration."""
        self.reset_plan()

    @staticmethod
    def _matmul_dtype(value: str | torch.dtype | None) -> torch.dtype | None:
        name = "float32" if value is None else str(value).removeprefix("torch.")
        if name not in MATMUL_DTYPES:
            raise ValueError(
                f"ICEMPlanner: matmul_dtype must be one of {sorted(MATMUL_DTYPES)}, got {value!r}"
            )
        return MATMUL_DTYPES[name]

    # ------------------------------------------------------------------ state
    @property
    def _device(self) -> torch.device:
        return self._mid.device

    def reset(
        self, tensordict: TensorDictBase | None = None, **kwargs: Any
    ) -> TensorDictBase:
        """Reset the env, as ``reset`` of TorchRL's planners does: ``self.env.reset(...)``.

        TorchRL's ``CEMPlanner(env).reset`` resolves, through
        ``TensorDictModule``'s attribute fallback, to the wrapped env's
        ``reset``; this is the same, spelled out. It leaves the planning
        state alone: see :meth:`reset_plan`.

        Args:
            tensordict: passed to ``env.reset``.
            **kwargs: passed to ``env.reset``.

        Returns:
            What ``env.reset`` returns.

        Examples:
            See the class example (the same as TorchRL's ``CEMPlanner``).
        """
        return self.env.reset(tensordict, **kwargs)

    def reset_plan(self, mask: torch.Tensor | None = None) -> None:
        """Forget the planning state: the warm-started mean and the kept elites.

        The next call then plans from scratch, as at the start of an episode
        (what ``"is_init"`` in the input does per env). This was called
        ``reset`` before; :meth:`reset` is now the env's, as in TorchRL.

        Args:
            mask: optional bool tensor over the (flattened) env batch; only the
                envs where it is True are reset. ``None`` resets all.

        Examples:
            See the class example.
        """
        if mask is None or self._mean is None:
            self._mean: torch.Tensor | None = None
            self._elites: torch.Tensor | None = None
            self._has_elites: torch.Tensor | None = None
            self._batch_shape: torch.Size | None = None
            return
        mask = mask.reshape(-1).to(self._device, torch.bool)
        self._mean = torch.where(mask[:, None, None], self._initial_mean(1), self._mean)
        self._has_elites = self._has_elites & ~mask

    def set_seed(self, seed: int) -> None:
        """Re-seed the generators (env ``i`` of a batch uses ``seed + i``)."""
        self._seed = int(seed)
        self._generators = []

    def _generator(self, index: int) -> torch.Generator:
        if self._generators and self._generators[0].device != self._device:
            self._generators = []  # moved to another device: restart the streams
        while len(self._generators) <= index:
            gen = torch.Generator(device=self._device)
            gen.manual_seed(self._seed + len(self._generators))
            self._generators.append(gen)
        return self._generators[index]

    def planning_state(self) -> dict[str, Any]:
        """Everything an exact resume needs: generator states and the warm start.

        Only tensors, numbers and ``None``, so ``torch.load(weights_only=True)`` reads it.
        """
        return {
            "seed": self._seed,
            "generators": [g.get_state() for g in self._generators],
            "mean": self._mean,
            "elites": self._elites,
            "has_elites": self._has_elites,
            "batch_shape": None if self._batch_shape is None else list(self._batch_shape),
        }

    def load_planning_state(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`planning_state` returned."""
        self.set_seed(state["seed"])
        for index, gen_state in enumerate(state["generators"]):
            self._generator(index).set_state(gen_state)
        # Saved tensors come back on the CPU (map_location): plan on the planner's device.
        self._mean, self._elites, self._has_elites = (
            None if state[key] is None else state[key].to(self._device)
            for key in ("mean", "elites", "has_elites")
        )
        shape = state["batch_shape"]
        self._batch_shape = None if shape is None else torch.Size(shape)

    def _initial_mean(self, batch: int) -> torch.Tensor:
        return self._mid.expand(batch, self._cfg.planning_horizon, self._action_numel).clone()

    def _prepare_state(self, tensordict: TensorDictBase, batch: int) -> None:
        """Start fresh on a new batch shape; else reset the envs whose episode just began."""
        if (
            self._mean is None
            or self._batch_shape != tensordict.batch_size
            or self._mean.device != self._device  # the planner was moved
        ):
            cfg = self._cfg
            self._mean = self._initial_mean(batch)
            self._elites = torch.zeros(
                batch, cfg.num_reused, cfg.planning_horizon, self._action_numel,
                device=self._device, dtype=self._dtype,
            )
            self._has_elites = torch.zeros(batch, dtype=torch.bool, device=self._device)
            self._batch_shape = tensordict.batch_size
            return
        flags = [
            flag.reshape(batch, -1).any(-1)
            for flag in (tensordict.get(key, None) for key in _RESET_KEYS)
            if flag is not None
        ]
        if flags:
            self.reset_plan(torch.stack(flags, 0).any(0))

    # ------------------------------------------------------------- evaluation
    def _reduce(self, rewards: torch.Tensor) -> torch.Tensor:
        """Per-step rewards ``[Bf, n, H]`` or per member ``[Bf, n, H, E]`` -> costs ``[Bf, n]``."""
        per_member = rewards if rewards.dim() == 4 else rewards.unsqueeze(-1)
        if self._cfg.cost_along_trajectory == "sum":
            trajectory = per_member.sum(2)
        else:
            start = 1 if self._cfg.best_skip_first else 0
            trajectory = per_member[:, :, start:].amax(2)
        return -trajectory.mean(-1)

    def _evaluator(
        self, tensordict: TensorDictBase, batch: int
    ) -> Callable[[torch.Tensor], torch.Tensor]:
        if self.fast_path:
            state = self.env.expand_state(tensordict)

            def imagined(actions: torch.Tensor) -> torch.Tensor:
                num = actions.shape[1]
                start = {
                    key: value.unsqueeze(1).expand(batch, num, *value.shape[1:])
                    for key, value in state.items()
                }
                return self._reduce(self.env.imagine(start, actions, step=self._step))

            return imagined

        base = tensordict.exclude("next", self.action_key)
        done_keys = [
            ("next", *((k,) if isinstance(k, str) else k))
            for k in self.env.done_keys
            if (k if isinstance(k, str) else k[-1]) == "done"
        ]

        def rolled_out(actions: torch.Tensor) -> torch.Tensor:
            num, horizon = actions.shape[1], actions.shape[2]
            start = base.unsqueeze(1).expand(batch, num).to_tensordict()
            rollout = self.env.rollout(
                max_steps=horizon,
                policy=_ActionSequence(
                    actions.reshape(batch, num, horizon, *self._action_shape), self.action_key
                ),
                auto_reset=False,
                tensordict=start,
                break_when_any_done=False,
            )
            if rollout.batch_size[2] != horizon:
                raise ValueError("ICEMPlanner: env.rollout stopped before the planning horizon")
            key = ("next", REWARD_PER_MEMBER)
            reward = rollout.get(key) if key in rollout.keys(True) else rollout.get(self.reward_key)
            reward = reward.reshape(batch, num, horizon, -1)
            if done_keys:  # rewards after the first done do not count
                done = torch.stack([rollout.get(k).reshape(batch, num, horizon, -1).any(-1)
                                    for k in done_keys], 0).any(0).long()
                reward = reward.masked_fill((done.cumsum(2) > done).unsqueeze(-1), 0.0)
            if key not in rollout.keys(True):
                reward = reward.sum(-1)
            return self._reduce(reward)

        return rolled_out

    def _noise_sampler(self, batch: int) -> Callable[[int], torch.Tensor]:
        cfg = self._cfg

        def sample(rows: int) -> torch.Tensor:
            return torch.stack(
                [
                    colored_noise_actions(
                        cfg.noise_beta, rows, cfg.planning_horizon, self._action_numel,
                        generator=self._generator(b), device=self._device, dtype=self._dtype,
                        normalization=cfg.noise_normalization,
                    )
                    for b in range(batch)
                ],
                0,
            )

        return sample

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
        self._prepare_state(tensordict, batch)
        result = icem_optimize(
            self._cfg,
            self._evaluator(flat, batch),
            self._noise_sampler(batch),
            mean=self._mean,
            elites=self._elites,
            has_elites=self._has_elites,
            low=self._low,
            high=self._high,
            half_range=self._half,
            ensemble_copies=self.ensemble_size,
        )
        if self._cfg.num_reused > 0:
            self._elites = result.elites.clone()
            self._has_elites = torch.ones_like(self._has_elites)
        self._mean = result.mean.clone()
        self.last_plan = {
            "actions": result.pool,
            "costs": result.pool_costs,
            "elite_mean": result.elite_mean,
            "best_costs": result.best_costs,
        }
        self._record_nans(int(result.nan_count))
        return result.action.reshape(*batch_shape, *self._action_shape)

    def _record_nans(self, count: int) -> None:
        self.last_nan_cost_count = count
        if count == 0:
            return
        self.nan_cost_count += count
        msg = (
            f"ICEMPlanner: {count} candidate cost(s) were NaN in this call and were "
            f"excluded from the elites ({self.nan_cost_count} so far)"
        )
        logger.warning(msg)
        if not self._warned_nan:
            warnings.warn(msg, RuntimeWarning, stacklevel=3)
            self._warned_nan = True

    def extra_repr(self) -> str:
        return f"{self.config}, fast_path={self.fast_path}, compiled={self.compiled}"
