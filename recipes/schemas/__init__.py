"""The recipes' Hydra schemas, one module per recipe (``common`` holds what they share).

The recipes' Hydra configs: dataclasses checked by Hydra, defaults from the library.

Each recipe's config is a dataclass (:class:`FreePlayConfig`,
:class:`ZeroShotConfig`) stored in Hydra's ``ConfigStore``, so Hydra and
OmegaConf reject unknown keys and values of the wrong type themselves.
:func:`load`, at start-up, turns the composed config into the dataclasses,
whose ``__post_init__`` checks the ranges, and refuses the keys that
Hydra's ``+key=`` forces into a typed node. The group options that
the library fully determines are generated here from its registries, not
written as YAML: ``env`` (free play: the env's ``free_play`` task),
``model`` and ``model_preset`` (the architecture defaults and
``training_preset``), ``task`` (zero shot: one option per task). The YAML
files in ``config/`` hold only what differs from these defaults.
"""
