"""The task registry: one file per task, each declaring everything that defines it.

PLAYGROUND: ``free_play``, ``push`` and the offline-RL goal tasks
``reach_agent``, ``move_object``. CONSTRUCTION: ``free_play``, ``stack``,
``multitower``, ``pick_and_place``, ``throw``, ``flip`` and the goal tasks
``reach_ee``, ``move_block``. ROBODESK:
``free_play``, ``open_drawer``, ``open_slide``, ``push_green``,
``flat_block_off_table``. Envs, the task-reward
module, metrics and recipes all read from here. Every module of this package
is imported here, so a task file dropped into it is registered (and offered
by the recipes); a task defined elsewhere is registered when its module is
imported. See docs/library.md, "Add your own task".

Examples:
    >>> from ceeus_torchrl.tasks import get_task, task_names
    >>> sorted(task_names("construction"))
    ['flip', 'free_play', 'move_block', 'multitower', 'pick_and_place', 'reach_ee', 'stack', 'throw']
"""

from __future__ import annotations

import importlib
import pkgutil

from ceeus_torchrl.tasks.base import (
    Task,
    get_task,
    register_task,
    task_names,
    unregister_task,
)

# Importing a task file registers its task.
for _module in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    if _module not in ("base", "blocks", "desk", "goals"):
        importlib.import_module(f"{__name__}.{_module}")

__all__ = ["Task", "get_task", "register_task", "task_names", "unregister_task"]
