"""The improved cross-entropy method (iCEM) as a TorchRL MPC planner.

:class:`ICEMPlanner` implements Algorithm S1 of the CEE-US supplementary
(Pinneri et al. 2020's iCEM, as CEE-US uses it) as a
:class:`torchrl.modules.planners.MPCPlannerBase`: colored-noise sampling,
momentum, clipping to the action spec, shifted and kept elites, the mean sample
at the last iteration, ``sum`` / ``best`` trajectory costs and execution of the
elite mean or of the best sequence. Defaults are the paper's general settings
(Table S3); :func:`icem_settings` returns the per-phase settings of Tables
S3/S4. Where the original code differs from the paper (``method.md`` §14), the
difference is a named option, and ``profile="original"`` selects the code's
behaviour for all of them at once.

Two evaluation paths exist:

* **fast path**, taken automatically when the env has ``expand_state`` and
  ``imagine`` (:class:`~ceeus_torchrl.envs.ObjectCentricModelEnv`): the real
  state is expanded once per call and the model is rolled out on plain
  tensors, with static shapes (the rollout always sees exactly ``P`` rows), so
  it can be ``torch.compile``'d;
* **generic path** for any env that ``MPCPlannerBase`` accepts: candidates are
  rolled out with ``env.rollout`` exactly as TorchRL's ``CEMPlanner`` does
  (rewards after the first ``done`` are ignored).
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Callable, Mapping
from typing import Any, Literal

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Bounded
from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase
from torchrl.modules.planners.common import _mask_post_done_reward, _planning_done_keys

from ceeus_torchrl.keys import ACTION
from ceeus_torchrl.planners.colored_noise import colored_noise_actions

logger = logging.getLogger(__name__)

Profile = Literal["paper", "original"]
_PROFILES = ("paper", "original")
_COSTS = ("sum", "best")
_EXECUTE = ("mean", "best")
_SHIFT_MODES = ("overwrite", "append")
_RESET_KEYS: tuple[NestedKey, ...] = ("is_init", "_reset", "reset", "done")
_REWARD_PER_MEMBER = (
    "reward_per_member"  # ObjectCentricModelEnv's per-member reward key
)


# Per-phase controller settings, paper Tables S3/S4 (``method.md`` §7.4). Only
# the entries that differ from the constructor defaults are listed.
_TASK_SETTINGS: dict[str, dict[str, Any]] = {
    "playground_free_play": {
        "init_std": 0.8,
        "keep_elites": False,
        "shift_elites": False,
    },
    "construction_free_play": {},
    "push": {"planning_horizon": 40, "init_std": 0.8},
    "stack": {"use_mean_actions": False, "cost_along_trajectory": "best"},
    "multitower": {"use_mean_actions": False, "cost_along_trajectory": "best"},
    "pick_and_place": {"cost_along_trajectory": "best"},
    "throw": {"planning_horizon": 35, "noise_beta": 2.0},
    "flip": {"use_mean_actions": False},
}
# Where the original configs differ from the paper (D4, D5, D23).
_TASK_SETTINGS_ORIGINAL: dict[str, dict[str, Any]] = {
    "playground_free_play": {"fraction_elites_reused": 0.1},
    "construction_free_play": {"init_std": 0.8},
    "pick_and_place": {"shift_elites": False},
}


class _CompiledOrEager:
    """``torch.compile(fn)``, falling back to ``fn`` for good if compiling fails.

    Compilation happens at the first call. An exception there (for example no
    working C++ compiler for inductor on CPU) is reported once as a
    ``RuntimeWarning`` and the call is run eagerly, which re-raises errors that
    come from the inputs rather than from the compiler. After a successful
    compiled call, exceptions propagate.
    """

    def __init__(self, fn: Callable[..., Any], kwargs: Mapping[str, Any]) -> None:
        self._eager = fn
        self._compiled = torch.compile(fn, **kwargs)
        self._state: Literal["untried", "compiled", "eager"] = "untried"

    def __call__(self, *args: Any) -> Any:
        if self._state == "eager":
            return self._eager(*args)
        if self._state == "compiled":
            return self._compiled(*args)
        try:
            out = self._compiled(*args)
        except Exception as exc:  # noqa: BLE001 - any compiler failure falls back
            warnings.warn(
                f"ICEMPlanner: torch.compile failed, planning eagerly instead "
                f"({type(exc).__name__}: {str(exc)[:300]})",
                RuntimeWarning,
                stacklevel=3,
            )
            self._state = "eager"
            return self._eager(*args)
        self._state = "compiled"
        return out


_MATMUL_DTYPES = {"float32": None, "bfloat16": torch.bfloat16}


def _matmul_dtype(value: torch.dtype | str | None) -> torch.dtype | None:
    """``None`` for the model's own float32 GEMMs, else the reduced dtype."""
    if value is None:
        return None
    name = str(value).removeprefix("torch.")
    if name not in _MATMUL_DTYPES:
        raise ValueError(
            f"ICEMPlanner: matmul_dtype must be one of {sorted(_MATMUL_DTYPES)}, got {value!r}"
        )
    return _MATMUL_DTYPES[name]


def icem_settings(task: str, profile: Profile = "paper") -> dict[str, Any]:
    """Controller keyword arguments of one CEE-US phase or task.

    Args:
        task: ``"playground_free_play"``, ``"construction_free_play"``,
            ``"push"``, ``"stack"``, ``"multitower"``, ``"pick_and_place"``,
            ``"throw"`` or ``"flip"``.
        profile: ``"paper"`` (Tables S3/S4) or ``"original"`` (the original
            configs: σ_init 0.8 in CONSTRUCTION free play, no shifted elites in
            Pick & Place; ``method.md`` §14 D4/D5), which also sets
            ``profile="original"`` in the returned dict.

    Returns:
        A dict to pass as ``ICEMPlanner(env, **icem_settings(task))``.

    Raises:
        ValueError: on an unknown task or profile.

    Examples:
        >>> icem_settings("throw")["noise_beta"]
        2.0
        >>> icem_settings("construction_free_play", "original")["init_std"]
        0.8
    """
    if task not in _TASK_SETTINGS:
        raise ValueError(
            f"icem_settings: unknown task {task!r}; known: {sorted(_TASK_SETTINGS)}"
        )
    if profile not in _PROFILES:
        raise ValueError(
            f"icem_settings: unknown profile {profile!r}; valid: {_PROFILES}"
        )
    out = dict(_TASK_SETTINGS[task])
    if profile == "original":
        out.update(_TASK_SETTINGS_ORIGINAL.get(task, {}))
    out["profile"] = profile
    return out


class _ActionSequenceSetter:
    """Policy for ``env.rollout`` that writes step ``t`` of precomputed actions."""

    def __init__(self, actions: torch.Tensor, action_key: NestedKey) -> None:
        self.actions = actions  # [Bf, n, H, *action_shape]
        self.action_key = action_key
        self.step = 0

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.step >= self.actions.shape[2]:
            raise ValueError(
                "ICEMPlanner: the precomputed action sequence is too short"
            )
        tensordict.set(self.action_key, self.actions[:, :, self.step])
        self.step += 1
        return tensordict


class ICEMPlanner(MPCPlannerBase):
    """iCEM model-predictive controller (CEE-US Algorithm S1).

    Each call plans from the state in the input tensordict and writes the
    action to execute. The planning state (the warm-started mean and the
    stored elites) persists across calls within an episode, separately for
    every env of a leading batch, and is reset (i) where the input carries
    ``"is_init"`` (TorchRL's ``InitTracker``), ``"_reset"``, ``"reset"`` or a
    root ``"done"`` set to True, (ii) by :meth:`reset`, and (iii) whenever the
    batch shape changes. Without ``InitTracker`` in a collector, call
    :meth:`reset` at episode boundaries yourself.

    One call, per env of the batch (``method.md`` §7.1): σ is reset to
    ``init_std`` × half the action range; for each of ``iterations``
    iterations, ``P`` colored-noise candidates ``clip(μ + σ·ε)`` are drawn;
    at iteration 0 the best ``⌊ξK⌋`` elites of the previous call, shifted by
    one step, overwrite the first rows (``shift_elites``); from iteration 1
    the best ``⌊ξK⌋`` elites of the previous iteration join the pool with
    their costs, without being re-simulated (``keep_elites``); at the last
    iteration the mean replaces row 0 (``add_mean_sample``); the ``K``
    cheapest sequences refit μ, σ with momentum ``α`` (``μ ← (1-α)μ_elite + αμ``).
    Costs are the negative rewards reduced over time (``sum``, or ``best`` =
    the best single step); with an ensemble model env the reward is already
    the member mean (``CONTRACT``), so costs are averaged over members before
    elites are chosen. After the call μ is shifted one step left (last step
    repeated) for the next call.

    Randomness comes from the planner's own generators: env ``i`` of a batch
    draws from a ``torch.Generator`` seeded ``seed + i``, so planning a batch
    gives the same actions as planning each env alone with seed ``seed + i``.
    NaN costs are replaced by ``+inf``, so such a candidate is never an elite
    (unless fewer than K candidates have a finite cost) nor executed; they
    are counted in :attr:`nan_cost_count` and logged (a ``RuntimeWarning``
    the first time).

    ``compile``: the fast-path rollout is wrapped in ``torch.compile``. The
    default (``None``) compiles only on CUDA, where planning is launch-bound.
    On CPU compiling pays off after a few dozen calls: with the CONSTRUCTION
    GNN one planning call went from 1.0 s eager to 0.53-0.56 s compiled (1
    thread, medians on a shared 2-core machine; ``benchmarks/bench_planner.py``),
    and the first call compiles for about 20-30 s (a few seconds once
    inductor's on-disk cache holds it). ``compile_scope="step"`` compiles one
    imagined step (model and reward) and loops over the horizon in Python; it
    calls ``env.transition_model`` / ``env.reward_model`` directly
    (``ObjectCentricModelEnv``) and is the default for such envs.
    ``compile_scope="rollout"`` unrolls the whole H-step loop into one graph
    (any fast-path env): with the per-member GNN kernels it is no faster, and
    its first compile takes minutes. A dict is passed to ``torch.compile`` as
    keyword arguments (e.g. ``{"mode": "reduce-overhead"}`` for CUDA graphs).
    If compiling fails (e.g. no C++ compiler), the planner warns once and
    plans eagerly.

    Args:
        env: a batch-unlocked env (model env); the action spec gives the bounds.
        planning_horizon: horizon H (Table S3: 30).
        num_samples: candidates per iteration P (128).
        num_elites: elite-set size K (10).
        iterations: CEM iterations per call (3).
        noise_beta: colored-noise exponent β (3.5).
        init_std: σ_init, relative to half the action range (0.5).
        momentum: α, the weight of the *old* μ and σ (0.1).
        keep_elites: reuse the best ⌊ξK⌋ elites of the previous iteration (True).
        shift_elites: reuse the best ⌊ξK⌋ elites of the previous call, shifted (True).
        fraction_elites_reused: ξ (0.3).
        use_mean_actions: Table S3's switch (True); what it does depends on
            the profile (D1): paper: execute the first action of the final
            elite mean, and always add μ as a sample at the last iteration;
            original: execute the best sequence and add μ only if set.
        cost_along_trajectory: ``"sum"`` or ``"best"`` (best reward at any step).
        profile: ``"paper"`` or ``"original"``; sets the defaults of
            ``execute``, ``add_mean_sample``, ``best_skip_first`` and
            ``elite_std_over_ensemble_copies``.
        execute: ``"mean"`` or ``"best"``; ``None`` follows profile / use_mean_actions (D1).
        add_mean_sample: put μ into the last iteration's pool; ``None``
            follows the profile (D1).
        best_skip_first: for ``best``, ignore the first predicted step (D3;
            original True, paper False).
        shift_mean: shift μ by one step after each call (D6; default True,
            as the original). ``False`` carries μ over unshifted.
        shift_mode: ``"overwrite"`` the first rows with the shifted elites
            (original CEE-US; static shapes) or ``"append"`` them (official iCEM) (D7).
        elite_std_over_ensemble_copies: compute σ over K×E duplicated elites
            as the original does (×√(45/49) at K=10, E=5) (D8); ``None``
            follows the profile.
        std_ddof: degrees of freedom of the elite std (1; official iCEM 0).
        population_decay: γ; iteration ``i`` uses ``max(2K, ⌊P_{i-1}/γ⌋)``
            samples (D22; 1 = none, as CEE-US).
        noise_normalization: ``"original"`` (per-step std ≈ 1.2 at β = 3.5) or
            ``"unit"`` (see :func:`~ceeus_torchrl.planners.colored_noise`).
        ensemble_size: E for ``elite_std_over_ensemble_copies``; ``None``
            reads ``env.ensemble_size`` (else the fast-path state), else 1.
        reward_key: reward key of the generic ``env.rollout`` path.
        action_key: where the action is written.
        seed: base seed of the planner's generators; ``None`` draws one from
            torch's global generator (so ``torch.manual_seed`` makes it reproducible).
        compile: see above; ``None`` = compile on CUDA only.
        compile_scope: ``"step"`` (one imagined step; the default with an
            ``ObjectCentricModelEnv``) or ``"rollout"`` (the whole H-step
            loop; the default otherwise).
        ensemble_reduction: how member costs are combined. ``"step"``
            (default, CONTRACT): the reward module's member-mean reward per
            step, reduced over time. ``"trajectory"`` (paper §B and the
            original): each member's cost is reduced over time first, then the
            members are averaged; it needs reward modules that write
            per-member rewards ``[*B, E, 1]`` (e.g. ``task_reward(...,
            member_mean=False)``; with member-mean rewards nothing changes)
            and ``env.transition_model`` / ``env.reward_model``. The two agree
            for ``cost_along_trajectory="sum"`` and differ for ``"best"``.
        use_fast_path: ``None`` = use ``imagine`` when the env has it; ``False``
            forces ``env.rollout``; ``True`` requires ``imagine``.
        matmul_dtype: ``"float32"`` (default, the paper's precision; ``None`` too) or
            ``"bfloat16"``: the world model's hidden-to-hidden GEMMs run in
            bfloat16 during planning (``env.prepared(matmul_dtype=...)``,
            :meth:`GNNEnsembleNet.prepared`). A deviation from the paper and
            the original; worth it with ``compile`` on hardware with fast
            bfloat16 GEMMs (AMX, tensor cores). ``benchmarks/bench_planner.py``
            times it and compares its plans with float32 ones.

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
        >>> planner = ICEMPlanner(env, planning_horizon=10, num_samples=32, seed=0)
        >>> td = planner(TensorDict(pos=torch.zeros(2)))
        >>> td["action"].shape
        torch.Size([2])
    """

    def __init__(
        self,
        env: EnvBase,
        planning_horizon: int = 30,
        num_samples: int = 128,
        num_elites: int = 10,
        iterations: int = 3,
        *,
        noise_beta: float = 3.5,
        init_std: float = 0.5,
        momentum: float = 0.1,
        keep_elites: bool = True,
        shift_elites: bool = True,
        fraction_elites_reused: float = 0.3,
        use_mean_actions: bool = True,
        cost_along_trajectory: Literal["sum", "best"] = "sum",
        profile: Profile = "paper",
        execute: Literal["mean", "best"] | None = None,
        add_mean_sample: bool | None = None,
        best_skip_first: bool | None = None,
        shift_mean: bool = True,
        shift_mode: Literal["overwrite", "append"] = "overwrite",
        elite_std_over_ensemble_copies: bool | None = None,
        std_ddof: int = 1,
        population_decay: float = 1.0,
        noise_normalization: Literal["original", "unit"] = "original",
        ensemble_size: int | None = None,
        reward_key: NestedKey = ("next", "reward"),
        action_key: NestedKey = "action",
        seed: int | None = None,
        compile: bool | Mapping[str, Any] | None = None,
        compile_scope: Literal["rollout", "step"] | None = None,
        ensemble_reduction: Literal["step", "trajectory"] = "step",
        use_fast_path: bool | None = None,
        matmul_dtype: torch.dtype | str | None = "float32",
    ) -> None:
        super().__init__(env=env, action_key=action_key)
        if profile not in _PROFILES:
            raise ValueError(
                f"ICEMPlanner: unknown profile {profile!r}; valid: {_PROFILES}"
            )
        if cost_along_trajectory not in _COSTS:
            raise ValueError(
                f"ICEMPlanner: cost_along_trajectory must be one of {_COSTS}, "
                f"got {cost_along_trajectory!r}"
            )
        if execute is not None and execute not in _EXECUTE:
            raise ValueError(
                f"ICEMPlanner: execute must be one of {_EXECUTE}, got {execute!r}"
            )
        if shift_mode not in _SHIFT_MODES:
            raise ValueError(
                f"ICEMPlanner: shift_mode must be one of {_SHIFT_MODES}, got {shift_mode!r}"
            )
        for name, value in (
            ("planning_horizon", planning_horizon),
            ("num_samples", num_samples),
            ("num_elites", num_elites),
            ("iterations", iterations),
        ):
            if int(value) < 1:
                raise ValueError(f"ICEMPlanner: {name} must be >= 1, got {value}")
        if num_elites > num_samples:
            raise ValueError(
                f"ICEMPlanner: num_elites ({num_elites}) must not exceed num_samples ({num_samples})"
            )
        if not 0.0 <= fraction_elites_reused <= 1.0:
            raise ValueError(
                f"ICEMPlanner: fraction_elites_reused must lie in [0, 1], got {fraction_elites_reused}"
            )
        if not 0.0 <= momentum < 1.0:
            raise ValueError(
                f"ICEMPlanner: momentum must lie in [0, 1), got {momentum}"
            )
        if init_std < 0:
            raise ValueError(f"ICEMPlanner: init_std must be >= 0, got {init_std}")
        if noise_beta < 0:
            raise ValueError(f"ICEMPlanner: noise_beta must be >= 0, got {noise_beta}")
        if population_decay < 1.0:
            raise ValueError(
                f"ICEMPlanner: population_decay must be >= 1, got {population_decay}"
            )
        if std_ddof not in (0, 1):
            raise ValueError(f"ICEMPlanner: std_ddof must be 0 or 1, got {std_ddof}")
        if num_elites - std_ddof < 1:
            raise ValueError("ICEMPlanner: num_elites must exceed std_ddof")
        if noise_normalization not in ("original", "unit"):
            raise ValueError(
                f"ICEMPlanner: noise_normalization must be 'original' or 'unit', got {noise_normalization!r}"
            )
        original = profile == "original"
        self.profile = profile
        self.planning_horizon = int(planning_horizon)
        self.num_samples = int(num_samples)
        self.num_elites = int(num_elites)
        self.iterations = int(iterations)
        self.noise_beta = float(noise_beta)
        self.init_std = float(init_std)
        self.momentum = float(momentum)
        self.keep_elites = bool(keep_elites)
        self.shift_elites = bool(shift_elites)
        self.fraction_elites_reused = float(fraction_elites_reused)
        self.num_reused = int(
            math.floor(self.fraction_elites_reused * self.num_elites + 1e-9)
        )
        self.use_mean_actions = bool(use_mean_actions)
        self.cost_along_trajectory = cost_along_trajectory
        if execute is None:
            execute = "best" if (original or not use_mean_actions) else "mean"
        self.execute = execute
        if add_mean_sample is None:
            add_mean_sample = bool(use_mean_actions) if original else True
        self.add_mean_sample = bool(add_mean_sample)
        self.best_skip_first = (
            original if best_skip_first is None else bool(best_skip_first)
        )
        if (
            self.best_skip_first
            and cost_along_trajectory == "best"
            and self.planning_horizon < 2
        ):
            raise ValueError("ICEMPlanner: best_skip_first needs planning_horizon >= 2")
        self.shift_mean = bool(shift_mean)
        self.shift_mode = shift_mode
        if elite_std_over_ensemble_copies is None:
            elite_std_over_ensemble_copies = original
        self.elite_std_over_ensemble_copies = bool(elite_std_over_ensemble_copies)
        self.std_ddof = int(std_ddof)
        self.population_decay = float(population_decay)
        self.noise_normalization = noise_normalization
        self.ensemble_size = ensemble_size
        self.reward_key = reward_key

        spec = self.action_spec
        self._action_shape = tuple(spec.shape)
        self._action_numel = (
            int(math.prod(self._action_shape)) if self._action_shape else 1
        )
        device = spec.device if spec.device is not None else torch.device("cpu")
        dtype = (
            spec.dtype if spec.dtype.is_floating_point else torch.get_default_dtype()
        )
        self._dtype = dtype
        self._bounded = isinstance(spec, Bounded)
        if self._bounded:
            low = spec.space.low.to(device, dtype).reshape(-1)
            high = spec.space.high.to(device, dtype).reshape(-1)
        else:
            low = torch.full(
                (self._action_numel,), -math.inf, device=device, dtype=dtype
            )
            high = torch.full(
                (self._action_numel,), math.inf, device=device, dtype=dtype
            )
        mid = (low + high) / 2 if self._bounded else torch.zeros_like(low)
        half = (high - low) / 2 if self._bounded else torch.ones_like(low)
        # Buffers, so that ``planner.to(device)`` moves them.
        self.register_buffer("_low", low, persistent=False)
        self.register_buffer("_high", high, persistent=False)
        self.register_buffer("_mid", mid, persistent=False)
        self.register_buffer("_half", half, persistent=False)

        has_fast = callable(getattr(env, "imagine", None)) and callable(
            getattr(env, "expand_state", None)
        )
        if use_fast_path and not has_fast:
            raise ValueError(
                "ICEMPlanner: use_fast_path=True needs an env with expand_state() and imagine()"
            )
        self.use_fast_path = has_fast if use_fast_path is None else bool(use_fast_path)
        if compile is None:
            compile = self._device.type == "cuda" and self.use_fast_path
        self._compile_kwargs: dict[str, Any] | None = None
        if compile:
            self._compile_kwargs = dict(compile) if isinstance(compile, Mapping) else {}
        self._compiled_rollout: _CompiledOrEager | None = None
        self._compiled_step: _CompiledOrEager | None = None
        if compile_scope is None:
            models = all(hasattr(env, a) for a in ("transition_model", "reward_model"))
            compile_scope = "step" if models else "rollout"
        if compile_scope not in ("rollout", "step"):
            raise ValueError(
                f"ICEMPlanner: compile_scope must be 'rollout' or 'step', got {compile_scope!r}"
            )
        if ensemble_reduction not in ("step", "trajectory"):
            raise ValueError(
                "ICEMPlanner: ensemble_reduction must be 'step' or 'trajectory', "
                f"got {ensemble_reduction!r}"
            )
        self.compile_scope = compile_scope
        self.ensemble_reduction = ensemble_reduction
        # The planner's own tensor loop (instead of env.imagine) keeps per-member
        # rewards and allows compiling a single step.
        self._own_loop = self.use_fast_path and (
            ensemble_reduction == "trajectory"
            or (compile_scope == "step" and self._compile_kwargs is not None)
        )
        if self._own_loop:
            for attr in ("transition_model", "reward_model"):
                if not hasattr(env, attr):
                    raise ValueError(
                        f"ICEMPlanner: compile_scope='step' and ensemble_reduction='trajectory' "
                        f"need env.{attr} (ObjectCentricModelEnv)"
                    )

        self.matmul_dtype = _matmul_dtype(matmul_dtype)
        if self.matmul_dtype is not None:
            prepared = getattr(env, "prepared", None)
            if not callable(prepared):
                raise ValueError(
                    f"ICEMPlanner: matmul_dtype={matmul_dtype!r} needs an env with "
                    "prepared(matmul_dtype=...) (ObjectCentricModelEnv)"
                )
            with prepared(matmul_dtype=self.matmul_dtype):  # fails early if unsupported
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
        pool, ``"elite_mean"`` ``[Bf, H, A]`` of its elites, and
        ``"best_costs"`` ``[iterations, Bf]``, the lowest cost per iteration."""
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Forget the planning state (warm-started mean, stored elites).

        Args:
            mask: optional bool tensor over the (flattened) env batch; only the
                envs where it is True are reset. ``None`` resets all.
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
        """Re-seed the planner's generators (env ``i`` of a batch uses ``seed + i``)."""
        self._seed = int(seed)
        self._generators = []

    @property
    def _device(self) -> torch.device:
        return self._mid.device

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

        The result holds only tensors, numbers and ``None``, so it can be saved
        with ``torch.save`` and loaded with ``weights_only=True``.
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
        self._mean, self._elites = state["mean"], state["elites"]
        self._has_elites = state["has_elites"]
        shape = state["batch_shape"]
        self._batch_shape = None if shape is None else torch.Size(shape)

    def _initial_mean(self, batch: int) -> torch.Tensor:
        return self._mid.expand(
            batch, self.planning_horizon, self._action_numel
        ).clone()

    def _prepare_state(self, tensordict: TensorDictBase, batch: int) -> None:
        shape = tensordict.batch_size
        if (
            self._mean is None
            or self._batch_shape != shape
            or self._mean.device != self._device
        ):
            self._mean = self._initial_mean(batch)
            self._elites = torch.zeros(
                batch,
                self.num_reused,
                self.planning_horizon,
                self._action_numel,
                device=self._device,
                dtype=self._dtype,
            )
            self._has_elites = torch.zeros(batch, dtype=torch.bool, device=self._device)
            self._batch_shape = shape
            return
        reset = None
        for key in _RESET_KEYS:
            flag = tensordict.get(key, None)
            if flag is None:
                continue
            flag = flag.reshape(batch, -1).any(-1).to(self._device)
            reset = flag if reset is None else reset | flag
        if reset is not None:
            self.reset(reset)

    # --------------------------------------------------------------- sampling
    def _noise(self, batch: int, num: int) -> torch.Tensor:
        draws = [
            colored_noise_actions(
                self.noise_beta,
                num,
                self.planning_horizon,
                self._action_numel,
                generator=self._generator(b),
                device=self._device,
                dtype=self._dtype,
                normalization=self.noise_normalization,
            )
            for b in range(batch)
        ]
        return torch.stack(draws, 0)

    def _clip(self, actions: torch.Tensor) -> torch.Tensor:
        if not self._bounded:
            return actions
        return torch.maximum(torch.minimum(actions, self._high), self._low)

    # ------------------------------------------------------------- evaluation
    def _reduce_rewards(self, rewards: torch.Tensor) -> torch.Tensor:
        """Per-step rewards ``[Bf, n, H]`` (or ``[Bf, n, H, E]``) -> costs ``[Bf, n]``."""
        if rewards.dim() == 4:
            per_member = rewards
        else:
            per_member = rewards.unsqueeze(-1)
        if self.cost_along_trajectory == "sum":
            traj = per_member.sum(2)
        else:
            start = 1 if self.best_skip_first else 0
            traj = per_member[:, :, start:].amax(2)
        return -traj.mean(-1)

    def _fast_rollout(
        self, state: dict[NestedKey, torch.Tensor], actions: torch.Tensor
    ) -> torch.Tensor:
        batch, num = actions.shape[:2]
        expanded = {
            key: value.unsqueeze(1).expand(batch, num, *value.shape[1:])
            for key, value in state.items()
        }
        rewards = self.env.imagine(expanded, actions)
        if rewards.shape[:3] != actions.shape[:3]:
            raise ValueError(
                "ICEMPlanner: env.imagine must return rewards [*B, H] (or [*B, H, E]); "
                f"got {tuple(rewards.shape)} for actions {tuple(actions.shape)}"
            )
        if rewards.dim() == 4 and rewards.shape[-1] == 1:
            rewards = rewards.squeeze(-1)
        return self._reduce_rewards(rewards)

    def _model_step(
        self, tensors: dict[NestedKey, torch.Tensor], action: torch.Tensor
    ) -> tuple[dict[NestedKey, torch.Tensor], torch.Tensor]:
        """One imagined step on tensors (CONTRACT): next state and reward ``[*B]``."""
        transition, reward = self.env.transition_model, self.env.reward_model
        inputs = dict(tensors)
        inputs[ACTION] = action
        outs = transition.module(*[inputs[k] for k in transition.in_keys])
        if not isinstance(outs, (tuple, list)):
            outs = (outs,)
        nxt = dict(tensors)
        for key, value in zip(transition.out_keys, outs, strict=True):
            nxt[key] = value
        r = reward.module(*[nxt[k] for k in reward.in_keys])
        if isinstance(r, (tuple, list)):
            r = r[0]
        if r.dim() == action.dim() + 1:  # per member [*B, E, 1]
            if self.ensemble_reduction == "trajectory":
                return nxt, r.squeeze(-1)  # [*B, E]
            r = r.mean(-2)
        return nxt, r.squeeze(-1)

    def _own_rollout(
        self, state: dict[NestedKey, torch.Tensor], actions: torch.Tensor
    ) -> torch.Tensor:
        """The planner's own tensor loop over :meth:`_model_step` (or its compiled form)."""
        step = self._compiled_step or self._model_step
        batch, num = actions.shape[:2]
        # Contiguous copies: the first step then has the same strides as the
        # later ones, so the step compiles once.
        tensors = {
            key: value.unsqueeze(1).expand(batch, num, *value.shape[1:]).contiguous()
            for key, value in state.items()
        }
        reset_context = getattr(self.env.reward_model, "reset_context", None)
        if callable(reset_context):
            reset_context(dict(tensors))
        rewards = []
        for t in range(actions.shape[2]):
            tensors, r = step(tensors, actions[:, :, t])
            rewards.append(r)
        # [Bf, n, H] or, with per-member rewards, [Bf, n, H, E].
        return self._reduce_rewards(torch.stack(rewards, 2))

    def _make_evaluator(
        self, tensordict: TensorDictBase, batch: int
    ) -> Callable[[torch.Tensor], torch.Tensor]:
        if self.use_fast_path:
            state = dict(self.env.expand_state(tensordict))
            if self.ensemble_size is None and not hasattr(self.env, "ensemble_size"):
                # E sits right after the (flattened) batch dim of every state leaf.
                first = next(iter(state.values()), None)
                if first is not None and first.dim() >= 2:
                    self._inferred_ensemble = int(first.shape[1])
            base_rollout = self._own_rollout if self._own_loop else self._fast_rollout
            if self._compile_kwargs is None:
                rollout = base_rollout
            elif self.compile_scope == "rollout":
                if self._compiled_rollout is None:
                    self._compiled_rollout = _CompiledOrEager(
                        base_rollout, self._compile_kwargs
                    )
                rollout = self._compiled_rollout
            else:
                if self._compiled_step is None:
                    self._compiled_step = _CompiledOrEager(
                        self._model_step, self._compile_kwargs
                    )
                rollout = self._own_rollout

            def evaluate(actions: torch.Tensor) -> torch.Tensor:
                return rollout(state, actions)

            return evaluate

        base = (
            tensordict.exclude("next", self.action_key)
            if "next" in tensordict.keys()
            else (tensordict.exclude(self.action_key))
        )
        done_keys = _planning_done_keys(self.env)

        def evaluate_rollout(actions: torch.Tensor) -> torch.Tensor:
            num = actions.shape[1]
            start = base.unsqueeze(1).expand(batch, num).to_tensordict()
            if callable(getattr(self.env, "expand_state", None)):
                # A CONTRACT model env: its reset expands the real state and
                # gives the reward modules their per-rollout context.
                start = self.env.reset(start)
            shaped = actions.reshape(
                batch, num, self.planning_horizon, *self._action_shape
            )
            rollout = self.env.rollout(
                max_steps=self.planning_horizon,
                policy=_ActionSequenceSetter(shaped, self.action_key),
                auto_reset=False,
                tensordict=start,
                break_when_any_done=False,
            )
            if rollout.batch_size[2] != self.planning_horizon:
                raise ValueError(
                    "ICEMPlanner: env.rollout stopped before the planning horizon"
                )
            horizon = self.planning_horizon
            per_member = self.ensemble_reduction == "trajectory" and (
                ("next", _REWARD_PER_MEMBER) in rollout.keys(True)
            )
            if not per_member:
                reward = _mask_post_done_reward(
                    rollout, reward_key=self.reward_key, done_key=done_keys, time_dim=2
                )
                reward = reward.reshape(batch, num, horizon, -1).sum(-1)
            else:
                # [Bf, n, H, E, 1] -> [Bf, n, H, E], zero after the first done.
                reward = rollout.get(("next", _REWARD_PER_MEMBER))
                reward = reward.reshape(batch, num, horizon, -1)
                done = rollout.get(("next", "done"), None)
                if done is not None:
                    flag = done.reshape(batch, num, horizon, -1).any(-1).long()
                    after = (flag.cumsum(2) > flag).unsqueeze(-1)
                    reward = reward.masked_fill(after, 0.0)
            return self._reduce_rewards(reward)

        return evaluate_rollout

    def _num_ensemble_copies(self) -> int:
        if self.ensemble_size is not None:
            return int(self.ensemble_size)
        env_e = getattr(self.env, "ensemble_size", None)
        if isinstance(env_e, int):
            return env_e
        return getattr(self, "_inferred_ensemble", 1)

    def _fit(self, elites: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std ``[Bf, H, A]`` of elite sequences ``[Bf, K, H, A]``.

        With ``elite_std_over_ensemble_copies`` the std is the one of the K×E
        duplicated sequences (the original), i.e. the ``ddof`` correction uses
        ``K·E`` instead of ``K``.
        """
        k = elites.shape[1]
        elite_mean = elites.mean(1)
        dev2 = (elites - elite_mean.unsqueeze(1)).square().sum(1)
        if self.elite_std_over_ensemble_copies:
            copies = self._num_ensemble_copies()
            var = dev2 * copies / (k * copies - self.std_ddof)
        else:
            var = dev2 / max(k - self.std_ddof, 1)
        return elite_mean, var.sqrt()

    # --------------------------------------------------------------- planning
    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Plan from every state of ``tensordict`` and return the actions ``[*B, *action_shape]``."""
        prepared = getattr(self.env, "prepared", None)
        if not callable(prepared):
            return self._planning(tensordict)
        # The models' inference weights (e.g. the GNN's folded layers) are
        # computed once for the whole call instead of at every model step.
        kwargs = {} if self.matmul_dtype is None else {"matmul_dtype": self.matmul_dtype}
        with prepared(**kwargs):
            return self._planning(tensordict)

    def _planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        batch_shape = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch_shape) != 1 else tensordict
        batch = flat.batch_size[0]
        self._prepare_state(tensordict, batch)
        assert self._mean is not None and self._elites is not None
        assert self._has_elites is not None
        evaluate = self._make_evaluator(flat, batch)

        horizon, adim = self.planning_horizon, self._action_numel
        mean = self._mean
        std = (self.init_std * self._half).expand(batch, horizon, adim)
        n_reuse = self.num_reused
        has_elites = self._has_elites
        use_shift = self.shift_elites and n_reuse > 0
        kept_actions: torch.Tensor | None = None
        kept_costs: torch.Tensor | None = None
        nan_total = torch.zeros((), dtype=torch.int64, device=self._device)
        num = self.num_samples
        pool = pool_costs = elite_mean = elites = elite_costs = None
        best_costs: list[torch.Tensor] = []
        last = self.iterations - 1
        for it in range(self.iterations):
            if it > 0 and self.population_decay != 1.0:
                num = max(2 * self.num_elites, int(num / self.population_decay))
            append = use_shift and it == 0 and self.shift_mode == "append"
            rows = num + n_reuse if append else num
            samples = self._clip(
                mean.unsqueeze(1) + std.unsqueeze(1) * self._noise(batch, rows)
            )
            if use_shift and it == 0:
                # Shifted elites of the previous call: drop the first step and
                # take a fresh last step from the rows they replace.
                shifted = torch.cat(
                    (self._elites[:, :, 1:], samples[:, :n_reuse, -1:]), dim=2
                )
                head = torch.where(
                    has_elites[:, None, None, None], shifted, samples[:, :n_reuse]
                )
                samples = torch.cat((head, samples[:, n_reuse:]), dim=1)
            if it == last and self.add_mean_sample:
                samples = torch.cat((mean.unsqueeze(1), samples[:, 1:]), dim=1)
            costs = evaluate(samples)
            nan = torch.isnan(costs)
            nan_total = nan_total + nan.sum()
            costs = costs.masked_fill(nan, math.inf)
            if self.keep_elites and it > 0 and kept_actions is not None:
                pool = torch.cat((samples, kept_actions), dim=1)
                pool_costs = torch.cat((costs, kept_costs), dim=1)
            else:
                pool, pool_costs = samples, costs
            k = min(self.num_elites, pool.shape[1])
            neg_costs, idx = torch.topk(-pool_costs, k, dim=1)
            elite_costs = -neg_costs
            elites = pool.gather(
                1, idx[:, :, None, None].expand(batch, k, horizon, adim)
            )
            elite_mean, elite_std = self._fit(elites)
            best_costs.append(elite_costs[:, 0])
            mean = (1.0 - self.momentum) * elite_mean + self.momentum * mean
            std = (1.0 - self.momentum) * elite_std + self.momentum * std
            if n_reuse > 0:
                kept_actions = elites[:, :n_reuse]
                kept_costs = elite_costs[:, :n_reuse]
        assert pool is not None and pool_costs is not None and elites is not None
        assert elite_mean is not None
        if self.execute == "best":
            best = pool_costs.argmin(1)
            action = pool[torch.arange(batch, device=pool.device), best, 0]
        else:
            action = elite_mean[:, 0]
        if n_reuse > 0:
            self._elites = elites[:, :n_reuse].clone()
            self._has_elites = torch.ones_like(has_elites)
        if self.shift_mean:
            mean = torch.cat((mean[:, 1:], mean[:, -1:]), dim=1)
        self._mean = mean.clone()
        self.last_plan = {
            "actions": pool,
            "costs": pool_costs,
            "elite_mean": elite_mean,
            "best_costs": torch.stack(best_costs, 0),
        }
        self._record_nans(int(nan_total))
        return action.reshape(*batch_shape, *self._action_shape)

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
        return (
            f"H={self.planning_horizon}, P={self.num_samples}, K={self.num_elites}, "
            f"iterations={self.iterations}, beta={self.noise_beta}, init_std={self.init_std}, "
            f"profile={self.profile!r}, execute={self.execute!r}, "
            f"cost={self.cost_along_trajectory!r}, fast_path={self.use_fast_path}"
        )


__all__ = ["ICEMPlanner", "icem_settings"]
