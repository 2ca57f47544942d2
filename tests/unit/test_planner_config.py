"""ICEMConfig: defaults, validation, profile resolution and the tasks' planner settings."""

from __future__ import annotations

import dataclasses
import math

import pytest

from ceeus_torchrl.planners import ICEMConfig
from ceeus_torchrl.tasks import get_task


def test_defaults_are_table_s3():
    """The defaults are Table S3's general settings, under the original code's profile."""
    cfg = ICEMConfig()
    assert (cfg.planning_horizon, cfg.num_samples, cfg.num_elites, cfg.iterations) == (
        30, 128, 10, 3
    )
    assert (cfg.noise_beta, cfg.init_std, cfg.momentum) == (3.5, 0.5, 0.1)
    assert cfg.keep_elites and cfg.shift_elites and cfg.use_mean_actions
    assert cfg.fraction_elites_reused == 0.3 and cfg.num_reused == 3
    assert cfg.cost_along_trajectory == "sum" and cfg.profile == "original"
    assert cfg.shift_mean and cfg.shift_mode == "overwrite" and cfg.std_ddof == 1
    assert cfg.population_decay == 1.0 and cfg.noise_normalization == "original"
    assert None is cfg.execute is cfg.add_mean_sample is cfg.best_skip_first
    assert cfg.elite_std_over_ensemble_copies is None


def test_default_profile_resolves_to_the_original_code():
    """By default the switches resolve as the original code (the published numbers) does."""
    cfg = ICEMConfig().resolved()
    assert (cfg.execute, cfg.add_mean_sample, cfg.best_skip_first,
            cfg.elite_std_over_ensemble_copies) == ("best", True, True, True)
    assert ICEMConfig(use_mean_actions=False).resolved().add_mean_sample is False
    paper = ICEMConfig(profile="paper").resolved()  # the paper's text stays reachable
    assert (paper.execute, paper.add_mean_sample, paper.best_skip_first,
            paper.elite_std_over_ensemble_copies) == ("mean", True, False, False)


@pytest.mark.parametrize(
    "profile, use_mean, expected",
    [
        # (execute, add_mean_sample, best_skip_first, elite_std_over_ensemble_copies)
        ("paper", True, ("mean", True, False, False)),
        ("paper", False, ("best", True, False, False)),
        ("original", True, ("best", True, True, True)),
        ("original", False, ("best", False, True, True)),
    ],
)
def test_resolved_follows_profile_and_use_mean_actions(profile, use_mean, expected):
    """resolved() fills the None switches from the profile and use_mean_actions (D1, D3, D8)."""
    cfg = ICEMConfig(profile=profile, use_mean_actions=use_mean).resolved()
    got = (cfg.execute, cfg.add_mean_sample, cfg.best_skip_first,
           cfg.elite_std_over_ensemble_copies)
    assert got == expected


def test_explicit_switches_win_over_the_profile():
    """A set switch is kept by resolved() whatever the profile."""
    explicit = {"execute": "mean", "add_mean_sample": False, "best_skip_first": False,
                "elite_std_over_ensemble_copies": False}
    cfg = ICEMConfig(profile="original", **explicit).resolved()
    assert {k: getattr(cfg, k) for k in explicit} == explicit
    cfg = ICEMConfig(execute="best", add_mean_sample=False, best_skip_first=True,
                     elite_std_over_ensemble_copies=True).resolved()
    assert (cfg.execute, cfg.add_mean_sample, cfg.best_skip_first,
            cfg.elite_std_over_ensemble_copies) == ("best", False, True, True)


@pytest.mark.parametrize(
    "fraction, elites, reused", [(0.3, 10, 3), (0.5, 6, 3), (0.1, 4, 0), (1.0, 4, 4), (0.0, 5, 0)]
)
def test_num_reused_is_floor_xi_k(fraction, elites, reused):
    """num_reused = floor(fraction_elites_reused * num_elites), robust to float error."""
    cfg = ICEMConfig(num_samples=16, num_elites=elites, fraction_elites_reused=fraction)
    assert cfg.num_reused == reused


def test_frozen_and_replace_validates():
    """The config is immutable; replace() returns a validated copy."""
    cfg = ICEMConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.init_std = 0.3  # type: ignore[misc]
    assert cfg.replace(init_std=0.3).init_std == 0.3 and cfg.init_std == 0.5
    with pytest.raises(ValueError, match="init_std"):
        cfg.replace(init_std=-1.0)
    with pytest.raises(TypeError):
        cfg.replace(not_a_setting=1)


INVALID = [
    ("planning_horizon", 0),
    ("planning_horizon", 2.5),
    ("planning_horizon", True),
    ("num_samples", 0),
    ("num_samples", "8"),
    ("num_elites", 0),
    ("num_elites", 200),  # > num_samples
    ("iterations", 0),
    ("noise_beta", -0.5),
    ("noise_beta", math.nan),
    ("noise_beta", math.inf),
    ("init_std", 0),
    ("init_std", -0.1),
    ("init_std", math.nan),
    ("init_std", True),
    ("momentum", -0.1),
    ("momentum", 1.0),
    ("momentum", math.nan),
    ("fraction_elites_reused", -0.1),
    ("fraction_elites_reused", 1.5),
    ("fraction_elites_reused", math.nan),
    ("cost_along_trajectory", "max"),
    ("profile", "foo"),
    ("execute", "median"),
    ("shift_mode", "prepend"),
    ("noise_normalization", "std"),
    ("std_ddof", 2),
    ("population_decay", 0.5),
    ("population_decay", math.inf),
]


@pytest.mark.parametrize("field, value", INVALID)
def test_invalid_value_raises_naming_the_field(field, value):
    """Each out-of-range value raises a ValueError that names its field."""
    with pytest.raises(ValueError, match=rf"ICEMConfig\.{field} must be"):
        ICEMConfig(**{field: value})


def test_cross_field_constraints_name_the_field():
    """Constraints between fields name the field to change."""
    with pytest.raises(ValueError, match=r"ICEMConfig\.num_elites must be > std_ddof"):
        ICEMConfig(num_elites=1, std_ddof=1)
    ICEMConfig(num_elites=1, std_ddof=0)  # one elite is fine without the correction
    with pytest.raises(ValueError, match=r"ICEMConfig\.planning_horizon must be >= 2"):
        ICEMConfig(planning_horizon=1, cost_along_trajectory="best", profile="original")
    with pytest.raises(ValueError, match=r"ICEMConfig\.planning_horizon must be >= 2"):
        ICEMConfig(planning_horizon=1, cost_along_trajectory="best", best_skip_first=True)
    with pytest.raises(ValueError, match=r"ICEMConfig\.planning_horizon must be >= 2"):
        ICEMConfig(planning_horizon=1, cost_along_trajectory="best")  # default: original
    ICEMConfig(planning_horizon=1, cost_along_trajectory="best", profile="paper")  # no skip
    ICEMConfig(planning_horizon=1, cost_along_trajectory="best", best_skip_first=False)
    ICEMConfig(planning_horizon=1, profile="original")  # "sum": nothing skipped


def test_every_field_is_covered_by_the_settings_tests():
    """The field list these tests were written for is the config's (add a test for a new field)."""
    assert [f.name for f in dataclasses.fields(ICEMConfig)] == [
        "planning_horizon", "num_samples", "num_elites", "iterations", "noise_beta",
        "init_std", "momentum", "keep_elites", "shift_elites", "fraction_elites_reused",
        "use_mean_actions", "cost_along_trajectory", "profile", "execute",
        "add_mean_sample", "best_skip_first", "shift_mean", "shift_mode",
        "elite_std_over_ensemble_copies", "std_ddof", "population_decay",
        "noise_normalization",
    ]


# ------------------------------------------------------ the tasks' settings
def test_task_planner_configs_tables_s3_s4():
    """Per-task settings (Table S4) and the original code's (D4, D5) come from the task registry."""
    push = get_task("playground", "push").planner_config()
    assert push.planning_horizon == 40 and push.init_std == 0.8
    stack = get_task("construction", "stack").planner_config()
    assert stack.cost_along_trajectory == "best" and not stack.use_mean_actions
    assert get_task("construction", "throw").planner_config().noise_beta == 2.0
    pg = get_task("playground", "free_play").planner_config()
    assert not pg.keep_elites and not pg.shift_elites and pg.init_std == 0.8
    # The default profile is the original code's (D4, D5, D23 applied) ...
    construction = get_task("construction", "free_play")
    assert construction.planner_config().init_std == 0.8
    assert construction.planner_config("original").init_std == 0.8
    assert construction.planner_config().profile == "original"
    assert not get_task("construction", "pick_and_place").planner_config().shift_elites
    assert not get_task("construction", "pick_and_place").planner_config("original").shift_elites
    assert pg.fraction_elites_reused == 0.1
    flip = get_task("construction", "flip").planner_config()
    assert flip.profile == "original" and flip.resolved().execute == "best"
    # ... and the paper's values (Tables S3/S4) are one switch away.
    paper = construction.planner_config("paper")
    assert paper.init_std == 0.5 and paper.profile == "paper"
    assert get_task("construction", "pick_and_place").planner_config("paper").shift_elites
    assert get_task("playground", "free_play").planner_config("paper").fraction_elites_reused == 0.3
    assert get_task("construction", "flip").planner_config("paper").resolved().execute == "best"
    assert get_task("construction", "flip").planner_config(num_samples=64).num_samples == 64
    with pytest.raises(ValueError, match="task"):
        get_task("construction", "dance")
    with pytest.raises(ValueError, match="profile"):
        get_task("construction", "flip").planner_config("fast")
