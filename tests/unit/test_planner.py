"""Tests of the colored noise and the iCEM planner (ceeus_torchrl.planners).

The per-setting checks live in ``test_planner_settings.py``, the loop's
arithmetic in ``test_planner_loop.py`` and ``ICEMConfig`` in
``test_planner_config.py``.
"""

from __future__ import annotations

import math
import warnings
from contextlib import contextmanager

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import CEMPlanner, WorldModelWrapper

from ceeus_torchrl.planners import (
    ICEMConfig,
    ICEMPlanner,
    ImaginationEnv,
    colored_noise,
    colored_noise_actions,
)

# --------------------------------------------------------------------------
# A 2-D point mass with known dynamics: v' = 0.95 v + 0.1 a, p' = p + 0.1 v'.
DT, DAMP = 0.1, 0.95
GOAL = (1.0, 0.5)


class PointMassStep(torch.nn.Module):
    def forward(self, pos: torch.Tensor, vel: torch.Tensor, action: torch.Tensor):
        vel = DAMP * vel + DT * action
        return pos + DT * vel, vel


class PointMassReward(torch.nn.Module):
    def forward(self, pos: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return -torch.linalg.vector_norm(pos - goal, dim=-1, keepdim=True)


def _specs(env: EnvBase, low: float = -1.0, high: float = 1.0) -> None:
    env.observation_spec = Composite(
        pos=Unbounded((2,)), vel=Unbounded((2,)), goal=Unbounded((2,))
    )
    env.action_spec = Bounded(low, high, (2,))
    env.reward_spec = Unbounded((1,))


class PointMassModelEnv(ModelBasedEnvBase):
    """Batch-unlocked model env without the ImaginationEnv protocol: planned through ``env.rollout``."""

    def __init__(self, low: float = -1.0, high: float = 1.0) -> None:
        super().__init__(
            WorldModelWrapper(
                TensorDictModule(
                    PointMassStep(), ["pos", "vel", "action"], ["pos", "vel"]
                ),
                TensorDictModule(PointMassReward(), ["pos", "goal"], ["reward"]),
            )
        )
        _specs(self, low, high)

    def _reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.select("pos", "vel", "goal").clone()


class FastPointMassEnv(PointMassModelEnv):
    """Same env implementing :class:`ImaginationEnv` (the tensor fast path); records candidates."""

    ensemble_size = 1

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.imagined: list[torch.Tensor] = []
        self.record = False

    def expand_state(self, tensordict: TensorDictBase) -> dict:
        return {k: tensordict.get(k) for k in ("pos", "vel", "goal")}

    def imagine_step(self, state: dict, action: torch.Tensor):
        pos, vel = self.world_model[0].module(state["pos"], state["vel"], action)
        reward = self.world_model[1].module(pos, state["goal"]).squeeze(-1)
        return {**state, "pos": pos, "vel": vel}, reward

    def imagine(self, state: dict, actions: torch.Tensor, *, step=None) -> torch.Tensor:
        if self.record:
            self.imagined.append(actions.clone())
        step = step or self.imagine_step
        rewards = []
        for t in range(actions.shape[-2]):
            state, reward = step(state, actions[..., t, :])
            rewards.append(reward)
        return torch.stack(rewards, -1)

    @contextmanager
    def prepared(self, matmul_dtype=None):
        yield self


class RealPointMass(EnvBase):
    """The "real" env (batch-locked, batch ``[]``) for collector tests."""

    def __init__(self) -> None:
        super().__init__()
        _specs(self)
        self._step_fn = PointMassStep()

    def _reset(self, tensordict):
        return TensorDict(
            pos=torch.full((2,), -1.0), vel=torch.zeros(2), goal=torch.tensor(GOAL)
        )

    def _step(self, tensordict):
        pos, vel = self._step_fn(
            tensordict["pos"], tensordict["vel"], tensordict["action"]
        )
        reward = PointMassReward()(pos, tensordict["goal"])
        return TensorDict(
            pos=pos,
            vel=vel,
            goal=tensordict["goal"].clone(),
            reward=reward,
            done=torch.zeros(1, dtype=torch.bool),
            terminated=torch.zeros(1, dtype=torch.bool),
        )

    def _set_seed(self, seed):
        return seed


def start_td(batch: tuple[int, ...] = (), offset: float = 0.0) -> TensorDict:
    pos = torch.full((*batch, 2), -1.0)
    if batch:
        pos = pos + offset * torch.arange(math.prod(batch)).reshape(*batch, 1).float()
    return TensorDict(
        pos=pos,
        vel=torch.zeros(*batch, 2),
        goal=torch.tensor(GOAL).expand(*batch, 2).clone(),
        batch_size=batch,
    )


def run_episode(
    planner, steps: int, td: TensorDict | None = None
) -> tuple[float, float]:
    """Closed loop on the true dynamics; returns (final distance, return)."""
    td = start_td() if td is None else td
    step, ret = PointMassStep(), 0.0
    for _ in range(steps):
        action = planner(td.clone())["action"]
        td["pos"], td["vel"] = step(td["pos"], td["vel"], action)
        ret -= float((td["pos"] - td["goal"]).norm(dim=-1).sum())
    return float((td["pos"] - td["goal"]).norm(dim=-1).max()), ret


SMALL = {"planning_horizon": 12, "num_samples": 24, "num_elites": 5, "iterations": 3}
# --------------------------------------------------------------------------
# Colored noise
def test_colored_noise_shape_and_seed():
    """Shapes, seeding and argument checks of the colored-noise generators."""
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a = colored_noise_actions(2.0, (3, 7), 30, 4, generator=g1)
    b = colored_noise_actions(2.0, (3, 7), 30, 4, generator=g2)
    assert a.shape == (3, 7, 30, 4)
    assert torch.equal(a, b)
    assert colored_noise(1.0, (5, 1)).shape == (5, 1)
    assert colored_noise(1.0, (4, 31)).shape == (4, 31)  # odd length
    with pytest.raises(ValueError, match="beta"):
        colored_noise(-1.0, (4, 8))
    with pytest.raises(ValueError, match="normalization"):
        colored_noise(1.0, (4, 8), normalization="bad")


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0, 3.0])
def test_colored_noise_spectral_slope(beta):
    """The power spectrum falls off as f^-beta."""
    g = torch.Generator().manual_seed(0)
    n = 512
    x = colored_noise(beta, (400, n), generator=g).double()
    power = torch.fft.rfft(x, dim=-1).abs().square().mean(0)
    f = torch.fft.rfftfreq(n, dtype=torch.float64)
    sel = slice(4, n // 4)  # away from the clamped low end and the Nyquist end
    lf, lp = f[sel].log(), power[sel].log()
    slope = ((lf - lf.mean()) * (lp - lp.mean())).sum() / (
        lf - lf.mean()
    ).square().sum()
    assert abs(float(slope) + beta) < 0.15


def test_colored_noise_per_step_scale():
    """Per-step std of both normalisations, and smoothness growing with beta."""
    g = torch.Generator().manual_seed(1)
    # White noise: unit per-step std.
    assert (
        abs(float(colored_noise(0.0, (20000, 30), generator=g).std(0).mean()) - 1.0)
        < 0.03
    )
    # Original normalisation: ~1.2 at beta 3.5, H 30 (docs/method.md, "Colored noise").
    std = float(colored_noise(3.5, (20000, 30), generator=g).std(0).mean())
    assert 1.15 < std < 1.25
    # Unit normalisation: per-step std 1 for every beta and length.
    for beta, n in ((2.0, 30), (3.5, 30), (3.5, 31)):
        x = colored_noise(beta, (20000, n), generator=g, normalization="unit")
        assert abs(float(x.std(0).mean()) - 1.0) < 0.03
    # Smoother with larger beta: lag-1 autocorrelation increases.
    acs = []
    for beta in (0.0, 1.0, 2.0, 3.5):
        x = colored_noise(beta, (4000, 30), generator=g)
        acs.append(float((x[:, 1:] * x[:, :-1]).mean() / x.square().mean()))
    assert acs == sorted(acs) and acs[0] < 0.05 and acs[-1] > 0.9


# --------------------------------------------------------------------------
# Construction, options, settings
def test_defaults_are_table_s3_and_settings_override_config():
    """The planner's config is Table S3 by default; ``**settings`` override ``config``."""
    planner = ICEMPlanner(FastPointMassEnv())
    assert planner.config == ICEMConfig() and planner.config.profile == "original"
    cfg = planner.config
    assert (cfg.planning_horizon, cfg.num_samples, cfg.num_elites) == (30, 128, 10)
    assert cfg.iterations == 3 and cfg.noise_beta == 3.5 and cfg.init_std == 0.5
    assert cfg.momentum == 0.1 and cfg.num_reused == 3
    assert cfg.keep_elites and cfg.shift_elites and cfg.cost_along_trajectory == "sum"
    assert planner.fast_path and not planner.compiled  # CPU: not compiled by default
    base = ICEMConfig(planning_horizon=7, noise_beta=2.0)
    planner = ICEMPlanner(FastPointMassEnv(), base, num_samples=12, noise_beta=1.0)
    assert planner.config == base.replace(num_samples=12, noise_beta=1.0)
    for kwargs, match in (
        ({"cost_along_trajectory": "max"}, "cost_along_trajectory"),
        ({"num_elites": 200}, "num_elites"),
        ({"profile": "foo"}, "profile"),
        ({"fraction_elites_reused": 2.0}, "fraction"),
        ({"shift_mode": "x"}, "shift_mode"),
        ({"momentum": 1.0}, "momentum"),
    ):
        with pytest.raises(ValueError, match=match):
            ICEMPlanner(FastPointMassEnv(), **kwargs)
    with pytest.raises(TypeError, match="use_fast_path"):  # removed option
        ICEMPlanner(FastPointMassEnv(), use_fast_path=False)


def test_fast_path_is_chosen_by_the_protocol():
    """Envs implementing ImaginationEnv take the fast path, any other env ``env.rollout``."""
    assert isinstance(FastPointMassEnv(), ImaginationEnv)
    assert not isinstance(PointMassModelEnv(), ImaginationEnv)
    assert ICEMPlanner(FastPointMassEnv()).fast_path
    assert not ICEMPlanner(PointMassModelEnv()).fast_path
    # A TransformedEnv forwards attributes to its base env, but its transforms only
    # run through env.rollout: it must not take the fast path.
    assert not ICEMPlanner(TransformedEnv(FastPointMassEnv(), StepCounter())).fast_path


# --------------------------------------------------------------------------
# Planning behaviour
def test_reaches_goal():
    """Closed loop on the point mass, the planner reaches the goal."""
    planner = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=0)
    final, _ = run_episode(planner, 40)
    assert final < 0.1


def test_beats_torchrl_cem_at_same_budget():
    """iCEM beats TorchRL's CEMPlanner at the same sample budget, for every seed."""
    icem_returns, cem_returns = [], []
    for seed in range(3):
        icem = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=seed)
        icem_returns.append(run_episode(icem, 30)[1])
        torch.manual_seed(seed)
        cem = CEMPlanner(PointMassModelEnv(), 12, 3, 24, 5)
        cem_returns.append(run_episode(cem, 30)[1])
    assert sum(icem_returns) > sum(cem_returns)
    assert min(icem_returns) > max(cem_returns)


def test_fast_path_matches_rollout_path():
    """The tensor fast path and ``env.rollout`` of the same model plan the same actions."""
    fast = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=5)
    slow = ICEMPlanner(PointMassModelEnv(), **SMALL, seed=5)
    assert fast.fast_path and not slow.fast_path
    td = start_td()
    for _ in range(3):
        a_fast = fast(td.clone())["action"]
        a_slow = slow(td.clone())["action"]
        torch.testing.assert_close(a_fast, a_slow)
        torch.testing.assert_close(fast.last_plan["costs"], slow.last_plan["costs"])
        td["pos"], td["vel"] = PointMassStep()(td["pos"], td["vel"], a_fast)


def test_generic_env_without_fast_path():
    """A plain batched ModelBasedEnvBase is planned through ``env.rollout``."""
    planner = ICEMPlanner(
        PointMassModelEnv(), planning_horizon=5, num_samples=8, num_elites=3, seed=0
    )
    assert not planner.fast_path
    out = planner(start_td((2,), offset=0.2))
    assert out["action"].shape == (2, 2)


@pytest.mark.parametrize("execute", [None, "best", "mean"])
def test_actions_are_clipped_to_spec(execute):
    """Every candidate and the executed action lie within the action bounds."""
    env = FastPointMassEnv(low=-0.3, high=0.2)
    env.record = True
    planner = ICEMPlanner(env, **SMALL, init_std=3.0, execute=execute, seed=0)
    action = planner(start_td())["action"]
    seen = torch.cat([a.flatten() for a in env.imagined])
    assert seen.min() >= -0.3 and seen.max() <= 0.2
    assert (seen == 0.2).any() and (seen == -0.3).any()  # clipping is active
    # Compared in the action's float32 (a clipped best candidate sits exactly on a bound).
    low, high = env.action_spec.space.low, env.action_spec.space.high
    assert bool((low <= action).all()) and bool((action <= high).all())


def test_shift_elites_overwrite_first_rows():
    """The previous call's elites, shifted one step, are the first rows of the next call."""
    env = FastPointMassEnv()
    planner = ICEMPlanner(env, **SMALL, keep_elites=False, seed=0)
    n = planner.config.num_reused
    assert n == 1
    td = start_td()
    planner(td)
    stored = planner.planning_state()["elites"].clone()  # [1, n, H, A]
    assert stored.shape == (1, n, 12, 2) and bool(planner.planning_state()["has_elites"])
    env.record = True
    planner(td)
    first = env.imagined[0]  # iteration 0 of the second call
    assert first.shape[1] == planner.config.num_samples  # overwrite keeps P rows
    torch.testing.assert_close(first[:, :n, :-1], stored[:, :, 1:])
    # Without shift_elites the first rows are ordinary samples.
    env2 = FastPointMassEnv()
    plain = ICEMPlanner(env2, **SMALL, keep_elites=False, shift_elites=False, seed=0)
    plain(td)
    stored2 = plain.planning_state()["elites"].clone()
    env2.record = True
    plain(td)
    assert not torch.allclose(env2.imagined[0][:, :n, :-1], stored2[:, :, 1:])


def test_shift_mode_append_and_population_decay():
    """Appended shifted elites add rows at iteration 0; later iterations shrink by gamma."""
    env = FastPointMassEnv()
    planner = ICEMPlanner(
        env, **SMALL, shift_mode="append", population_decay=1.5, seed=0
    )
    planner(start_td())
    env.record = True
    planner(start_td())
    rows = [a.shape[1] for a in env.imagined]
    n = planner.config.num_reused
    assert rows == [24 + n, 16, 10]  # P + shifted, then max(2K, P/gamma)


def test_keep_elites_not_resimulated_and_monotone():
    """Kept elites join the pool without re-simulation, so the best cost never rises."""
    env = FastPointMassEnv()
    planner = ICEMPlanner(
        env, **SMALL, shift_elites=False, add_mean_sample=False, seed=1
    )
    env.record = True
    planner(start_td())
    assert [a.shape[1] for a in env.imagined] == [24, 24, 24]  # static rollout shape
    assert planner.last_plan["costs"].shape == (1, 24 + planner.config.num_reused)
    best = planner.last_plan["best_costs"][:, 0]
    assert bool((best[1:] <= best[:-1]).all())  # the best elite survives


def test_mean_sample_at_last_iteration():
    """The mean is a candidate of the last iteration, unless add_mean_sample=False."""
    env = FastPointMassEnv()
    planner = ICEMPlanner(env, **{**SMALL, "iterations": 1}, shift_elites=False, seed=0)
    env.record = True
    planner(start_td())
    # At t = 0 the mean is the middle of the bounds.
    assert torch.equal(env.imagined[0][0, 0], torch.zeros(12, 2))
    env2 = FastPointMassEnv()
    no_mean = ICEMPlanner(
        env2,
        **{**SMALL, "iterations": 1},
        shift_elites=False,
        add_mean_sample=False,
        seed=0,
    )
    env2.record = True
    no_mean(start_td())
    assert not torch.equal(env2.imagined[0][0, 0], torch.zeros(12, 2))


def test_execute_best_vs_mean():
    """execute='best' runs the cheapest candidate's first action, 'mean' the elite mean's."""
    td = start_td()
    best = ICEMPlanner(FastPointMassEnv(), **SMALL, execute="best", seed=2)
    action = best(td.clone())["action"]
    plan = best.last_plan
    expected = plan["actions"][0, plan["costs"][0].argmin(), 0]
    torch.testing.assert_close(action, expected)
    mean = ICEMPlanner(FastPointMassEnv(), **SMALL, execute="mean", seed=2)
    action = mean(td.clone())["action"]
    plan = mean.last_plan
    top = plan["actions"][0, plan["costs"][0].argsort()[: mean.config.num_elites]]
    torch.testing.assert_close(action, top.mean(0)[0])
    torch.testing.assert_close(action, plan["elite_mean"][0, 0])


@pytest.mark.parametrize("profile", ["original", "paper"])
def test_cost_best_plans_sensibly(profile):
    """End to end, cost_along_trajectory='best' also reaches the goal, under either profile."""
    planner = ICEMPlanner(
        FastPointMassEnv(), **SMALL, cost_along_trajectory="best", profile=profile, seed=0
    )
    # 60 steps: executing the best candidate (original) gets there more slowly than the mean.
    assert run_episode(planner, 60)[0] < 0.15


def test_state_reset_at_episode_start():
    """``is_init`` and ``reset_plan()`` forget the warm start; without them it carries over."""
    s0 = start_td()
    s1 = start_td()
    s1["pos"] = torch.tensor([0.3, -0.2])
    s1b = start_td()
    s1b["pos"] = torch.tensor([-0.5, 0.9])

    def third_action(second: TensorDict, reset: bool) -> torch.Tensor:
        planner = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=7)
        planner(s0.clone())
        planner(second.clone())
        td = s0.clone()
        td["is_init"] = torch.tensor([reset])
        return planner(td)["action"]

    # After is_init the history (s1 vs s1b) no longer matters...
    torch.testing.assert_close(third_action(s1, True), third_action(s1b, True))
    # ...but without it the warm start carries over.
    assert not torch.allclose(third_action(s1, False), third_action(s1b, False))
    # reset_plan() does the same as is_init.
    planner = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=7)
    planner(s0.clone())
    planner(s1.clone())
    planner.reset_plan()
    torch.testing.assert_close(planner(s0.clone())["action"], third_action(s1b, True))


def test_partial_reset_in_batch():
    """reset_plan(mask) resets the warm start and elites of the masked envs only."""
    planner = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=0)
    td = start_td((2,), offset=0.3)
    planner(td.clone())
    assert bool(planner.planning_state()["has_elites"].all())
    td["is_init"] = torch.tensor([[True], [False]])
    planner.reset_plan(td["is_init"])
    state = planner.planning_state()
    assert state["has_elites"].tolist() == [False, True]
    assert torch.equal(state["mean"][0], torch.zeros(12, 2))
    assert not torch.equal(state["mean"][1], torch.zeros(12, 2))


def test_planning_state_resumes_exactly():
    """load_planning_state() continues a run exactly where planning_state() left it."""
    td = start_td()
    planner = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=3)
    planner(td.clone())
    saved = {k: v.clone() if torch.is_tensor(v) else v
             for k, v in planner.planning_state().items()}
    expected = [planner(td.clone())["action"] for _ in range(2)]
    resumed = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=99)
    resumed.load_planning_state(saved)
    for action in expected:
        torch.testing.assert_close(resumed(td.clone())["action"], action)


def test_batched_equals_alone():
    """Planning a batch gives env i the actions it gets alone with seed + i."""
    seed, batch = 11, 3
    batched = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=seed)
    alone = [
        ICEMPlanner(FastPointMassEnv(), **SMALL, seed=seed + b) for b in range(batch)
    ]
    td = start_td((batch,), offset=0.4)
    for _ in range(3):
        actions = batched(td.clone())["action"]
        for b in range(batch):
            torch.testing.assert_close(actions[b], alone[b](td[b].clone())["action"])
        td["pos"], td["vel"] = PointMassStep()(td["pos"], td["vel"], actions)
    # Multi-dim batches come back in their shape.
    out = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=0)(start_td((2, 2), offset=0.1))
    assert out["action"].shape == (2, 2, 2)


def test_seeded_reproducible():
    """The same seed gives the same action, another seed another one."""
    a = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=4)(start_td())["action"]
    b = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=4)(start_td())["action"]
    c = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=5)(start_td())["action"]
    assert torch.equal(a, b) and not torch.equal(a, c)
    planner = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=5)
    planner.set_seed(4)
    assert torch.equal(planner(start_td())["action"], a)


class NaNEnv(FastPointMassEnv):
    """Rewards are NaN for candidates whose first action pushes +x."""

    def imagine(self, state, actions, *, step=None):
        rewards = super().imagine(state, actions, step=step)
        bad = actions[..., 0, 0] > 0.0
        return torch.where(
            bad.unsqueeze(-1), torch.full_like(rewards, float("nan")), rewards
        )


def test_nan_costs_never_elite_and_reported():
    """NaN costs are never elites nor executed, are counted and warned about once."""
    planner = ICEMPlanner(NaNEnv(), **SMALL, execute="best", seed=0)
    with pytest.warns(RuntimeWarning, match="NaN"):
        action = planner(start_td())["action"]
    assert planner.nan_cost_count > 0 and planner.last_nan_cost_count > 0
    assert float(action[0]) <= 0.0
    plan = planner.last_plan
    top = plan["costs"][0].argsort()[: planner.config.num_elites]
    assert torch.isfinite(plan["costs"][0, top]).all()
    assert (plan["actions"][0, top, 0, 0] <= 0.0).all()
    count = planner.nan_cost_count
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once, then only logged
        planner(start_td())
    assert planner.nan_cost_count > count


def test_collector_policy_with_init_tracker():
    """As a collector policy, the planner resets exactly where InitTracker flags a new episode."""
    from torchrl.collectors import Collector

    env = TransformedEnv(RealPointMass(), StepCounter(max_steps=4))
    env.append_transform(InitTracker())
    planner = ICEMPlanner(
        FastPointMassEnv(), planning_horizon=5, num_samples=8, num_elites=3, seed=0
    )
    resets: list[bool] = []
    original = planner.reset_plan

    def spy(mask=None):
        if mask is not None:
            resets.append(bool(mask.any()))
        original(mask)

    planner.reset_plan = spy
    collector = Collector(env, planner, frames_per_batch=8, total_frames=8)
    for batch in collector:
        assert batch["action"].shape == (8, 2)
        assert batch["is_init"].reshape(-1).tolist() == [True, False, False, False] * 2
    collector.shutdown()
    # (the collector may call the policy once more before collecting)
    assert resets[-8:] == [True, False, False, False] * 2


@pytest.mark.slow
def test_compiled_matches_eager():
    """A torch.compile'd imagined step plans the same actions as the eager one."""
    tiny = {"planning_horizon": 4, "num_samples": 8, "num_elites": 3, "iterations": 2}
    eager = ICEMPlanner(FastPointMassEnv(), **tiny, seed=3, compile=False)
    compiled = ICEMPlanner(FastPointMassEnv(), **tiny, seed=3, compile=True)
    assert compiled.compiled and not eager.compiled
    td = start_td()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fallback to eager
        for _ in range(2):
            action = eager(td.clone())["action"]
            torch.testing.assert_close(compiled(td.clone())["action"], action)


def test_compile_options_reach_torch_compile(monkeypatch):
    """compile=dict passes its items to torch.compile (over the static-shape default);
    the compiled step is the one used."""
    seen, calls = [], []

    def fake_compile(fn, **kwargs):
        seen.append(kwargs)

        def compiled(*args):
            calls.append(1)
            return fn(*args)

        return compiled

    monkeypatch.setattr(torch, "compile", fake_compile)
    tiny = {"planning_horizon": 4, "num_samples": 8, "num_elites": 3, "iterations": 2}
    planner = ICEMPlanner(FastPointMassEnv(), **tiny, seed=3, compile={"mode": "x"})
    assert planner.compiled and seen == [{"dynamic": False, "mode": "x"}]
    eager = ICEMPlanner(FastPointMassEnv(), **tiny, seed=3, compile=False)
    assert len(seen) == 1 and not eager.compiled
    td = start_td()
    torch.testing.assert_close(planner(td.clone())["action"], eager(td.clone())["action"])
    assert len(calls) == 2 * 4  # iterations x horizon steps
    # The env.rollout path has no step to compile: asking for it warns, then plans eagerly.
    assert not ICEMPlanner(PointMassModelEnv(), **tiny).compiled
    with pytest.warns(UserWarning, match="PointMassModelEnv does not implement ImaginationEnv"):
        assert not ICEMPlanner(PointMassModelEnv(), **tiny, compile=True).compiled


def test_config_must_be_an_icem_config():
    """A positional horizon or a dict as config gives a TypeError that says what to pass."""
    for bad in (40, {"init_std": 0.3}):
        with pytest.raises(TypeError, match="config must be an ICEMConfig"):
            ICEMPlanner(FastPointMassEnv(), bad)



def test_compile_failure_falls_back_to_eager(monkeypatch):
    """If compiling fails, the planner warns once and plans eagerly with the same result."""

    def broken_compile(fn, **kwargs):
        def compiled(*args):
            raise RuntimeError("no C++ compiler")

        return compiled

    tiny = {"planning_horizon": 4, "num_samples": 8, "num_elites": 3, "iterations": 2}
    eager = ICEMPlanner(FastPointMassEnv(), **tiny, seed=3, compile=False)
    monkeypatch.setattr(torch, "compile", broken_compile)
    planner = ICEMPlanner(FastPointMassEnv(), **tiny, seed=3, compile=True)
    td = start_td()
    with pytest.warns(RuntimeWarning, match="no C.. compiler"):
        action = planner(td.clone())["action"]
    torch.testing.assert_close(action, eager(td.clone())["action"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        torch.testing.assert_close(planner(td.clone())["action"], eager(td.clone())["action"])


# --------------------------------------------------------------------------
# With the library's ObjectCentricModelEnv (ensemble imagination)
def _object_spec(num_objects: int = 2):
    return Composite(
        agent=Composite(observation=Unbounded((10,))),
        objects=Composite(
            observation=Unbounded((num_objects, 12)),
            goal=Unbounded((num_objects, 3)),
            shape=(num_objects,),
        ),
    )


def _rollout_only(env_cls):
    """A subclass of an ObjectCentricModelEnv class that hides the ImaginationEnv protocol."""

    class RolloutOnly(env_cls):
        imagine = None  # not an ImaginationEnv: planned through env.rollout

    return RolloutOnly


def _gnn_env(reward, rollout_only: bool = False):
    """A 3-member GNN model env with ``reward`` (optionally without the fast path)."""
    from ceeus_torchrl.envs import ObjectCentricModelEnv
    from ceeus_torchrl.models import GNNEnsemble

    torch.manual_seed(0)
    model = GNNEnsemble(
        agent_dim=10, object_dim=12, action_dim=4, hidden=16, ensemble_size=3
    )
    cls = _rollout_only(ObjectCentricModelEnv) if rollout_only else ObjectCentricModelEnv
    return cls(
        WorldModelWrapper(model, reward),
        state_spec=_object_spec(),
        action_spec=Bounded(-1.0, 1.0, (4,)),
    )


def test_gnn_model_env_fast_path_matches_rollout(monkeypatch):
    """On a GNN model env, the fast path, its step-wise (compiled) form and env.rollout agree."""
    from ceeus_torchrl.rewards import EnsembleDisagreementReward, TaskReward

    real = _object_spec().rand()
    kwargs = {"planning_horizon": 5, "num_samples": 12, "num_elites": 4, "seed": 0}
    # The step the planner compiles, without the compile cost.
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: fn)
    for make_reward in (
        EnsembleDisagreementReward,
        lambda: TaskReward("stack", env="construction"),
    ):
        env = _gnn_env(make_reward())
        fast = ICEMPlanner(env, **kwargs)
        stepwise = ICEMPlanner(env, **kwargs, compile=True)
        assert fast.fast_path and not fast.compiled and stepwise.compiled
        rollout_env = _gnn_env(make_reward(), rollout_only=True)
        slow = ICEMPlanner(rollout_env, **kwargs)
        assert not slow.fast_path
        for _ in range(2):
            action = fast(real.clone())["action"]
            torch.testing.assert_close(action, stepwise(real.clone())["action"])
            # env.rollout does not reset the reward context: do it as a reset would.
            rollout_env.reset(real.clone())
            torch.testing.assert_close(action, slow(real.clone())["action"])


def test_matmul_dtype_option():
    """matmul_dtype float32 changes nothing, bfloat16 plans in bounds, bad values are refused."""
    from ceeus_torchrl.rewards import EnsembleDisagreementReward

    env = _gnn_env(EnsembleDisagreementReward())
    real = _object_spec().rand()
    kwargs = {"planning_horizon": 5, "num_samples": 12, "num_elites": 4, "seed": 0}
    default = ICEMPlanner(env, **kwargs)(real.clone())["action"]
    same = ICEMPlanner(env, **kwargs, matmul_dtype="float32")(real.clone())["action"]
    assert torch.equal(default, same)
    low = ICEMPlanner(env, **kwargs, matmul_dtype=torch.bfloat16)
    assert low.matmul_dtype is torch.bfloat16
    action = low(real.clone())["action"]
    assert torch.isfinite(action).all() and action.abs().max() <= 1.0
    with pytest.raises(ValueError, match="matmul_dtype must be one of"):
        ICEMPlanner(env, **kwargs, matmul_dtype="int8")
    # Models without reduced-precision inference are refused up front.
    with pytest.raises(ValueError, match="reduced-precision"):
        ICEMPlanner(_two_member_env(), **kwargs, matmul_dtype="bfloat16")
    with pytest.raises(ValueError, match="prepared"):
        ICEMPlanner(PointMassModelEnv(), **kwargs, matmul_dtype="bfloat16")


class _LinearMembers(torch.nn.Module):
    """Member m moves the agent by ``gain[m] * action``; objects stay."""

    def __init__(self, gains: tuple[float, ...]) -> None:
        super().__init__()
        self.gains = torch.tensor(gains)
        self.ensemble_size = len(gains)

    def forward(self, agent, objects, action):
        step = self.gains[:, None] * action[..., None, :1]  # [*B, E, 1]
        return torch.cat((agent[..., :1] + step, agent[..., 1:]), -1), objects


class _PerMemberHeight(torch.nn.Module):
    def forward(self, agent):
        return agent[..., :1]  # [*B, E, 1], per member


def _two_member_env(rollout_only: bool = False):
    """Member 0 moves the agent by +action, member 1 by -3 x action; reward = height."""
    from ceeus_torchrl.envs import ObjectCentricModelEnv
    from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS

    transition = TensorDictModule(
        _LinearMembers((1.0, -3.0)),
        [AGENT_OBS, OBJECTS_OBS, ACTION],
        [AGENT_OBS, OBJECTS_OBS],
    )
    reward = TensorDictModule(_PerMemberHeight(), [AGENT_OBS], ["reward"])
    cls = _rollout_only(ObjectCentricModelEnv) if rollout_only else ObjectCentricModelEnv
    return cls(
        WorldModelWrapper(transition, reward),
        state_spec=_object_spec(),
        action_spec=Bounded(-1.0, 1.0, (4,)),
    )


@pytest.mark.parametrize("rollout_only", [False, True])
def test_ensemble_costs_are_member_means(rollout_only):
    """Members disagree on the action's sign: the planner follows their mean."""
    # Member 0 says +action raises the reward, member 1 (3x stronger) says the
    # opposite: the member mean favours negative actions.
    env = _two_member_env(rollout_only)
    assert env.ensemble_size == 2
    planner = ICEMPlanner(
        env, planning_horizon=4, num_samples=32, num_elites=5, seed=0
    )
    assert planner.fast_path is not rollout_only and planner.ensemble_size == 2
    action = planner(_object_spec().zero())["action"]
    assert float(action[0]) < -0.5


def _member_heights(actions: torch.Tensor) -> torch.Tensor:
    """Heights ``[..., H, E]`` of the two members of ``_two_member_env`` from height 0."""
    climb = actions[..., 0].cumsum(-1)
    return torch.stack((climb, -3.0 * climb), -1)


@pytest.mark.parametrize("profile", ["original", "paper"])
@pytest.mark.parametrize("rollout_only", [False, True])
def test_per_member_rewards_are_reduced_per_member(rollout_only, profile):
    """Per-member rewards: each member's trajectory is reduced, then members are averaged.

    The original profile (the default) skips the first step of 'best', the paper's does not.
    """
    env = _two_member_env(rollout_only)
    td = _object_spec().zero()
    small = {"planning_horizon": 4, "num_samples": 16, "num_elites": 4, "iterations": 2}
    first = 1 if profile == "original" else 0
    costs = {}
    for mode in ("best", "sum"):
        planner = ICEMPlanner(env, **small, cost_along_trajectory=mode, profile=profile, seed=0)
        assert planner.fast_path is not rollout_only
        planner(td.clone())
        plan = planner.last_plan
        heights = _member_heights(plan["actions"])  # [1, n, H, E]
        if mode == "best":
            per_member = -heights[..., first:, :].amax(-2).mean(-1)
            member_mean = -heights[..., first:, :].mean(-1).amax(-1)
        else:
            per_member = -heights.sum(-2).mean(-1)
            member_mean = -heights.mean(-1).sum(-1)
        torch.testing.assert_close(plan["costs"], per_member)
        costs[mode] = (per_member, member_mean)
    # The reductions differ for "best" (max and mean do not commute), not for "sum".
    assert (costs["best"][0] - costs["best"][1]).abs().min() > 0.01
    torch.testing.assert_close(costs["sum"][0], costs["sum"][1])
    # The helper is the env's model; with constant +1 / -1 actions over 4 steps
    # the per-member costs are (-0.5, -5.5), the member-mean ones (1, -4).
    actions = torch.ones(2, 4, 4)
    actions[1] = -1.0
    model = _two_member_env()
    rewards = model.imagine(model.expand_state(td.expand(2)), actions)  # [2, H, E]
    torch.testing.assert_close(rewards, _member_heights(actions))
    torch.testing.assert_close(-rewards.amax(-2).mean(-1), torch.tensor([-0.5, -5.5]))
    torch.testing.assert_close(-rewards.mean(-1).amax(-1), torch.tensor([1.0, -4.0]))
