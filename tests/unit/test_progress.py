"""The free-play run's ETA, and the docstring examples of the recipes' own helpers
(``recipes/`` is not a package, so ``--doctest-modules`` does not reach them)."""

from __future__ import annotations

import doctest
import importlib
import math

import helpers  # noqa: F401  (it puts recipes/ on the path)
import pytest

from ceeus_torchrl import runs


@pytest.mark.parametrize("name", ["schemas.common", "schemas.free_play", "schemas.zero_shot", "schemas.evaluate", "schemas.analysis", "schemas.offline_rl"])
def test_recipe_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0


def test_eta_counts_the_training_that_grows_with_the_data():
    """25 epochs over all data so far: the last iterations train far longer than the first."""
    iterations, steps = 100, 2000
    eta = runs.EtaModel(steps, iterations, steps_per_fit=lambda n: 25 * math.ceil(n / 125))
    eta.add_collection(steps, 1000.0)  # 0.5 s per env step
    eta.add_training(25 * 16, 40.0)  # iteration 1: 400 gradient steps, 0.1 s each
    left = eta.remaining(steps, trained=1)
    collection = (iterations - 1) * steps * 0.5
    training = sum(25 * math.ceil((i + 1) * steps / 125) for i in range(1, iterations)) * 0.1
    assert left == pytest.approx(collection + training)
    # A constant-rate estimate (the first iteration's 1040 s, 99 times) misses most of it.
    assert left > 2.5 * 99 * 1040.0


def test_eta_uses_recent_rates_so_the_compile_time_fades():
    eta = runs.EtaModel(100, 10, steps_per_fit=lambda n: n, window=2)
    eta.add_collection(100, 40.0)  # the first round compiles the planner
    for _ in range(2):
        eta.add_collection(100, 10.0)
    eta.add_training(100, 60.0)  # the first phase compiles the training step
    eta.add_training(200, 20.0)
    assert eta.remaining(300, trained=3) == pytest.approx(700 * 0.1 + sum(
        (i + 1) * 100 for i in range(3, 10)) * 0.1)


def test_eta_before_training_is_timed_is_a_lower_bound():
    eta = runs.EtaModel(100, 2, steps_per_fit=lambda n: n)
    assert eta.remaining(0, trained=0) is None and eta.collection_remaining(0) is None
    eta.add_collection(50, 5.0)
    assert eta.remaining(50, trained=0) is None
    assert eta.collection_remaining(50) == pytest.approx(15.0)
    assert runs.format_seconds(eta.collection_remaining(50)) == "0:00:15"
