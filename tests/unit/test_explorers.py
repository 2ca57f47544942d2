"""Scripted explorers (``ceeus_torchrl.explorers``) and ``policy=scripted`` free play.

Each explorer must make the robot interact with objects far more often than
random actions do, be seeded by torch's generator, keep one episode state per
env of a batch, and run through the free-play loop with an exact resume.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torchrl.collectors import RandomPolicy
from torchrl.envs import InitTracker, TransformedEnv

from ceeus_torchrl import runs
from ceeus_torchrl.envs import ConstructionEnv, PlaygroundEnv, RoboDeskEnv
from ceeus_torchrl.explorers import (
    SCRIPTED_EXPLORERS,
    ConstructionHandler,
    DeskExplorer,
    PlaygroundPusher,
    make_scripted_explorer,
)
from ceeus_torchrl.metrics import (
    construction_interaction_metrics,
    playground_interaction_metrics,
    robodesk_interaction_metrics,
)

ROOT = Path(__file__).resolve().parents[2]

# env, explorer, episode length, episodes, the interaction metric, the least it must reach
# (random actions reach 0.17, 0.0 and 0.15 of these in the same episodes).
CASES = {
    "playground": (lambda: PlaygroundEnv(seed=0), PlaygroundPusher, 200, 2,
                   playground_interaction_metrics, "rel_one_object_time", 0.3),
    "construction": (lambda: ConstructionEnv(num_blocks=4, seed=0), ConstructionHandler, 100, 3,
                     construction_interaction_metrics, "rel_air_time", 0.1),
    "robodesk": (lambda: RoboDeskEnv(seed=0), DeskExplorer, 200, 2,
                 robodesk_interaction_metrics, "rel_any_entity_time", 0.35),
}


def _episodes(env, policy, length: int, episodes: int):
    torch.manual_seed(1)
    return torch.cat([env.rollout(length, policy, break_when_any_done=False)
                      for _ in range(episodes)])


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_explorer_interacts_far_more_than_random_actions(name: str):
    make_env, explorer, length, episodes, metrics, key, least = CASES[name]
    env = TransformedEnv(make_env(), InitTracker())
    scripted = metrics(_episodes(env, explorer(), length, episodes))[key]
    random = metrics(_episodes(env, RandomPolicy(env.full_action_spec), length, episodes))[key]
    env.close()
    assert scripted >= least and scripted >= 2 * random, (scripted, random)


def test_construction_explorer_lifts_blocks_into_the_air():
    env = TransformedEnv(ConstructionEnv(num_blocks=3, seed=2), InitTracker())
    td = _episodes(env, ConstructionHandler(skill_probs=(1.0, 0.0, 0.0)), 100, 2)
    z = td["next", "objects", "observation"][..., 2]
    assert (z - z[0].min()).max() > 0.05  # some block 5 cm above the table


def test_an_episode_is_fixed_by_the_seed_and_its_first_observation():
    env = TransformedEnv(PlaygroundEnv(seed=0), InitTracker())
    a = env.rollout(30, PlaygroundPusher(seed=4))["action"]
    torch.manual_seed(123)  # torch's generator plays no part
    env.set_seed(0)
    b = env.rollout(30, PlaygroundPusher(seed=4))["action"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    env.set_seed(0)
    assert not torch.equal(a, env.rollout(30, PlaygroundPusher(seed=5))["action"])
    # The same explorer restarts its plan with each episode ("is_init"): a second
    # episode from the same reset plays the same actions as the first.
    explorer = PlaygroundPusher(seed=4)
    for _ in range(2):
        env.set_seed(0)
        torch.testing.assert_close(env.rollout(30, explorer)["action"], a, rtol=0, atol=0)


def test_a_batch_keeps_one_episode_state_per_env():
    from torchrl.envs import SerialEnv

    env = TransformedEnv(SerialEnv(2, lambda: PlaygroundEnv(seed=0)), InitTracker())
    env.set_seed(3)  # the two envs get different seeds, so different resets
    explorer = PlaygroundPusher()
    td = env.rollout(5, explorer)
    assert td["action"].shape == (2, 5, 2) and len(explorer._states) == 2
    assert not torch.equal(td["action"][0], td["action"][1])  # each env its own draws


def test_unknown_env_names_the_envs_with_an_explorer():
    assert set(SCRIPTED_EXPLORERS) == {"playground", "construction", "robodesk"}
    with pytest.raises(ValueError, match="envs with one: playground, construction, robodesk"):
        make_scripted_explorer("moon")
    with pytest.raises(ValueError, match="skills"):
        DeskExplorer(skills={"dance": 1.0})


@pytest.mark.slow
def test_scripted_free_play_stopped_mid_episode_resumes_exactly(tmp_path, monkeypatch):
    from helpers import assert_same_run, run_in_process, sigint_on_call

    full = tmp_path / "full"
    assert run_in_process(full, "policy=scripted") is None
    run_dir = tmp_path / "run"
    with monkeypatch.context() as patch:
        sigint_on_call(patch, runs.RunProgress, "step", 45)  # iteration 2, mid-episode
        run_in_process(run_dir, "policy=scripted")
    assert run_in_process(run_dir, "policy=scripted") is None
    assert_same_run(full, run_dir)


def test_each_explorer_setting_changes_what_it_does():
    env = TransformedEnv(PlaygroundEnv(seed=0), InitTracker())
    quiet = env.rollout(10, PlaygroundPusher(noise_std=0.0))["action"]
    env.set_seed(0)
    noisy = env.rollout(10, PlaygroundPusher(noise_std=0.3))["action"]
    assert not torch.equal(quiet, noisy)
    wanderer = PlaygroundPusher(wander_prob=1.0)
    env.set_seed(0)
    env.rollout(2, wanderer)
    assert wanderer._states[0]["phase"] == "wander"
    # CONSTRUCTION: only the knock skill (4 legs, fingers closed from the start).
    knocker = ConstructionHandler(skill_probs=(0.0, 1.0, 0.0))
    cenv = TransformedEnv(ConstructionEnv(num_blocks=2, seed=0), InitTracker())
    cenv.rollout(1, knocker)
    assert len(knocker._states[0]["plan"]) == 4 and knocker._states[0]["plan"][0].fingers == -1.0
    # ROBODESK: only button presses (3 legs).
    presser = DeskExplorer(skills={"press_button": 1.0})
    denv = TransformedEnv(RoboDeskEnv(seed=0), InitTracker())
    denv.rollout(1, presser)
    assert len(presser._states[0]["plan"]) == 3
