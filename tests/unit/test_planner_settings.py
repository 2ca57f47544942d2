"""Every ICEMConfig field, honoured end to end by ICEMPlanner.

Each test sets a field to a non-default value on a planner and checks a
behaviour that only that value produces (the default profile is the original
code's; the paper's is set explicitly where a test needs it), so a planner (or loop) that drops
or ignores the field fails. The env is a state-free model env whose step
reward is the first action coordinate (times a gain per ensemble member),
so candidate costs are known in closed form; it records every batch of
candidates the planner imagines.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import WorldModelWrapper

from ceeus_torchrl.keys import REWARD_PER_MEMBER
from ceeus_torchrl.planners import ICEMPlanner, colored_noise_actions

H, P, K = 6, 16, 4
SMALL = {"planning_horizon": H, "num_samples": P, "num_elites": K, "iterations": 2}


class ActionRewardEnv(ModelBasedEnvBase):
    """Rollout-path model env: member e's step reward is ``gains[e] * action[0]``."""

    def __init__(self, gains=(1.0,), low=-1.0, high=1.0) -> None:
        super().__init__(
            WorldModelWrapper(
                TensorDictModule(torch.nn.Identity(), ["x"], ["x"]),
                TensorDictModule(torch.nn.Identity(), ["x"], ["reward"]),
            )
        )
        self.gains = torch.tensor(gains)
        self.per_member = len(gains) > 1
        self.observation_spec = Composite(x=Unbounded((1,)))
        low, high = torch.as_tensor(low).expand(2), torch.as_tensor(high).expand(2)
        self.action_spec = Bounded(low.clone(), high.clone(), (2,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.select("x").clone()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        rewards = self.gains[:, None] * tensordict["action"][..., None, :1]  # [*B, E, 1]
        out = TensorDict(
            x=tensordict["x"].clone(),
            reward=rewards.mean(-2),
            done=torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool),
            terminated=torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool),
            batch_size=tensordict.batch_size,
        )
        if self.per_member:
            out[REWARD_PER_MEMBER] = rewards
        return out


class FastActionRewardEnv(ActionRewardEnv):
    """The same env with the ImaginationEnv protocol; records the imagined candidates."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.ensemble_size = len(self.gains)
        self.imagined: list[torch.Tensor] = []

    def expand_state(self, tensordict: TensorDictBase) -> dict:
        return {"x": tensordict.get("x")}

    def imagine_step(self, state: dict, action: torch.Tensor):
        rewards = self.gains * action[..., :1]  # [*B, E]
        return state, rewards if self.per_member else rewards.mean(-1)

    def imagine(self, state: dict, actions: torch.Tensor, *, step=None) -> torch.Tensor:
        self.imagined.append(actions.clone())
        step = step or self.imagine_step
        rewards = []
        for t in range(actions.shape[-2]):
            state, reward = step(state, actions[..., t, :])
            rewards.append(reward)
        return torch.stack(rewards, actions.dim() - 2)

    @contextmanager
    def prepared(self, matmul_dtype=None):
        yield self


def start() -> TensorDict:
    return TensorDict(x=torch.zeros(1))


def plan(env=None, calls: int = 1, **settings):
    """A seeded planner over ``env`` (default: a fresh FastActionRewardEnv), called ``calls`` times."""
    env = FastActionRewardEnv() if env is None else env
    planner = ICEMPlanner(env, **{**SMALL, "seed": 0, **settings})
    actions = [planner(start())["action"] for _ in range(calls)]
    return planner, env, actions


def shift(mean: torch.Tensor) -> torch.Tensor:
    """mu one step on, its last step repeated."""
    return torch.cat((mean[:, 1:], mean[:, -1:]), 1)


# ------------------------------------------------------------- the sampling
LOW, HIGH = torch.tensor([-2.0, -0.3]), torch.tensor([1.0, 0.2])  # mid (-0.5, -0.05)


@pytest.mark.parametrize(
    "beta, init_std, normalization",
    [(3.5, 0.5, "original"), (2.0, 0.5, "original"), (3.5, 0.2, "original"),
     (3.5, 0.5, "unit")],
)
def test_first_candidates_are_the_seeded_colored_noise(beta, init_std, normalization):
    """Iteration 0 draws clip(mid + init_std * half * noise(noise_beta, noise_normalization))."""
    env = FastActionRewardEnv(low=LOW, high=HIGH)
    plan(env, noise_beta=beta, init_std=init_std, noise_normalization=normalization)
    noise = colored_noise_actions(
        beta, P, H, 2, generator=torch.Generator().manual_seed(0),
        normalization=normalization,
    )
    mid, half = (LOW + HIGH) / 2, (HIGH - LOW) / 2
    expected = torch.clamp(mid + init_std * half * noise, LOW, HIGH)
    torch.testing.assert_close(env.imagined[0][0], expected)


def test_init_std_scales_the_spread():
    """Doubling init_std doubles every candidate's distance from the mean."""
    wide = FastActionRewardEnv(low=-100.0, high=100.0)
    narrow = FastActionRewardEnv(low=-100.0, high=100.0)
    plan(wide, init_std=0.02)
    plan(narrow, init_std=0.01)
    torch.testing.assert_close(wide.imagined[0], 2 * narrow.imagined[0])
    assert narrow.imagined[0].std() > 0.5  # sigma = 0.01 * 100 * noise


def test_noise_normalization_sets_the_scale():
    """'original' noise is about 1.2 times the 'unit' noise at beta 3.5."""
    original, unit = FastActionRewardEnv(), FastActionRewardEnv()
    plan(original, init_std=0.1, noise_normalization="original")
    plan(unit, init_std=0.1, noise_normalization="unit")
    ratio = original.imagined[0] / unit.imagined[0]
    torch.testing.assert_close(ratio, torch.full_like(ratio, float(ratio.median())))
    assert 1.15 < float(ratio.median()) < 1.25


def test_noise_beta_sets_the_smoothness():
    """White noise (beta 0) is rough, beta 3.5 smooth: lag-1 autocorrelation."""

    def autocorrelation(beta: float) -> float:
        env = FastActionRewardEnv()
        plan(env, planning_horizon=10, num_samples=32, init_std=0.1, noise_beta=beta)
        x = env.imagined[0][0]  # [P, H, A] around mid 0
        return float((x[:, 1:] * x[:, :-1]).mean() / x.square().mean())

    assert autocorrelation(0.0) < 0.3 and autocorrelation(3.5) > 0.7


# ---------------------------------------------------------- the dimensions
def test_planning_horizon_and_num_samples_shape_the_candidates():
    """Candidates are [B, num_samples, planning_horizon, A]; the warm start [B, H, A]."""
    planner, env, _ = plan(planning_horizon=7, num_samples=11, keep_elites=False)
    assert {tuple(a.shape) for a in env.imagined} == {(1, 11, 7, 2)}
    assert planner.planning_state()["mean"].shape == (1, 7, 2)
    assert planner.last_plan["actions"].shape == (1, 11, 7, 2)


def test_iterations_count():
    """``iterations`` batches of candidates per call, one best cost each."""
    planner, env, _ = plan(iterations=4)
    assert len(env.imagined) == 4 and planner.last_plan["best_costs"].shape == (4, 1)
    planner, env, _ = plan(iterations=1)
    assert len(env.imagined) == 1


@pytest.mark.parametrize("k", [3, 6])
def test_num_elites_sets_the_elite_mean(k):
    """The elite mean (and the executed action) is the mean of the num_elites cheapest."""
    planner, _, (action,) = plan(num_elites=k, execute="mean")
    pool = planner.last_plan
    top = pool["actions"][0, pool["costs"][0].argsort()[:k]]
    torch.testing.assert_close(pool["elite_mean"][0], top.mean(0))
    torch.testing.assert_close(action, top.mean(0)[0])


# ------------------------------------------------------- the refit and state
@pytest.mark.parametrize("alpha", [0.0, 0.4])
def test_momentum_blends_the_warm_start(alpha):
    """Without shifting, the next mean is (1 - momentum) * elite mean + momentum * old mean."""
    env = FastActionRewardEnv(low=torch.tensor([-1.0, 0.0]), high=torch.tensor([1.0, 1.0]))
    planner, _, _ = plan(env, iterations=1, momentum=alpha, shift_mean=False)
    mid = torch.tensor([0.0, 0.5])
    expected = (1 - alpha) * planner.last_plan["elite_mean"] + alpha * mid
    torch.testing.assert_close(planner.planning_state()["mean"], expected)


@pytest.mark.parametrize("shift_mean", [True, False])
def test_shift_mean_between_calls(shift_mean):
    """The next call plans around the mean shifted one step (shift_mean), or the mean as is."""
    env = FastActionRewardEnv()
    planner, _, _ = plan(
        env, iterations=1, momentum=0.3, shift_elites=False, shift_mean=shift_mean
    )
    mu = 0.7 * planner.last_plan["elite_mean"]  # + 0.3 * mid 0
    warm = shift(mu) if shift_mean else mu
    torch.testing.assert_close(planner.planning_state()["mean"], warm)
    assert not torch.allclose(shift(mu), mu)
    planner(start())
    # The second call's only iteration has the warm start as its mean sample.
    torch.testing.assert_close(env.imagined[1][:, 0], warm)


@pytest.mark.parametrize("keep", [True, False])
def test_keep_elites_extends_the_pool_with_the_previous_best(keep):
    """keep_elites adds the previous iteration's best floor(xi K) candidates, not re-simulated."""
    planner, env, _ = plan(keep_elites=keep, add_mean_sample=False, shift_elites=False)
    n = planner.config.num_reused
    assert [a.shape[1] for a in env.imagined] == [P, P]
    pool = planner.last_plan["actions"]
    assert pool.shape[1] == (P + n if keep else P)
    torch.testing.assert_close(pool[:, :P], env.imagined[1])
    if keep:
        first = env.imagined[0][0]
        best = first[(-first[..., 0].sum(-1)).argsort()[:n]]  # cost = -sum of a_t[0]
        torch.testing.assert_close(pool[0, P:], best)


@pytest.mark.parametrize("fraction, reused", [(0.5, 3), (0.3, 1), (0.0, 0)])
def test_fraction_elites_reused_sets_kept_and_shifted_counts(fraction, reused):
    """floor(xi K) elites are stored, kept between iterations and shifted into the next call."""
    planner, env, _ = plan(num_elites=6, fraction_elites_reused=fraction)
    assert planner.planning_state()["elites"].shape == (1, reused, H, 2)
    assert planner.last_plan["costs"].shape == (1, P + reused)
    stored = planner.planning_state()["elites"].clone()
    planner(start())
    second = env.imagined[2]  # iteration 0 of the second call
    torch.testing.assert_close(second[:, :reused, :-1], stored[:, :, 1:])


@pytest.mark.parametrize("shift", [True, False])
def test_shift_elites_seed_the_next_call(shift):
    """shift_elites puts the stored elites, one step on, in the next call's first rows."""
    planner, env, _ = plan(shift_elites=shift, fraction_elites_reused=0.5)
    stored = planner.planning_state()["elites"].clone()
    assert stored.shape[1] == 2
    planner(start())
    head = env.imagined[2][:, :2, :-1]
    assert torch.allclose(head, stored[:, :, 1:]) is shift


@pytest.mark.parametrize("mode, rows", [("overwrite", P), ("append", P + 2)])
def test_shift_mode_overwrites_or_appends(mode, rows):
    """The second call's iteration 0 has P rows (overwrite) or P + floor(xi K) (append)."""
    planner, env, _ = plan(shift_mode=mode, fraction_elites_reused=0.5)
    stored = planner.planning_state()["elites"].clone()
    planner(start())
    assert env.imagined[2].shape[1] == rows
    torch.testing.assert_close(env.imagined[2][:, :2, :-1], stored[:, :, 1:])


@pytest.mark.parametrize("gamma, rows", [(1.0, [24, 24, 24]), (2.0, [24, 12, 8])])
def test_population_decay_shrinks_the_population(gamma, rows):
    """Iteration i draws max(2K, floor(P_{i-1} / population_decay)) candidates."""
    _, env, _ = plan(num_samples=24, iterations=3, population_decay=gamma)
    assert [a.shape[1] for a in env.imagined] == rows


def _iteration_one_spread(**settings) -> tuple[torch.Tensor, torch.Tensor]:
    """(iteration-1 candidates minus the iteration-1 mean, that mean) of a 2-iteration call.

    With momentum 0, the last iteration's row 0 is its mean (add_mean_sample)
    and the other rows are mean + elite std * noise; iteration 0 (and so the
    mean and the noise) does not depend on how the std is computed.
    """
    env = settings.pop("env", None)
    env = FastActionRewardEnv(low=-100.0, high=100.0) if env is None else env
    plan(env, init_std=0.002, momentum=0.0, add_mean_sample=True, **settings)
    last = env.imagined[1][0]
    return last[1:] - last[:1], last[0]


@pytest.mark.parametrize("k", [4, 6])
def test_std_ddof_sets_the_elite_std(k):
    """std_ddof=0 shrinks the refit std by sqrt((K - 1) / K) against std_ddof=1."""
    spread1, mean1 = _iteration_one_spread(num_elites=k, std_ddof=1)
    spread0, mean0 = _iteration_one_spread(num_elites=k, std_ddof=0)
    torch.testing.assert_close(mean0, mean1)
    torch.testing.assert_close(spread0, math.sqrt((k - 1) / k) * spread1)


@pytest.mark.parametrize("from_env", [True, False])
def test_elite_std_over_ensemble_copies(from_env):
    """With copies, the std is that of K x E elites: sqrt(E (K - 1) / (K E - 1)) times smaller."""
    e = 4

    def spread(copies: bool) -> torch.Tensor:
        if from_env:  # E read from env.ensemble_size
            env = FastActionRewardEnv(gains=(1.0,) * e, low=-100.0, high=100.0)
            settings = {"env": env}
        else:  # E given to the planner
            settings = {"ensemble_size": e}
        return _iteration_one_spread(**settings, elite_std_over_ensemble_copies=copies)[0]

    ratio = math.sqrt(e * (K - 1) / (K * e - 1))
    torch.testing.assert_close(spread(True), ratio * spread(False))


# ------------------------------------------------------ costs and execution
def _expected_costs(actions: torch.Tensor, mode: str, skip: bool, gains=(1.0,)):
    """-mean_e reduce_t(g_e * a_t[0]) for pool actions ``[1, n, H, A]``."""
    rewards = torch.tensor(gains) * actions[..., 0, None]  # [1, n, H, E]
    if mode == "sum":
        return -rewards.sum(2).mean(-1)
    return -rewards[:, :, 1 if skip else 0 :].amax(2).mean(-1)


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize(
    "mode, skip", [("sum", False), ("sum", True), ("best", False), ("best", True)]
)
def test_cost_along_trajectory_and_best_skip_first(fast, mode, skip):
    """Costs are -sum or -max of the step rewards; best_skip_first drops step 0 of 'best'."""
    env = FastActionRewardEnv() if fast else ActionRewardEnv()
    planner, _, _ = plan(env, cost_along_trajectory=mode, best_skip_first=skip)
    assert planner.fast_path is fast
    pool = planner.last_plan
    torch.testing.assert_close(pool["costs"], _expected_costs(pool["actions"], mode, skip))
    if mode == "best":  # non-vacuous: the other choices would give other costs
        other = _expected_costs(pool["actions"], "best", not skip)
        assert not torch.allclose(pool["costs"], other)
        assert not torch.allclose(pool["costs"], _expected_costs(pool["actions"], "sum", skip))


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("profile, skip", [(None, True), ("original", True), ("paper", False)])
def test_per_member_costs_reduce_each_member_first(fast, profile, skip):
    """Per-member rewards: best step per member, then the member mean (not best member-mean step).

    The default (original) profile skips step 0 of 'best'; the paper's does not.
    """
    gains = (1.0, -3.0)
    env = FastActionRewardEnv(gains) if fast else ActionRewardEnv(gains)
    settings = {} if profile is None else {"profile": profile}
    planner, _, _ = plan(env, cost_along_trajectory="best", **settings)
    pool = planner.last_plan
    expected = _expected_costs(pool["actions"], "best", skip, gains)
    torch.testing.assert_close(pool["costs"], expected)
    member_mean = -(-pool["actions"][..., 1 if skip else 0 :, 0]).amax(2)  # mean gain -1
    assert (expected - member_mean).abs().min() > 1e-3


@pytest.mark.parametrize("execute", ["best", "mean"])
def test_execute_picks_best_or_mean(execute):
    """execute='best' runs the cheapest candidate's first action, 'mean' the elite mean's."""
    planner, _, (action,) = plan(execute=execute)
    _check_execution(planner, action, execute)


def _check_execution(planner, action, execute):
    pool = planner.last_plan
    best = pool["actions"][0, pool["costs"][0].argmin(), 0]
    mean = pool["elite_mean"][0, 0]
    assert not torch.allclose(best, mean)
    torch.testing.assert_close(action, best if execute == "best" else mean)


@pytest.mark.parametrize("add", [True, False])
def test_add_mean_sample(add):
    """add_mean_sample makes the last iteration's row 0 the current mean."""
    planner, env, _ = plan(add_mean_sample=add, iterations=1, shift_elites=False)
    assert torch.equal(env.imagined[0][0, 0], torch.zeros(H, 2)) is add


@pytest.mark.parametrize("profile", ["paper", "original"])
@pytest.mark.parametrize("use_mean", [True, False])
def test_use_mean_actions_by_profile(profile, use_mean):
    """paper: use_mean_actions picks execute mean/best, always adds mu; original: best, adds mu iff set."""
    planner, env, (action,) = plan(
        profile=profile, use_mean_actions=use_mean, iterations=1, shift_elites=False
    )
    execute = "mean" if (profile == "paper" and use_mean) else "best"
    _check_execution(planner, action, execute)
    mean_added = profile == "paper" or use_mean
    assert torch.equal(env.imagined[0][0, 0], torch.zeros(H, 2)) is mean_added


@pytest.mark.parametrize("profile", [None, "original"])
def test_profile_original_defaults(profile):
    """profile='original' (the default) executes the best, skips step 0 of 'best', uses copies."""
    settings = {} if profile is None else {"profile": profile}
    planner, _, (action,) = plan(cost_along_trajectory="best", **settings)
    assert planner.config.profile == "original"
    _check_execution(planner, action, "best")
    pool = planner.last_plan
    torch.testing.assert_close(pool["costs"], _expected_costs(pool["actions"], "best", True))
    plain, _ = _iteration_one_spread(ensemble_size=4, profile="paper")
    original, _ = _iteration_one_spread(ensemble_size=4, execute="mean", **settings)
    torch.testing.assert_close(original, math.sqrt(4 * (K - 1) / (K * 4 - 1)) * plain)
    # Explicit switches win over the profile.
    planner, _, (action,) = plan(execute="mean", **settings)
    _check_execution(planner, action, "mean")


def test_profile_paper_is_reachable():
    """profile='paper' executes the elite mean, keeps step 0 of 'best', std over K elites."""
    planner, _, (action,) = plan(profile="paper", cost_along_trajectory="best")
    _check_execution(planner, action, "mean")
    pool = planner.last_plan
    torch.testing.assert_close(pool["costs"], _expected_costs(pool["actions"], "best", False))
    paper, _ = _iteration_one_spread(ensemble_size=4, profile="paper")
    plain, _ = _iteration_one_spread(ensemble_size=4, elite_std_over_ensemble_copies=False)
    torch.testing.assert_close(paper, plain)
    copies, _ = _iteration_one_spread(ensemble_size=4)  # the default: with copies
    assert not torch.allclose(paper, copies)
