"""Shared test set-up: the package first (it picks the headless MuJoCo GL backend, which
mujoco reads once, when torchrl first imports it)."""

from __future__ import annotations

import ceeus_torchrl  # noqa: F401
