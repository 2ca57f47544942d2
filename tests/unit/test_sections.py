"""The settings sections' fixed choices: Enum types that Hydra checks, plain strings after."""

from __future__ import annotations

import dataclasses
import enum
import io

import pytest
import torch
from helpers import load_config
from omegaconf import OmegaConf
from omegaconf.errors import ValidationError

from ceeus_torchrl import runs
from ceeus_torchrl.sections import (
    CollectorSection,
    PlannerOptions,
    TrainSection,
    WandbSection,
)

TRAIN = {"lr": 1e-3, "weight_decay": 0.0, "batch_size": 8, "epochs": 1, "adam_eps": 1e-4}


def test_a_choice_built_in_python_is_checked_and_stored_as_its_string():
    options = PlannerOptions(matmul_dtype="bfloat16")
    assert type(options.matmul_dtype) is str and options.matmul_dtype == "bfloat16"
    with pytest.raises(ValueError, match=r"PlannerOptions.matmul_dtype must be one of "
                                         r"'float32', 'bfloat16', got 'fp8'"):
        PlannerOptions(matmul_dtype="fp8")
    with pytest.raises(ValueError, match="TrainSection.normalizer_mode"):
        TrainSection(**TRAIN, normalizer_mode="all")
    with pytest.raises(ValueError, match="WandbSection.mode"):
        WandbSection(mode="online!")


def test_hydra_checks_a_choice_by_itself_and_the_object_holds_plain_strings():
    node = OmegaConf.structured(CollectorSection)
    with pytest.raises(ValidationError, match=r"expected one of \[single, multisync, ray\]"):
        node.name = "threads"
    node.name, node.workers = "multisync", 2
    section = OmegaConf.to_object(node)
    assert type(section.name) is str and section.name == "multisync"
    # A checkpoint of the config loads with weights_only=True (no Enum objects in it).
    buffer = io.BytesIO()
    torch.save(runs.flat_config(dataclasses.asdict(section)), buffer)
    buffer.seek(0)
    assert torch.load(buffer, weights_only=True)["name"] == "multisync"


def _enum_values(node, path=""):
    if dataclasses.is_dataclass(node):
        for f in dataclasses.fields(node):
            yield from _enum_values(getattr(node, f.name), f"{path}{f.name}.")
    elif isinstance(node, (list, tuple)):
        for i, item in enumerate(node):
            yield from _enum_values(item, f"{path}{i}.")
    elif isinstance(node, enum.Enum):
        yield path.rstrip(".")


@pytest.mark.parametrize("recipe, overrides", [
    ("cee_us", ["env=playground"]), ("cee_us", ["env=robodesk", "intrinsic_reward=rnd"]),
    ("zero_shot", ["task=push", "checkpoint=x"]), ("evaluate", ["runs=[x]", "tasks=[push]"]),
    ("offline_rl", ["env=playground", "tasks=[reach_agent]", "datasets=[x]"]),
    ("analyse", ["checkpoints=[x]"]), ("plots", ["runs=[x]"]), ("heatmaps", ["checkpoints=[x]"]),
])
def test_every_recipe_config_holds_plain_strings_where_it_has_choices(recipe, overrides):
    """Every section with a Choice field stores strings: nothing of a config that a
    checkpoint saves needs an Enum class to load (``weights_only=True``)."""
    cfg = load_config(recipe, *overrides)
    assert list(_enum_values(cfg)) == []


def test_a_recipe_log_leaves_out_dm_controls_info_lines(caplog):
    """dm_control's absl INFO lines (MUJOCO_GL, the MuJoCo version) stay out; warnings stay."""
    import logging

    from absl import logging as absl_logging

    before = logging.getLogger("absl").level
    try:
        runs.quiet_library_loggers()
        with caplog.at_level(logging.INFO):
            absl_logging.info("MUJOCO_GL=egl, attempting to import specified OpenGL backend.")
            absl_logging.warning("a real problem")
        assert "MUJOCO_GL" not in caplog.text and "a real problem" in caplog.text
    finally:
        logging.getLogger("absl").setLevel(before)
