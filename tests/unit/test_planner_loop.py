"""The arithmetic of the pure iCEM loop (``icem_optimize``) with hand-written noise and costs.

Every test drives :func:`icem_optimize` with a ``sample_noise`` that returns
known tensors and an ``evaluate`` that records its candidates, and checks the
candidates, the refit and the returned state against a hand computation.
"""

from __future__ import annotations

import math

import pytest
import torch

from ceeus_torchrl.planners import ICEMConfig, icem_optimize

H, A = 5, 2


def cfg(**changes) -> ICEMConfig:
    """A small resolved config; every switch not under test is off."""
    base = {
        "planning_horizon": H,
        "num_samples": 8,
        "num_elites": 3,
        "iterations": 1,
        "momentum": 0.0,
        "keep_elites": False,
        "shift_elites": False,
        "add_mean_sample": False,
        "shift_mean": False,
        "execute": "mean",
    }
    return ICEMConfig(**{**base, **changes}).resolved()


class Recorder:
    """``evaluate`` (cost: squared distance to a target, a fixed cost per candidate) and ``sample_noise``.

    ``noise[i]`` (``[B, rows, H, A]``, at least as many rows as asked) is the
    i-th draw; every draw and every batch of candidates is recorded.
    """

    def __init__(self, noise: list[torch.Tensor], target: float = 0.3) -> None:
        self.noise, self.target = noise, target
        self.rows: list[int] = []
        self.candidates: list[torch.Tensor] = []

    def cost(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.target).square().sum((-2, -1))

    def evaluate(self, actions: torch.Tensor) -> torch.Tensor:
        self.candidates.append(actions.clone())
        return self.cost(actions)

    def sample_noise(self, rows: int) -> torch.Tensor:
        self.rows.append(rows)
        return self.noise[len(self.rows) - 1][:, :rows]


def noises(count: int, batch: int = 1, rows: int = 12, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, rows, H, A, generator=g) for _ in range(count)]


def run(config: ICEMConfig, rec: Recorder, *, batch: int = 1, mean=None, elites=None,
        has_elites=None, low=-math.inf, high=math.inf, half=1.0, copies: int = 1):
    """icem_optimize on ``rec`` with scalar-or-[A] bounds and defaults for the rest."""
    n = config.num_reused
    return icem_optimize(
        config,
        rec.evaluate,
        rec.sample_noise,
        mean=torch.zeros(batch, H, A) if mean is None else mean,
        elites=torch.zeros(batch, n, H, A) if elites is None else elites,
        has_elites=(
            torch.zeros(batch, dtype=torch.bool) if has_elites is None else has_elites
        ),
        low=torch.as_tensor(low, dtype=torch.float32).expand(A),
        high=torch.as_tensor(high, dtype=torch.float32).expand(A),
        half_range=torch.as_tensor(half, dtype=torch.float32).expand(A),
        ensemble_copies=copies,
    )


def top(candidates: torch.Tensor, costs: torch.Tensor, k: int) -> torch.Tensor:
    """The ``k`` cheapest candidates ``[B, k, H, A]``, cheapest first."""
    idx = costs.argsort(1)[:, :k]
    return candidates[torch.arange(candidates.shape[0])[:, None], idx]


def test_samples_are_clipped_mean_plus_init_std_times_half_range_noise():
    """Iteration 0 samples clip(mu + init_std * half_range * noise) to the bounds."""
    rec = Recorder(noises(1))
    mean = torch.randn(1, H, A) * 0.1
    half = torch.tensor([0.5, 2.0])
    run(cfg(init_std=0.3), rec, mean=mean, low=-0.4, high=0.6, half=half)
    expected = (mean.unsqueeze(1) + 0.3 * half * rec.noise[0][:, :8]).clamp(-0.4, 0.6)
    torch.testing.assert_close(rec.candidates[0], expected)
    assert rec.rows == [8]  # num_samples rows
    assert rec.candidates[0].shape == (1, 8, H, A)  # planning horizon from the mean


def test_refit_with_momentum_on_mean_and_std():
    """mu, sigma <- (1 - alpha) * elite stats + alpha * old, at every iteration."""
    alpha, k = 0.25, 3
    rec = Recorder(noises(2))
    mean0 = torch.randn(1, H, A) * 0.1
    out = run(cfg(iterations=2, momentum=alpha, init_std=0.4), rec, mean=mean0)
    s0, s1 = rec.candidates
    torch.testing.assert_close(s0, mean0.unsqueeze(1) + 0.4 * rec.noise[0][:, :8])
    e0 = top(s0, rec.cost(s0), k)
    mean1 = (1 - alpha) * e0.mean(1) + alpha * mean0
    std1 = (1 - alpha) * e0.std(1, correction=1) + alpha * 0.4
    torch.testing.assert_close(s1, mean1.unsqueeze(1) + std1.unsqueeze(1) * rec.noise[1][:, :8])
    e1 = top(s1, rec.cost(s1), k)
    torch.testing.assert_close(out.elite_mean, e1.mean(1))
    torch.testing.assert_close(out.mean, (1 - alpha) * e1.mean(1) + alpha * mean1)
    torch.testing.assert_close(out.action, e1.mean(1)[:, 0])  # execute="mean"
    best = torch.stack((rec.cost(s0).min(1).values, rec.cost(s1).min(1).values))
    torch.testing.assert_close(out.best_costs, best)
    # The number of elites matters: K = 5 gives another elite mean.
    other = run(cfg(iterations=2, momentum=alpha, init_std=0.4, num_elites=5),
                Recorder(noises(2)), mean=mean0)
    assert not torch.allclose(other.elite_mean, out.elite_mean)


@pytest.mark.parametrize("ddof", [0, 1])
def test_elite_std_ddof(ddof):
    """The elite std uses std_ddof degrees of freedom."""
    rec = Recorder(noises(2))
    run(cfg(iterations=2, std_ddof=ddof), rec)
    s0, s1 = rec.candidates
    e0 = top(s0, rec.cost(s0), 3)
    std1 = e0.std(1, correction=ddof)
    torch.testing.assert_close(s1, e0.mean(1).unsqueeze(1) + std1.unsqueeze(1) * rec.noise[1][:, :8])


@pytest.mark.parametrize("ddof", [0, 1])
def test_elite_std_over_ensemble_copies(ddof):
    """With copies, sigma is the std of the K x E duplicated elites (D8); without, of the K."""
    k, copies = 3, 4
    stds = {}
    for on in (False, True):
        rec = Recorder(noises(2))
        run(cfg(iterations=2, std_ddof=ddof, elite_std_over_ensemble_copies=on), rec,
            copies=copies)
        s0, s1 = rec.candidates
        e0 = top(s0, rec.cost(s0), k)
        stds[on] = (s1 - e0.mean(1).unsqueeze(1)) / rec.noise[1][:, :8]
        dup = e0.repeat_interleave(copies, dim=1) if on else e0
        torch.testing.assert_close(stds[on], dup.std(1, correction=ddof).unsqueeze(1).expand_as(s1))
    ratio = math.sqrt(copies * (k - ddof) / (k * copies - ddof))
    torch.testing.assert_close(stds[True], ratio * stds[False])
    assert ddof == 0 or ratio < 0.99  # the switch changes sigma where ddof > 0


def test_keep_elites_join_the_pool_without_resimulation():
    """From iteration 1, the best floor(xi K) elites join the pool with their old costs."""
    config = cfg(iterations=2, keep_elites=True, num_elites=4, fraction_elites_reused=0.5)
    rec = Recorder(noises(2))
    out = run(config, rec)
    s0, s1 = rec.candidates
    assert rec.rows == [8, 8] and s1.shape[1] == 8  # kept elites are not re-evaluated
    kept = top(s0, rec.cost(s0), 2)
    torch.testing.assert_close(out.pool, torch.cat((s1, kept), 1))
    torch.testing.assert_close(out.pool_costs, torch.cat((rec.cost(s1), rec.cost(kept)), 1))
    pool_elites = top(out.pool, out.pool_costs, 4)
    torch.testing.assert_close(out.elite_mean, pool_elites.mean(1))
    torch.testing.assert_close(out.elites, pool_elites[:, :2])  # the floor(xi K) best
    off = run(config.replace(keep_elites=False), Recorder(noises(2)))
    assert off.pool.shape[1] == 8


def test_shifted_elites_overwrite_first_rows_where_a_problem_has_them():
    """Iteration 0: previous elites, one step on plus a fresh last step, replace the first rows."""
    config = cfg(shift_elites=True, num_elites=4, fraction_elites_reused=0.5)
    rec = Recorder(noises(1, batch=2))
    elites = torch.randn(2, 2, H, A)
    run(config, rec, batch=2, elites=elites, has_elites=torch.tensor([True, False]))
    drawn = 0.5 * rec.noise[0][:, :8]  # mu 0, sigma init_std = 0.5, no bounds
    s0 = rec.candidates[0]
    assert s0.shape == (2, 8, H, A)
    torch.testing.assert_close(s0[0, :2, :-1], elites[0, :, 1:])
    torch.testing.assert_close(s0[0, :2, -1], drawn[0, :2, -1])
    torch.testing.assert_close(s0[0, 2:], drawn[0, 2:])
    torch.testing.assert_close(s0[1], drawn[1])  # no elites yet: as drawn
    for off in (config.replace(shift_elites=False), config.replace(fraction_elites_reused=0.0)):
        rec = Recorder(noises(1, batch=2))
        run(off, rec, batch=2, elites=elites[:, : off.num_reused],
            has_elites=torch.tensor([True, True]))
        torch.testing.assert_close(rec.candidates[0], 0.5 * rec.noise[0][:, :8])


def test_shift_mode_append_adds_rows():
    """shift_mode='append' draws P + floor(xi K) rows at iteration 0 and keeps them all."""
    config = cfg(shift_elites=True, num_elites=4, fraction_elites_reused=0.5,
                 shift_mode="append", iterations=2)
    rec = Recorder(noises(2))
    elites = torch.randn(1, 2, H, A)
    run(config, rec, elites=elites, has_elites=torch.tensor([True]))
    assert rec.rows == [10, 8]
    torch.testing.assert_close(rec.candidates[0][0, :2, :-1], elites[0, :, 1:])
    torch.testing.assert_close(rec.candidates[0][0, 2:], 0.5 * rec.noise[0][0, 2:10])


def test_population_decay_shrinks_later_iterations():
    """Iteration i draws max(2K, floor(P_{i-1} / gamma)) rows."""
    rec = Recorder(noises(4, rows=40))
    run(cfg(num_samples=40, num_elites=3, iterations=4, population_decay=2.0), rec)
    assert rec.rows == [40, 20, 10, 6]
    rec = Recorder(noises(3, rows=40))
    run(cfg(num_samples=40, iterations=3), rec)
    assert rec.rows == [40, 40, 40]


def test_iterations_count_and_best_costs():
    """``iterations`` evaluations per call, one best cost each."""
    rec = Recorder(noises(4))
    out = run(cfg(iterations=4), rec)
    assert len(rec.candidates) == 4 and out.best_costs.shape == (4, 1)


def test_mean_sample_at_last_iteration_only():
    """add_mean_sample puts mu (the current one) in row 0 of the last iteration only."""
    rec = Recorder(noises(2))
    mean0 = torch.randn(1, H, A) * 0.1
    run(cfg(iterations=2, add_mean_sample=True), rec, mean=mean0)
    s0, s1 = rec.candidates
    torch.testing.assert_close(s0, mean0.unsqueeze(1) + 0.5 * rec.noise[0][:, :8])
    e0 = top(s0, rec.cost(s0), 3)
    torch.testing.assert_close(s1[:, 0], e0.mean(1))
    drawn = e0.mean(1).unsqueeze(1) + e0.std(1).unsqueeze(1) * rec.noise[1][:, :8]
    torch.testing.assert_close(s1[:, 1:], drawn[:, 1:])
    rec = Recorder(noises(1))
    run(cfg(add_mean_sample=False), rec, mean=mean0)
    torch.testing.assert_close(rec.candidates[0], mean0.unsqueeze(1) + 0.5 * rec.noise[0][:, :8])


def test_execute_best_or_mean():
    """execute='best' returns the cheapest pool row's first action, 'mean' the elite mean's."""
    rec = Recorder(noises(1))
    out = run(cfg(execute="best"), rec)
    s0 = rec.candidates[0]
    torch.testing.assert_close(out.action, top(s0, rec.cost(s0), 1)[:, 0, 0])
    out = run(cfg(execute="mean"), Recorder(noises(1)))
    torch.testing.assert_close(out.action, top(s0, rec.cost(s0), 3).mean(1)[:, 0])
    assert not torch.allclose(out.action, top(s0, rec.cost(s0), 1)[:, 0, 0])


@pytest.mark.parametrize("alpha", [0.0, 0.4])
def test_shift_mean_warm_start(alpha):
    """shift_mean returns mu one step on with its last step repeated; off, mu itself."""
    mean0 = torch.randn(1, H, A) * 0.1
    rec = Recorder(noises(1))
    plain = run(cfg(momentum=alpha), rec, mean=mean0)
    s0 = rec.candidates[0]
    mu = (1 - alpha) * top(s0, rec.cost(s0), 3).mean(1) + alpha * mean0
    torch.testing.assert_close(plain.mean, mu)
    shifted = run(cfg(momentum=alpha, shift_mean=True), Recorder(noises(1)), mean=mean0)
    torch.testing.assert_close(shifted.mean, torch.cat((mu[:, 1:], mu[:, -1:]), 1))


def test_nan_costs_become_inf_and_are_counted():
    """NaN costs count in nan_count and rank last (+inf)."""
    rec = Recorder(noises(1))

    def evaluate(actions):
        costs = rec.evaluate(actions)
        return torch.where(actions[..., 0, 0] > 0, torch.nan, costs)

    out = icem_optimize(
        cfg(), evaluate, rec.sample_noise, mean=torch.zeros(1, H, A),
        elites=torch.zeros(1, 0, H, A), has_elites=torch.zeros(1, dtype=torch.bool),
        low=torch.full((A,), -math.inf), high=torch.full((A,), math.inf),
        half_range=torch.ones(A),
    )
    bad = rec.candidates[0][..., 0, 0] > 0
    assert int(out.nan_count) == int(bad.sum()) > 0
    assert torch.isinf(out.pool_costs[bad]).all()
    assert torch.isfinite(out.pool_costs[~bad]).all()
