from __future__ import annotations

import ctypes.util
import os

import pytest
import torch

# Headless rendering through (Mesa's software) EGL, set before mujoco is imported.
# mujoco imports the named GL backend at import time, so without libEGL rendering
# is disabled and the render tests skip instead of every test failing to import.
os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "disable")


@pytest.fixture(autouse=True)
def _one_thread():
    """Small CPU tests (and the docstring examples) run fastest and most repeatably on one thread."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
