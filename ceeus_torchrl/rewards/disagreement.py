"""Ensemble disagreement, the intrinsic reward of CEE-US free play.

At every imagined step the reward is the spread of the ensemble members'
predicted next states, summed over state dims and objects
(docs/method.md, "Intrinsic reward"). The default is the original code's: the unbiased standard
deviation over members, in raw (unnormalised) units. Static and goal features
are identical across members and contribute nothing, so only the agent and the
object dynamic states are read.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_OBS

Scale = torch.Tensor | nn.Module
"""A per-dim scale: a tensor, or a module with a ``scale`` tensor (a normaliser)."""

DISAGREEMENT_KINDS = ("std", "var")
"""Spread measures of the members' predictions."""
DISAGREEMENT_SPACES = ("raw", "normalized")
"""Units the spread is measured in."""


def _spread(x: torch.Tensor, dim: int, ddof: int, kind: str) -> torch.Tensor:
    """Std or variance over ``dim``, computed by hand (``torch.var`` is slow on CPU)."""
    members = x.shape[dim]
    if members - ddof < 1:
        raise ValueError(
            f"EnsembleDisagreementReward: {members} ensemble member(s) cannot give a "
            f"spread with ddof={ddof}"
        )
    # Shifted-data formula around member 0: exactly 0 when all members agree
    # (centring on the float mean leaves ~1e-7 residues that sqrt amplifies).
    shifted = x - x.narrow(dim, 0, 1)
    total = shifted.sum(dim)
    var = (shifted.square().sum(dim) - total.square() / members).clamp_min(0.0)
    var = var / (members - ddof)
    return var.sqrt() if kind == "std" else var


class _Disagreement(nn.Module):
    """Tensor-level disagreement: ``forward(agent, objects) -> reward [*B, 1]``."""

    def __init__(
        self,
        kind: str,
        ddof: int,
        agent_scale: Scale | None,
        object_scale: Scale | None,
        use_agent: bool,
        use_objects: bool,
    ) -> None:
        super().__init__()
        self.kind = kind
        self.ddof = ddof
        # Plain attributes, not buffers or submodules: a normaliser's ``scale``
        # buffer is updated in place during training, and a normaliser module
        # (read at every call) stays current even when its buffers are replaced;
        # either way it belongs to the world model, which moves and saves it.
        self.__dict__["agent_scale"] = agent_scale
        self.__dict__["object_scale"] = object_scale
        self.use_agent = use_agent
        self.use_objects = use_objects

    def _scaled(self, spread: torch.Tensor, scale: Scale | None) -> torch.Tensor:
        if scale is None:
            return spread
        if isinstance(scale, nn.Module):
            scale = scale.scale
        scale = scale.to(spread.dtype)
        return spread / (scale if self.kind == "std" else scale.square())

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        it = iter(tensors)
        total: torch.Tensor | None = None
        if self.use_agent:
            agent = next(it)  # [*B, E, d_agent]
            part = self._scaled(
                _spread(agent, -2, self.ddof, self.kind), self.agent_scale
            )
            total = part.sum(-1)
        if self.use_objects:
            objects = next(it)  # [*B, E, N, d_obj]
            part = self._scaled(
                _spread(objects, -3, self.ddof, self.kind), self.object_scale
            )
            part = part.sum((-1, -2))
            total = part if total is None else total + part
        assert total is not None
        return total.unsqueeze(-1)


class EnsembleDisagreementReward(TensorDictModule):
    """Intrinsic reward: spread of the ensemble's predicted next states.

    Reads the imagined (predicted next) state with the ensemble dim, agent
    ``[*B, E, d_agent]`` and objects ``[*B, E, N, d_obj]``, and writes
    ``"reward"`` ``[*B, 1]``:
    ``r = sum_d Spread_m[agent_d] + sum_i sum_d Spread_m[object_{i,d}]``.

    Args:
        disagreement: ``"std"`` (original, default) or ``"var"`` (Plan2Explore
            style) over the members.
        space: ``"raw"`` (original, default) or ``"normalized"``: divide each
            dim's spread by the world model's target-normaliser std (the
            variance by its square), so all dims weigh alike.
        agent_scale: per-dim scale ``[d_agent]`` for ``space="normalized"``:
            a tensor, or a module whose ``scale`` is read at every call, e.g.
            the transition model's ``agent_delta_norm`` (a
            :class:`~ceeus_torchrl.models.RunningNormalizer`). The module stays
            current even where a weight sync replaces its buffers (TorchRL's
            collectors do); a tensor only through in-place updates.
        object_scale: per-dim scale ``[d_obj]``, e.g. ``object_delta_norm``.
        ddof: delta degrees of freedom (1: unbiased, ``M - 1`` in the
            denominator, as the original).
        use_agent: include the agent dims (True, as the original).
        use_objects: include the object dims (True).
        agent_key: key of the agent state.
        objects_key: key of the object dynamic state.
        out_key: key of the reward.

    Raises:
        ValueError: on an unknown option, or ``space="normalized"`` without the
            scales of the dims in use.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> reward = EnsembleDisagreementReward()
        >>> td = TensorDict(
        ...     {"agent": {"observation": torch.zeros(3, 5, 10)},
        ...      "objects": {"observation": torch.zeros(3, 5, 4, 12)}},
        ...     batch_size=[3],
        ... )
        >>> reward(td)["reward"]
        tensor([[0.],
                [0.],
                [0.]])
    """

    def __init__(
        self,
        disagreement: Literal["std", "var"] = "std",
        space: Literal["raw", "normalized"] = "raw",
        *,
        agent_scale: Scale | None = None,
        object_scale: Scale | None = None,
        ddof: int = 1,
        use_agent: bool = True,
        use_objects: bool = True,
        agent_key=AGENT_OBS,
        objects_key=OBJECTS_OBS,
        out_key="reward",
    ) -> None:
        if disagreement not in DISAGREEMENT_KINDS:
            raise ValueError(
                f"EnsembleDisagreementReward: disagreement must be one of {DISAGREEMENT_KINDS}, "
                f"got {disagreement!r}"
            )
        if space not in DISAGREEMENT_SPACES:
            raise ValueError(
                f"EnsembleDisagreementReward: space must be one of {DISAGREEMENT_SPACES}, got {space!r}"
            )
        if not (use_agent or use_objects):
            raise ValueError(
                "EnsembleDisagreementReward: use_agent or use_objects must be True"
            )
        if ddof not in (0, 1):
            raise ValueError(
                f"EnsembleDisagreementReward: ddof must be 0 or 1, got {ddof}"
            )
        if space == "normalized":
            if use_agent and agent_scale is None:
                raise ValueError(
                    "EnsembleDisagreementReward: space='normalized' needs agent_scale "
                    "(the world model's agent target-normaliser std)"
                )
            if use_objects and object_scale is None:
                raise ValueError(
                    "EnsembleDisagreementReward: space='normalized' needs object_scale "
                    "(the world model's object target-normaliser std)"
                )
        else:
            agent_scale = object_scale = None
        module = _Disagreement(
            disagreement, ddof, agent_scale, object_scale, use_agent, use_objects
        )
        in_keys = ([agent_key] if use_agent else []) + (
            [objects_key] if use_objects else []
        )
        super().__init__(module, in_keys=in_keys, out_keys=[out_key])
        self.disagreement = disagreement
        self.space = space


__all__ = ["EnsembleDisagreementReward"]
