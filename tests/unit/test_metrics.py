"""Tests of the interaction metrics, episode scores and model evaluation data."""

from __future__ import annotations

import functools
import math

import pytest
import torch
from tensordict import TensorDict

from ceeus_torchrl.metrics import (
    construction_interaction_metrics,
    episode_score,
    interaction_metrics,
    playground_interaction_metrics,
    score_is_final,
)
from ceeus_torchrl.tasks import get_task


def _transitions(objects, next_objects, agent=None):
    batch = objects.shape[:-2]
    data = {
        ("objects", "observation"): objects,
        ("next", "objects", "observation"): next_objects,
    }
    if agent is not None:
        data[("agent", "observation")] = agent
    return TensorDict(data, batch)


def test_playground_counts_moved_objects():
    """PLAYGROUND interaction time counts steps by the number of objects moved (not velocities)."""
    objects = torch.zeros(4, 4, 6)
    nxt = objects.clone()
    nxt[1, 0, 0] = 0.01  # one object moves in x
    nxt[2, :2, 2] = 0.01  # two rotate
    nxt[3, :3, 1] = 0.01  # three move in y
    nxt[0, :, 3:] = 5.0  # velocities alone do not count as moving
    agent = torch.zeros(4, 4)
    m = playground_interaction_metrics(_transitions(objects, nxt, agent))
    assert m["rel_one_object_time"] == pytest.approx(0.25)
    assert m["rel_two_objects_time"] == pytest.approx(0.25)
    assert m["rel_more_than_two_objects_time"] == pytest.approx(0.25)
    assert m["rel_wall_time"] == 0.0


def test_playground_move_threshold_is_strict():
    """An object moves only when it is displaced by more than 1e-3."""
    objects = torch.zeros(2, 1, 6)
    nxt = objects.clone()
    nxt[0, 0, 0] = 0.5e-3
    nxt[1, 0, 0] = 2e-3
    m = playground_interaction_metrics(_transitions(objects, nxt, torch.zeros(2, 4)))
    assert m["rel_one_object_time"] == pytest.approx(0.5)


def test_playground_wall_check_position_vs_original():
    """Wall time checks the original's velocity bug too by default (D18), or the position only."""
    agent = torch.zeros(3, 4)
    agent[0, 0] = 1.82  # at a wall
    agent[1, 3] = -1.79  # only a velocity near 1.8: the original's bug counts it
    objects = torch.zeros(3, 2, 6)
    data = _transitions(objects, objects.clone(), agent)
    position = playground_interaction_metrics(data, wall_check="position")
    assert position["rel_wall_time"] == pytest.approx(1 / 3)
    original = playground_interaction_metrics(data, wall_check="original")
    assert original["rel_wall_time"] == pytest.approx(2 / 3)
    assert playground_interaction_metrics(data) == original  # the default: the published one
    # The free play's metrics pass the switch on.
    assert interaction_metrics("playground", None, data) == original
    assert interaction_metrics("playground", None, data, wall_check="position") == position
    with pytest.raises(ValueError, match="wall_check"):
        playground_interaction_metrics(data, wall_check="velocity")


def test_construction_metrics():
    """CONSTRUCTION pushed, lifted and flipped times, with angle wrap not counted as a flip."""
    h = 0.4245
    objects = torch.zeros(5, 3, 12)
    objects[..., 2] = h
    nxt = objects.clone()
    nxt[0, 0, 0] += 0.01  # one block pushed
    nxt[1, :2, 1] += 0.01  # two blocks pushed
    nxt[2, 0, 2] = h + 0.05  # lifted (also moved)
    nxt[3, 1, 3] = math.pi / 2  # flipped, spinning at the step's start (the original's test)
    objects[3, 1, 9] = 0.05
    nxt[4, 2, 4] = 2 * math.pi - 0.1  # angle wrap, no spin: not a flip
    nxt[4, 2, 10] = 0.05  # spinning only after the step: not a flip either
    m = construction_interaction_metrics(_transitions(objects, nxt))
    assert m["rel_one_object_time"] == pytest.approx(2 / 5)
    assert m["rel_two_or_more_objects_time"] == pytest.approx(1 / 5)
    assert m["rel_air_time"] == pytest.approx(1 / 5)
    assert m["rel_obj_flip_time"] == pytest.approx(1 / 5)


def test_metrics_accept_time_batched_data():
    """Metrics accept [envs, time, ...] batches."""
    objects = torch.zeros(2, 3, 4, 6)  # [envs, time, N, d]
    nxt = objects.clone()
    nxt[0, 0, 0, 0] = 1.0
    m = playground_interaction_metrics(_transitions(objects, nxt, torch.zeros(2, 3, 4)))
    assert m["rel_one_object_time"] == pytest.approx(1 / 6)


def test_episode_scores():
    """final, sustained (more than stable_steps) and max episode scores."""
    placed_late = torch.tensor([0.0] * 4 + [0.5] * 2 + [1.0] * 6)
    flicker = torch.tensor([1.0, 0.5] * 6)
    consecutive = functools.partial(episode_score, counting="consecutive")
    assert episode_score(placed_late, "sustained").item() == 1.0
    assert consecutive(placed_late, "sustained").item() == 1.0
    # All solved on 6 steps in all, never two in a row: the original counts it.
    assert episode_score(flicker, "sustained").item() == 1.0
    assert consecutive(flicker, "sustained").item() == 0.5
    assert episode_score(flicker, "final").item() == 0.5
    assert episode_score(flicker, "max").item() == 1.0
    batch = torch.stack([placed_late, flicker]).unsqueeze(-1)  # [2, T, 1]
    assert consecutive(batch, "sustained").tolist() == [1.0, 0.5]
    assert episode_score(batch, "sustained").tolist() == [1.0, 1.0]
    # exactly 5 steps at a value is not "more than 5"
    five = torch.tensor([0.0] + [1.0] * 5)
    assert episode_score(five, "sustained").item() == 0.0
    assert consecutive(five, "sustained").item() == 0.0
    assert episode_score(torch.cat([five, torch.zeros(1)]), "final").item() == 0.0
    with pytest.raises(ValueError, match="unknown scoring"):
        episode_score(flicker, "best")
    with pytest.raises(ValueError, match="unknown counting"):
        episode_score(flicker, "sustained", counting="mostly")


def test_pick_and_place_counts_the_largest_exact_count_that_occurs_often_enough():
    """The original: the largest exact solved count on more than 5 steps in all."""
    consecutive = functools.partial(episode_score, counting="consecutive")
    # Half solved on 3 steps, three quarters on 4: at least half held 7 steps in a row,
    # but no exact count other than 0 occurs on more than 5 steps.
    climbing = torch.tensor([0.5] * 3 + [0.75] * 4 + [0.0] * 10)
    assert episode_score(climbing, "sustained").item() == 0.0
    assert consecutive(climbing, "sustained").item() == 0.5
    # Flickering between a half and a quarter, 6 steps each.
    alternating = torch.tensor([0.5, 0.25] * 6)
    assert episode_score(alternating, "sustained").item() == 0.5
    assert consecutive(alternating, "sustained").item() == 0.25
    assert episode_score(alternating, "sustained", stable_steps=6).item() == 0.0


def test_stacking_counts_steps_with_the_tower_complete_now_and_a_step_before():
    """The original: more than 5 steps whose tower is complete and was complete the step before."""
    consecutive = functools.partial(episode_score, counting="consecutive")
    one_step_flicker = torch.tensor([1.0, 0.0] * 10)  # never complete twice in a row
    assert episode_score(one_step_flicker, "tower").item() == 0.0
    pairs = torch.tensor([1.0, 1.0, 0.0] * 6)  # 6 held pairs in all, never 3 in a row
    assert episode_score(pairs, "tower").item() == 1.0
    assert consecutive(pairs, "tower").item() == 0.0
    assert episode_score(pairs[:-3], "tower").item() == 0.0  # 5 pairs: not more than 5
    standing = torch.tensor([0.0] + [1.0] * 6)  # complete 6 steps in a row: 5 held pairs
    assert episode_score(standing, "tower").item() == 0.0
    assert consecutive(standing, "tower").item() == 1.0
    assert episode_score(torch.cat([standing, torch.ones(1)]), "tower").item() == 1.0
    # A partial tower (half the blocks) never counts.
    assert episode_score(torch.full((20,), 0.5), "tower").item() == 0.0
    assert score_is_final(pairs, "tower") and not score_is_final(pairs[:-3], "tower")


@pytest.mark.parametrize(
    ("env", "task", "scoring"),
    [
        ("playground", "push", "final"),
        ("construction", "throw", "final"),
        ("construction", "flip", "final"),
        ("construction", "pick_and_place", "sustained"),
        ("construction", "stack", "tower"),
        ("construction", "multitower", "tower"),
    ],
)
def test_task_scoring_scores_episodes(env, task, scoring):
    """Each task's registry scoring is the original's rule, and episode_score applies it."""
    assert get_task(env, task).scoring == scoring
    # half held for 6 steps, all solved for one step, a quarter at the end
    episode = torch.tensor([0.0] + [0.5] * 6 + [1.0, 0.25])
    expected = {"final": 0.25, "sustained": 0.5, "tower": 0.0, "max": 1.0}[scoring]
    score = episode_score(episode, get_task(env, task).scoring)
    assert score.item() == expected


if __name__ == "__main__":
    pytest.main([__file__])


def test_directed_random_policy_moves_objects_more_than_random_actions():
    """The directed random policy interacts with objects far more than random actions."""
    from ceeus_torchrl.envs import PlaygroundEnv
    from ceeus_torchrl.metrics import directed_random_episodes

    directed = directed_random_episodes(2, seed=10)
    env = PlaygroundEnv(seed=10)
    torch.manual_seed(0)
    random = torch.stack([env.rollout(200, break_when_any_done=False) for _ in range(2)])
    moved = {"directed": _any_object_moved(directed), "random": _any_object_moved(random)}
    assert moved["directed"] > 2 * moved["random"]
    assert moved["directed"] > 0.05


def _any_object_moved(data) -> float:
    """Fraction of steps on which some object moved (the interaction threshold)."""
    delta = (data["next", "objects", "observation"] - data["objects", "observation"])[..., :3]
    return (delta.abs() > 1e-3).any(-1).any(-1).float().mean().item()


def test_multistep_error_of_a_no_change_model_equals_the_baseline():
    """A zero-delta model's multistep error equals the no-change baseline."""
    from ceeus_torchrl.metrics import (
        directed_random_episodes,
        multistep_prediction_error,
    )
    from ceeus_torchrl.models import GNNEnsemble

    data = directed_random_episodes(1, seed=3, max_episode_steps=20)
    model = GNNEnsemble(agent_dim=4, object_dim=6, action_dim=2, static_dim=3, hidden=8)
    with torch.no_grad():
        for p in model.module.parameters():
            p.zero_()  # zero deltas: the model predicts "no change"
    errors = multistep_prediction_error(model, data, horizon=10)
    assert errors.windows == 2
    for part in ("agent", "objects", "all"):
        assert errors.cumulative[part] == pytest.approx(errors.baseline_cumulative[part], rel=1e-5)
    assert errors.baseline_cumulative["agent"] > 0
