"""Shared test set-up.

The package is imported first: it picks the headless MuJoCo GL backend, which
mujoco reads once, when torchrl first imports it. What several test modules
share (the recipe runners, configs, resume checks) is in ``tests/helpers.py``,
importable as ``helpers`` because pytest puts this folder on the path.
"""

from __future__ import annotations

import ceeus_torchrl  # noqa: F401
