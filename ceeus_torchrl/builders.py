"""The library's objects built from the settings sections (:mod:`ceeus_torchrl.sections`):
world model, trainer, intrinsic reward and its trainer, planner."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch

from ceeus_torchrl.envs.factory import env_dims

if TYPE_CHECKING:
    from torchrl.envs import EnvBase

    from ceeus_torchrl.models import EnsembleTrainer, EnsembleWorldModel
    from ceeus_torchrl.planners import ICEMConfig, ICEMPlanner
    from ceeus_torchrl.rewards import EnsembleDisagreementReward, RNDReward, RNDTrainer
    from ceeus_torchrl.sections import (
        IntrinsicRewardSection,
        ModelSection,
        TrainSection,
    )


def make_world_model(section: ModelSection, env: EnvBase) -> EnsembleWorldModel:
    """The GNN ensemble, or the MLP baseline for the env's object count, of the model section."""
    from ceeus_torchrl.models import GNNEnsemble, MLPEnsemble

    kwargs = {k: v for k, v in dataclasses.asdict(section).items() if k not in ("name", "train")}
    if section.name == "gnn":
        return GNNEnsemble(**env_dims(env), **kwargs)
    num_objects = env.observation_spec["objects", "observation"].shape[-2]
    return MLPEnsemble(**env_dims(env), num_objects=num_objects, **kwargs)


def make_planner(config: ICEMConfig, env: EnvBase, model: EnsembleWorldModel, reward: torch.nn.Module,
                 *, seed: int, compile: bool, matmul_dtype: str) -> ICEMPlanner:
    """iCEM with ``config`` over the model env of ``env``'s specs and ``WorldModelWrapper(model, reward)``."""
    from torchrl.modules import WorldModelWrapper

    from ceeus_torchrl.envs import ObjectCentricModelEnv
    from ceeus_torchrl.planners import ICEMPlanner

    model_env = ObjectCentricModelEnv.from_env(env, WorldModelWrapper(model, reward))
    return ICEMPlanner(model_env, config, seed=seed, compile=compile, matmul_dtype=matmul_dtype)


def make_intrinsic_reward(section: IntrinsicRewardSection, model: EnsembleWorldModel,
                          env: EnvBase | None) -> EnsembleDisagreementReward | RNDReward:
    """The planner's intrinsic reward of ``section``: the ensemble's disagreement (its
    normalised units read the model's target normaliser scales), or a new RND module
    for the state of ``env`` (only read for RND), on the model's device."""
    from ceeus_torchrl.rewards import EnsembleDisagreementReward, RNDReward

    if section.name == "rnd":
        dims = env_dims(env)
        num_objects = env.observation_spec["objects", "observation"].shape[-2]
        device = next(model.parameters()).device
        return RNDReward(dims["agent_dim"], dims["object_dim"], num_objects,
                         **section.reward_kwargs()).to(device)
    # The model's output (delta) normalisers themselves, not their scale tensors: the
    # reward reads their current scales, also after a weight sync replaced the buffers
    # (TorchRL's first sync of a worker does).
    scales = ({"agent_scale": model.module.agent_delta_norm,
               "object_scale": model.module.object_delta_norm}
              if section.space == "normalized" else {})
    return EnsembleDisagreementReward(section.disagreement, section.space, **scales)


def make_rnd_trainer(section: IntrinsicRewardSection, reward: torch.nn.Module, *,
                     seed: int) -> RNDTrainer | None:
    """The RND module's trainer for ``intrinsic_reward=rnd`` (``None`` otherwise)."""
    from ceeus_torchrl.rewards import RNDTrainer

    if section.name != "rnd":
        return None
    return RNDTrainer(reward, **section.trainer_kwargs(), seed=seed)


def make_trainer(train: TrainSection, model: EnsembleWorldModel, *, seed: int) -> EnsembleTrainer:
    """The ensemble trainer with the model section's training settings."""
    from ceeus_torchrl.models import EnsembleTrainer

    kwargs = dataclasses.asdict(train)
    del kwargs["num_threads"]  # the recipe's threads while training, not the trainer's
    return EnsembleTrainer(model, **kwargs, seed=seed)
