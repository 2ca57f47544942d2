"""The iCEM optimisation loop (CEE-US Algorithm S1) on plain tensors.

:func:`icem_optimize` is one planning call for a batch of ``B`` independent
problems: it knows nothing of envs or TensorDicts. It receives the
warm-started mean, the elites kept from the previous call, a sampler of
colored noise and a function that scores candidate action sequences, and
returns the action to execute with the state for the next call.
:class:`~ceeus_torchrl.planners.ICEMPlanner` wraps it as a TorchRL planner.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from ceeus_torchrl.planners.config import ICEMConfig

__all__ = ["ICEMResult", "icem_optimize"]


@dataclass
class ICEMResult:
    """The outcome of one planning call (flattened batch ``B``).

    Attributes:
        action: the first action to execute, ``[B, A]``.
        mean: the warm start of the next call, ``[B, H, A]``.
        elites: the best ``⌊ξK⌋`` final elites, for shifting next call, ``[B, n, H, A]``.
        pool: the last iteration's candidates, ``[B, P', H, A]``.
        pool_costs: their costs, ``[B, P']``.
        elite_mean: the last iteration's elite mean, ``[B, H, A]``.
        best_costs: the lowest cost of every iteration, ``[iterations, B]``.
        nan_count: candidate costs that were NaN (replaced by ``+inf``), a 0-dim tensor.
    """

    action: torch.Tensor
    mean: torch.Tensor
    elites: torch.Tensor
    pool: torch.Tensor
    pool_costs: torch.Tensor
    elite_mean: torch.Tensor
    best_costs: torch.Tensor
    nan_count: torch.Tensor


def icem_optimize(
    config: ICEMConfig,
    evaluate: Callable[[torch.Tensor], torch.Tensor],
    sample_noise: Callable[[int], torch.Tensor],
    *,
    mean: torch.Tensor,
    elites: torch.Tensor,
    has_elites: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    half_range: torch.Tensor,
    ensemble_copies: int = 1,
) -> ICEMResult:
    """One iCEM planning call.

    Args:
        config: the settings; its ``None`` switches must be resolved
            (:meth:`ICEMConfig.resolved`).
        evaluate: candidates ``[B, P, H, A]`` -> costs ``[B, P]`` (lower is better).
        sample_noise: ``rows -> [B, rows, H, A]`` colored noise.
        mean: the warm-started mean ``[B, H, A]``.
        elites: the kept elites of the previous call ``[B, ⌊ξK⌋, H, A]``.
        has_elites: ``[B]`` bool, where ``elites`` hold a previous call's elites.
        low: lower action bounds ``[A]`` (``-inf`` for none).
        high: upper action bounds ``[A]``.
        half_range: half the action range ``[A]``; σ starts at ``init_std`` times it.
        ensemble_copies: E, for ``elite_std_over_ensemble_copies``.

    Returns:
        The :class:`ICEMResult`.

    Examples:
        >>> import torch
        >>> cfg = ICEMConfig(planning_horizon=5, num_samples=16, num_elites=4).resolved()
        >>> target = torch.tensor([0.5])
        >>> def evaluate(a):  # drive the action sequence towards 0.5
        ...     return (a - target).square().sum((-2, -1))
        >>> g = torch.Generator().manual_seed(0)
        >>> out = icem_optimize(
        ...     cfg, evaluate, lambda rows: torch.randn(1, rows, 5, 1, generator=g),
        ...     mean=torch.zeros(1, 5, 1), elites=torch.zeros(1, 1, 5, 1),
        ...     has_elites=torch.zeros(1, dtype=torch.bool),
        ...     low=-torch.ones(1), high=torch.ones(1), half_range=torch.ones(1))
        >>> out.action.shape, bool(out.best_costs[-1] < out.best_costs[0])
        (torch.Size([1, 1]), True)
    """
    batch, horizon, adim = mean.shape
    k, alpha, reuse = config.num_elites, config.momentum, config.num_reused
    shift = config.shift_elites and reuse > 0
    std = (config.init_std * half_range).expand(batch, horizon, adim)
    kept = kept_costs = None
    num = config.num_samples
    best_costs, nan_count = [], torch.zeros((), dtype=torch.int64, device=mean.device)
    for it in range(config.iterations):
        if it > 0 and config.population_decay != 1.0:
            num = max(2 * k, int(num / config.population_decay))
        # 1. Sample clip(μ + σ·ε) around the current distribution.
        rows = num + reuse if (shift and it == 0 and config.shift_mode == "append") else num
        samples = torch.clamp(mean.unsqueeze(1) + std.unsqueeze(1) * sample_noise(rows), low, high)
        # 2. Iteration 0: the previous call's elites, one step on, take the first rows.
        if shift and it == 0:
            samples = _with_shifted_elites(samples, elites, has_elites)
        # 3. Last iteration: the mean itself is a candidate.
        if it == config.iterations - 1 and config.add_mean_sample:
            samples = torch.cat((mean.unsqueeze(1), samples[:, 1:]), dim=1)
        costs = evaluate(samples)
        nan = torch.isnan(costs)
        nan_count = nan_count + nan.sum()
        costs = costs.masked_fill(nan, math.inf)
        # 4. From iteration 1: the previous iteration's best elites join, not re-simulated.
        pool, pool_costs = samples, costs
        if config.keep_elites and kept is not None:
            pool = torch.cat((samples, kept), dim=1)
            pool_costs = torch.cat((costs, kept_costs), dim=1)
        # 5. The K cheapest refit μ and σ, with momentum α on the old values.
        neg, idx = torch.topk(-pool_costs, min(k, pool.shape[1]), dim=1)
        elite_costs = -neg
        iteration_elites = pool.gather(1, idx[:, :, None, None].expand(-1, -1, horizon, adim))
        elite_mean, elite_std = _fit(iteration_elites, config, ensemble_copies)
        mean = (1.0 - alpha) * elite_mean + alpha * mean
        std = (1.0 - alpha) * elite_std + alpha * std
        best_costs.append(elite_costs[:, 0])
        kept, kept_costs = iteration_elites[:, :reuse], elite_costs[:, :reuse]
    # 6. Execute the best candidate's first action, or the elite mean's.
    if config.execute == "best":
        best = pool_costs.argmin(1)
        action = pool[torch.arange(batch, device=pool.device), best, 0]
    else:
        action = elite_mean[:, 0]
    # 7. Warm start: μ one step on, its last step repeated.
    if config.shift_mean:
        mean = torch.cat((mean[:, 1:], mean[:, -1:]), dim=1)
    return ICEMResult(
        action=action,
        mean=mean,
        elites=iteration_elites[:, :reuse],
        pool=pool,
        pool_costs=pool_costs,
        elite_mean=elite_mean,
        best_costs=torch.stack(best_costs, 0),
        nan_count=nan_count,
    )


def _with_shifted_elites(
    samples: torch.Tensor, elites: torch.Tensor, has_elites: torch.Tensor
) -> torch.Tensor:
    """Overwrite the first rows with the previous elites, shifted one step.

    Each shifted elite drops its first action and takes the fresh last step
    of the row it replaces; rows of problems without elites are left as drawn.
    """
    n = elites.shape[1]
    shifted = torch.cat((elites[:, :, 1:], samples[:, :n, -1:]), dim=2)
    head = torch.where(has_elites[:, None, None, None], shifted, samples[:, :n])
    return torch.cat((head, samples[:, n:]), dim=1)


def _fit(
    elites: torch.Tensor, config: ICEMConfig, ensemble_copies: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std ``[B, H, A]`` of elite sequences ``[B, K, H, A]``.

    With ``elite_std_over_ensemble_copies`` the std is that of the K×E
    duplicated sequences, as the original computes it: the ddof correction
    uses ``K·E`` instead of ``K`` (docs/deviations.md D8).
    """
    k = elites.shape[1]
    elite_mean = elites.mean(1)
    dev2 = (elites - elite_mean.unsqueeze(1)).square().sum(1)
    if config.elite_std_over_ensemble_copies:
        var = dev2 * ensemble_copies / (k * ensemble_copies - config.std_ddof)
    else:
        var = dev2 / max(k - config.std_ddof, 1)
    return elite_mean, var.sqrt()
