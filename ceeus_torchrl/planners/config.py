"""The iCEM settings: one frozen dataclass, validated in one place.

:class:`ICEMConfig` holds the controller settings of the paper's Table S3 and
the few switches where the paper's text and the original code differ
(``docs/deviations.md``). Its defaults are Table S3's general settings; a
task's own values (Table S4) come from its file in :mod:`ceeus_torchrl.tasks`
(``get_task(env, name).planner_config()``). The recipes build their
``planner`` section from this class, so Hydra checks names and types and
:meth:`ICEMConfig.__post_init__` checks ranges.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

__all__ = ["ICEMConfig"]

_CHOICES: dict[str, tuple[Any, ...]] = {
    "cost_along_trajectory": ("sum", "best"),
    "profile": ("paper", "original"),
    "execute": (None, "mean", "best"),
    "shift_mode": ("overwrite", "append"),
    "noise_normalization": ("original", "unit"),
    "std_ddof": (0, 1),
}


@dataclass(frozen=True)
class ICEMConfig:
    """Settings of the iCEM planner (CEE-US Algorithm S1).

    Attributes:
        planning_horizon: horizon H (Table S3: 30).
        num_samples: candidates per iteration P (128).
        num_elites: elite-set size K (10).
        iterations: CEM iterations per planning call (3).
        noise_beta: colored-noise exponent β (3.5).
        init_std: σ_init, relative to half the action range (0.5).
        momentum: α, the weight of the *old* mean and std (0.1).
        keep_elites: from iteration 1 on, the best ⌊ξK⌋ elites of the
            previous iteration join the pool with their costs, not re-simulated.
        shift_elites: at iteration 0, the best ⌊ξK⌋ elites of the previous
            call, shifted one step, replace the first rows.
        fraction_elites_reused: ξ (0.3).
        use_mean_actions: Table S3's switch; what it does depends on
            ``profile`` (docs/deviations.md D1): ``"paper"`` executes the first action
            of the final elite mean and always adds μ as a sample at the last
            iteration; ``"original"`` executes the best sequence and adds μ
            only when set.
        cost_along_trajectory: ``"sum"`` of the rewards over the horizon, or
            ``"best"``, the best single step.
        profile: ``"original"`` (the default: the original code, behind the
            published numbers) or ``"paper"`` (the paper's text): the defaults of ``execute``,
            ``add_mean_sample``, ``best_skip_first`` and
            ``elite_std_over_ensemble_copies`` (and, through the task
            registry, the task values of docs/deviations.md D4, D5, D23).
        execute: ``"mean"`` or ``"best"``; ``None`` follows the profile (docs/deviations.md D1).
        add_mean_sample: put μ into the last iteration's pool; ``None``
            follows the profile (docs/deviations.md D1).
        best_skip_first: with ``"best"``, ignore the first predicted step
            (docs/deviations.md D3); ``None`` follows the profile (original: yes).
        shift_mean: shift μ one step left after every call (docs/deviations.md D6).
        shift_mode: shifted elites ``"overwrite"`` the first rows (the
            original CEE-US; static shapes) or are ``"append"``-ed (official
            iCEM) (docs/deviations.md D7).
        elite_std_over_ensemble_copies: σ over K×E duplicated elites as the
            original computes it (docs/deviations.md D8); ``None`` follows the profile.
        std_ddof: degrees of freedom of the elite std (1; official iCEM 0).
        population_decay: γ; iteration ``i`` draws ``max(2K, ⌊P_{i-1}/γ⌋)``
            candidates (docs/deviations.md D22; 1 = none, as CEE-US).
        noise_normalization: ``"original"`` (per-step std ≈ 1.2 at β = 3.5)
            or ``"unit"`` (std 1); see :func:`~ceeus_torchrl.planners.colored_noise`.

    Raises:
        ValueError: naming the field, when a value is out of range.

    Examples:
        >>> cfg = ICEMConfig(planning_horizon=40, init_std=0.8)
        >>> cfg.num_reused, cfg.resolved().execute
        (3, 'best')
        >>> ICEMConfig(profile="paper").resolved().execute
        'mean'
        >>> ICEMConfig(init_std=0)
        Traceback (most recent call last):
        ...
        ValueError: ICEMConfig.init_std must be > 0, got 0
    """

    planning_horizon: int = 30
    num_samples: int = 128
    num_elites: int = 10
    iterations: int = 3
    noise_beta: float = 3.5
    init_std: float = 0.5
    momentum: float = 0.1
    keep_elites: bool = True
    shift_elites: bool = True
    fraction_elites_reused: float = 0.3
    use_mean_actions: bool = True
    cost_along_trajectory: str = "sum"
    profile: str = "original"
    execute: str | None = None
    add_mean_sample: bool | None = None
    best_skip_first: bool | None = None
    shift_mean: bool = True
    shift_mode: str = "overwrite"
    elite_std_over_ensemble_copies: bool | None = None
    std_ddof: int = 1
    population_decay: float = 1.0
    noise_normalization: str = "original"

    def __post_init__(self) -> None:
        for name in ("planning_horizon", "num_samples", "num_elites", "iterations"):
            value = getattr(self, name)
            self._require(
                isinstance(value, int) and not isinstance(value, bool) and value >= 1,
                name,
                "an integer >= 1",
            )
        for name in ("keep_elites", "shift_elites", "use_mean_actions", "shift_mean"):
            self._require(isinstance(getattr(self, name), bool), name, "True or False")
        for name in ("add_mean_sample", "best_skip_first", "elite_std_over_ensemble_copies"):
            value = getattr(self, name)
            self._require(value is None or isinstance(value, bool), name, "True, False or None")
        self._require(not isinstance(self.std_ddof, bool), "std_ddof", "0 or 1")
        for name, choices in _CHOICES.items():
            self._require(
                getattr(self, name) in choices,
                name,
                "one of " + ", ".join(repr(c) for c in choices),
            )
        self._require(
            self.num_elites <= self.num_samples,
            "num_elites",
            f"<= num_samples ({self.num_samples})",
        )
        self._require(
            self.num_elites > self.std_ddof, "num_elites", f"> std_ddof ({self.std_ddof})"
        )
        self._require(_finite(self.init_std) and self.init_std > 0, "init_std", "> 0")
        self._require(_finite(self.noise_beta) and self.noise_beta >= 0, "noise_beta", ">= 0")
        self._require(
            _finite(self.momentum) and 0.0 <= self.momentum < 1.0, "momentum", "in [0, 1)"
        )
        self._require(
            _finite(self.fraction_elites_reused) and 0.0 <= self.fraction_elites_reused <= 1.0,
            "fraction_elites_reused",
            "in [0, 1]",
        )
        self._require(
            _finite(self.population_decay) and self.population_decay >= 1.0,
            "population_decay",
            ">= 1",
        )
        resolved_skip = (
            self.profile == "original" if self.best_skip_first is None else self.best_skip_first
        )
        self._require(
            not (
                resolved_skip
                and self.cost_along_trajectory == "best"
                and self.planning_horizon < 2
            ),
            "planning_horizon",
            ">= 2 when cost_along_trajectory='best' skips the first step",
        )

    def _require(self, ok: bool, name: str, expected: str) -> None:
        if not ok:
            raise ValueError(
                f"ICEMConfig.{name} must be {expected}, got {getattr(self, name)!r}"
            )

    @property
    def num_reused(self) -> int:
        """⌊ξK⌋, the number of elites kept between iterations and shifted between calls."""
        return math.floor(self.fraction_elites_reused * self.num_elites + 1e-9)

    def resolved(self) -> ICEMConfig:
        """A copy in which every ``None`` switch is replaced by its profile's value.

        Returns:
            The config with ``execute``, ``add_mean_sample``,
            ``best_skip_first`` and ``elite_std_over_ensemble_copies`` set.
        """
        original = self.profile == "original"
        execute = self.execute
        if execute is None:
            execute = "best" if (original or not self.use_mean_actions) else "mean"
        add_mean = self.add_mean_sample
        if add_mean is None:
            add_mean = self.use_mean_actions if original else True
        return dataclasses.replace(
            self,
            execute=execute,
            add_mean_sample=add_mean,
            best_skip_first=original if self.best_skip_first is None else self.best_skip_first,
            elite_std_over_ensemble_copies=(
                original
                if self.elite_std_over_ensemble_copies is None
                else self.elite_std_over_ensemble_copies
            ),
        )

    def replace(self, **changes: Any) -> ICEMConfig:
        """A validated copy with ``changes`` applied (``dataclasses.replace``).

        Examples:
            >>> ICEMConfig().replace(noise_beta=2.0).noise_beta
            2.0
        """
        return dataclasses.replace(self, **changes)


def _finite(value: float) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
