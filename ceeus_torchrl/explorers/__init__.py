"""Scripted explorers: noisy hand-written controllers that collect object interactions.

``policy=scripted`` in ``recipes/cee_us.py`` collects free-play data with the
env's explorer instead of planning; a world model trained on those data is a
model of scripted data, not of curious free play (docs/results.md).
"""

from __future__ import annotations

from ceeus_torchrl.explorers.base import ScriptedExplorer
from ceeus_torchrl.explorers.construction import ConstructionHandler
from ceeus_torchrl.explorers.playground import PlaygroundPusher
from ceeus_torchrl.explorers.robodesk import DESK_SKILLS, DeskExplorer

SCRIPTED_EXPLORERS: dict[str, type[ScriptedExplorer]] = {
    "playground": PlaygroundPusher,
    "construction": ConstructionHandler,
    "robodesk": DeskExplorer,
}
"""The scripted explorer of each env name."""


def make_scripted_explorer(env: str, **kwargs) -> ScriptedExplorer:
    """The scripted explorer of ``env``; a ``ValueError`` names the envs that have one."""
    if env not in SCRIPTED_EXPLORERS:
        raise ValueError(f"no scripted explorer for env {env!r}; envs with one: "
                         f"{', '.join(SCRIPTED_EXPLORERS)}")
    return SCRIPTED_EXPLORERS[env](**kwargs)


__all__ = ["DESK_SKILLS", "SCRIPTED_EXPLORERS", "ConstructionHandler", "DeskExplorer", "PlaygroundPusher", "ScriptedExplorer",
           "make_scripted_explorer"]
