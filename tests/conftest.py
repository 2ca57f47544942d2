from __future__ import annotations

import os

import pytest
import torch

# Headless rendering through Mesa's software EGL; set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _one_thread():
    """Small CPU tests run fastest and most repeatably on one thread."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
