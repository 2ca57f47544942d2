"""Shared machinery of the ensemble transition models (normalisers, layouts, deltas).

:class:`EnsembleDynamicsNet` is the base of the tensor-level nets and
:class:`EnsembleWorldModel` the base of their TensorDict wrappers.
"""

from __future__ import annotations

import abc
import inspect
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, ClassVar, TypeVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import ReplayBuffer

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC
from ceeus_torchrl.models.normalizer import RunningNormalizer
from ceeus_torchrl.models.presets import ENV_DIMS, training_preset

__all__ = ["EnsembleDynamicsNet", "EnsembleWorldModel", "transition_in_keys"]

_Model = TypeVar("_Model", bound="EnsembleWorldModel")


def transition_in_keys(static_dim: int) -> list:
    """The ``in_keys`` of a transition model (docs/library.md, "Conventions") (static only when present).

    Args:
        static_dim: static object feature size (0 for none).

    Returns:
        The agent and object observation keys, the static key when
        ``static_dim > 0``, and the action key.

    Examples:
        >>> transition_in_keys(0)
        [('agent', 'observation'), ('objects', 'observation'), 'action']
    """
    keys: list = [AGENT_OBS, OBJECTS_OBS]
    if static_dim > 0:
        keys.append(OBJECTS_STATIC)
    keys.append(ACTION)
    return keys


class EnsembleDynamicsNet(nn.Module, abc.ABC):
    """Base of the tensor-level transition nets: raw state in, raw next state out.

    Holds the six normalisers (agent, object-dynamic and object-static
    inputs, action, agent-delta and object-delta targets; the object ones
    pooled over objects, see docs/method.md, "Normalisation and delta targets") and the layout handling.
    Subclasses set :attr:`kind` (their preset name, see
    :func:`~ceeus_torchrl.models.training_preset`) and implement
    :meth:`_core`, which maps normalised member-first inputs to normalised
    deltas.

    ``forward(agent, objects, [static,] action)`` takes the
    imagination layout: agent ``[*B, E, d_agent]``, objects ``[*B, E, N, d_obj]``,
    static ``[*B, E, N, d_static]`` or ``[*B, N, d_static]`` (only when
    ``static_dim > 0``), action ``[*B, A]`` (shared by all members) or
    ``[*B, E, A]`` (per member). It returns the predicted next agent and
    object states in the same layout.

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.models import GNNEnsembleNet
        >>> net = GNNEnsembleNet(agent_dim=4, object_dim=6, action_dim=2, hidden=8)
        >>> isinstance(net, EnsembleDynamicsNet), net.kind
        (True, 'gnn')
        >>> g, x = net(torch.zeros(3, 5, 4), torch.zeros(3, 5, 2, 6), torch.zeros(3, 2))
        >>> g.shape, x.shape
        (torch.Size([3, 5, 4]), torch.Size([3, 5, 2, 6]))
    """

    kind: ClassVar[str]
    """Model kind of the presets: ``"gnn"`` or ``"mlp"``."""

    def __init__(
        self,
        agent_dim: int,
        object_dim: int,
        action_dim: int,
        static_dim: int,
        ensemble_size: int,
        *,
        normalizer_count_init: int = 0,
        normalizer_ddof: int = 0,
    ) -> None:
        super().__init__()
        for name, value in (
            ("agent_dim", agent_dim),
            ("object_dim", object_dim),
            ("action_dim", action_dim),
            ("ensemble_size", ensemble_size),
        ):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if static_dim < 0:
            raise ValueError(f"static_dim must be >= 0, got {static_dim}")
        self.agent_dim = int(agent_dim)
        self.object_dim = int(object_dim)
        self.action_dim = int(action_dim)
        self.static_dim = int(static_dim)
        self.ensemble_size = int(ensemble_size)
        kw = {"count_init": normalizer_count_init, "ddof": normalizer_ddof}
        self.agent_norm = RunningNormalizer(agent_dim, **kw)
        self.object_norm = RunningNormalizer(object_dim, **kw)
        self.static_norm = RunningNormalizer(static_dim, **kw) if static_dim else None
        self.action_norm = RunningNormalizer(action_dim, **kw)
        self.agent_delta_norm = RunningNormalizer(agent_dim, **kw)
        self.object_delta_norm = RunningNormalizer(object_dim, **kw)
        self.config: dict[str, Any] = {}

    # ----------------------------------------------------------- normalisers
    # The training API: update_normalizers, then predict_normalized_deltas vs
    # normalized_targets (ceeus_torchrl.models.member_losses puts them together).
    def normalizers(self) -> dict[str, RunningNormalizer]:
        """The normalisers by name (``static`` only when ``static_dim > 0``).

        Examples:
            >>> from ceeus_torchrl.models import GNNEnsembleNet
            >>> sorted(GNNEnsembleNet(4, 6, 2, hidden=8).normalizers())
            ['action', 'agent', 'agent_delta', 'objects', 'objects_delta']
        """
        out = {
            "agent": self.agent_norm,
            "objects": self.object_norm,
            "action": self.action_norm,
            "agent_delta": self.agent_delta_norm,
            "objects_delta": self.object_delta_norm,
        }
        if self.static_norm is not None:
            out["static"] = self.static_norm
        return out

    @torch.no_grad()
    def update_normalizers(
        self,
        agent: torch.Tensor,
        objects: torch.Tensor,
        static: torch.Tensor | None,
        action: torch.Tensor,
        next_agent: torch.Tensor,
        next_objects: torch.Tensor,
    ) -> None:
        """Merge a chunk of real transitions (any leading dims) into all normalisers.

        Exact running statistics (:class:`RunningNormalizer`): merging the data
        in chunks gives the statistics of all of it at once. The object
        normalisers pool over objects. The TensorDict-level entry point is
        :meth:`EnsembleWorldModel.update_normalizers`.

        Args:
            agent: ``[..., d_agent]``.
            objects: ``[..., N, d_obj]``.
            static: ``[..., N, d_static]``; ``None`` without static features.
            action: ``[..., d_action]``.
            next_agent: the successor agent state, shaped as ``agent``.
            next_objects: the successor object state, shaped as ``objects``.

        Examples:
            >>> import torch
            >>> from ceeus_torchrl.models import GNNEnsembleNet
            >>> net = GNNEnsembleNet(agent_dim=2, object_dim=3, action_dim=2, hidden=8)
            >>> g, x = torch.randn(100, 2), torch.randn(100, 4, 3)
            >>> net.update_normalizers(g, x, None, torch.rand(100, 2), g + 1, x)
            >>> net.agent_delta_norm.loc, int(net.object_norm.count)
            (tensor([1., 1.]), 400)
        """
        self.agent_norm.update(agent)
        self.object_norm.update(objects)
        if self.static_norm is not None:
            if static is None:
                raise ValueError("static_dim > 0 but no static features were given")
            self.static_norm.update(static)
        self.action_norm.update(action)
        self.agent_delta_norm.update(next_agent - agent)
        self.object_delta_norm.update(next_objects - objects)

    def reset_normalizers(self) -> None:
        """Forget all normaliser statistics (before recomputing them on a whole buffer)."""
        for norm in self.normalizers().values():
            norm.reset()

    def normalized_targets(
        self,
        agent: torch.Tensor,
        objects: torch.Tensor,
        next_agent: torch.Tensor,
        next_objects: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised delta targets of real transitions (any leading dims).

        Args:
            agent: ``[..., d_agent]``.
            objects: ``[..., N, d_obj]``.
            next_agent: the successor agent state, shaped as ``agent``.
            next_objects: the successor object state, shaped as ``objects``.

        Returns:
            ``(next_agent - agent, next_objects - objects)``, each normalised by
            its delta normaliser.

        Examples:
            >>> import torch
            >>> from ceeus_torchrl.models import GNNEnsembleNet
            >>> net = GNNEnsembleNet(agent_dim=2, object_dim=3, action_dim=2, hidden=8)
            >>> tg, tx = net.normalized_targets(torch.zeros(5, 2), torch.zeros(5, 4, 3),
            ...                                 torch.ones(5, 2), torch.ones(5, 4, 3))
            >>> tg[0], tx.shape
            (tensor([1., 1.]), torch.Size([5, 4, 3]))
        """
        return (
            self.agent_delta_norm.normalize(next_agent - agent),
            self.object_delta_norm.normalize(next_objects - objects),
        )

    # --------------------------------------------------------------- forward
    @abc.abstractmethod
    def _core(
        self,
        g: torch.Tensor,
        x: torch.Tensor,
        s: torch.Tensor | None,
        a: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised member-first inputs -> normalised deltas.

        Args:
            g: agent ``[E, M, d_agent]``.
            x: object dynamic state ``[E, M, N, d_obj]``.
            s: static features ``[E, M, N, d_static]`` or ``None``.
            a: action ``[E, M, A]``.
        """

    def _check_num_objects(self, num_objects: int) -> None:
        """Hook for models with a fixed object count."""

    def predict_normalized_deltas(
        self,
        agent: torch.Tensor,
        objects: torch.Tensor,
        static: torch.Tensor | None,
        action: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw member-first inputs ``[E, M, ...]`` -> normalised delta predictions.

        This is the training entry point (targets from :meth:`normalized_targets`;
        the loss is :func:`~ceeus_torchrl.models.member_losses`). Unlike
        :meth:`forward` every input is member-first, the action included.

        Args:
            agent: ``[E, M, d_agent]``.
            objects: ``[E, M, N, d_obj]``.
            static: ``[E, M, N, d_static]``; ``None`` without static features.
            action: ``[E, M, d_action]``.

        Returns:
            The normalised agent and object deltas ``[E, M, d_agent]``,
            ``[E, M, N, d_obj]``.

        Examples:
            >>> import torch
            >>> from ceeus_torchrl.models import GNNEnsembleNet
            >>> net = GNNEnsembleNet(agent_dim=2, object_dim=3, action_dim=2, hidden=8)
            >>> dg, dx = net.predict_normalized_deltas(
            ...     torch.zeros(5, 7, 2), torch.zeros(5, 7, 4, 3), None, torch.zeros(5, 7, 2))
            >>> dg.shape, dx.shape
            (torch.Size([5, 7, 2]), torch.Size([5, 7, 4, 3]))
        """
        self._check_num_objects(objects.shape[-2])
        g = self.agent_norm.normalize(agent)
        x = self.object_norm.normalize(objects)
        s = None if self.static_norm is None else self.static_norm.normalize(static)
        a = self.action_norm.normalize(action)
        return self._core(g, x, s, a)

    def forward(
        self, agent: torch.Tensor, objects: torch.Tensor, *rest: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict the next agent and object state (imagination layout, see class doc)."""
        want = 2 if self.static_dim else 1
        if len(rest) != want:
            names = (
                "(agent, objects, static, action)"
                if self.static_dim
                else "(agent, objects, action)"
            )
            raise ValueError(
                f"{type(self).__name__} expects {names}, got {2 + len(rest)} tensors"
            )
        static = rest[0] if self.static_dim else None
        action = rest[-1]
        e, da, do = self.ensemble_size, self.agent_dim, self.object_dim
        if agent.dim() < 2 or agent.shape[-2] != e or agent.shape[-1] != da:
            raise ValueError(
                f"agent must be [*B, E={e}, {da}], got shape {tuple(agent.shape)}"
            )
        batch = agent.shape[:-2]
        nb = len(batch)
        if (
            objects.dim() != nb + 3
            or objects.shape[: nb + 1] != agent.shape[:-1]
            or objects.shape[-1] != do
        ):
            raise ValueError(
                f"objects must be [*B, E, N, {do}] with *B, E = {tuple(agent.shape[:-1])}, "
                f"got shape {tuple(objects.shape)}"
            )
        n = objects.shape[-2]
        g = agent.movedim(-2, 0).reshape(e, -1, da)
        m = g.shape[1]
        x = objects.movedim(-3, 0).reshape(e, m, n, do)
        s = None
        if static is not None:
            if static.dim() == objects.dim():
                s = static.movedim(-3, 0).reshape(e, m, n, self.static_dim)
            elif static.dim() == objects.dim() - 1:
                s = static.reshape(1, m, n, self.static_dim).expand(
                    e, m, n, self.static_dim
                )
            else:
                raise ValueError(
                    f"static must be [*B, E, N, {self.static_dim}] or [*B, N, {self.static_dim}], "
                    f"got shape {tuple(static.shape)}"
                )
        if action.shape[-1] != self.action_dim:
            raise ValueError(
                f"action must end in {self.action_dim}, got shape {tuple(action.shape)}"
            )
        if action.dim() == agent.dim() - 1:
            if action.shape[:-1] != batch:
                raise ValueError(
                    f"shared action must be [*B={tuple(batch)}, A], got {tuple(action.shape)}"
                )
            a = action.reshape(1, m, self.action_dim).expand(e, m, self.action_dim)
        elif action.dim() == agent.dim():
            if action.shape[:-1] != agent.shape[:-1]:
                raise ValueError(
                    f"per-member action must be [*B, E, A], got {tuple(action.shape)}"
                )
            a = action.movedim(-2, 0).reshape(e, m, self.action_dim)
        else:
            raise ValueError(
                f"action must be [*B, A] or [*B, E, A] for agent {tuple(agent.shape)}, "
                f"got {tuple(action.shape)}"
            )
        dg, dx = self.predict_normalized_deltas(g, x, s, a)
        next_g = g + self.agent_delta_norm.denormalize(dg)
        next_x = x + self.object_delta_norm.denormalize(dx)
        return (
            next_g.view(e, *batch, da).movedim(0, -2),
            next_x.view(e, *batch, n, do).movedim(0, -3),
        )


class _NetSignature:
    """``__signature__`` of a wrapper class: its net's constructor signature.

    :class:`EnsembleWorldModel` forwards ``*args, **kwargs`` to the net, so
    without this ``help()`` and ``inspect.signature`` would show only those.
    Instances get an ``AttributeError``: their call signature is the module's.
    """

    def __get__(self, obj: object, owner: type) -> inspect.Signature:
        net_class = getattr(owner, "net_class", None)
        if obj is not None or net_class is None:
            raise AttributeError("__signature__")
        return inspect.signature(net_class)


class EnsembleWorldModel(TensorDictModule):
    """Base of the TensorDict wrappers of the transition nets.

    A subclass names its :class:`EnsembleDynamicsNet` in :attr:`net_class`.
    The constructor takes the net's arguments (the class's signature is the
    net's), builds the net (:attr:`module`) and wraps it with the
    keys: it reads :func:`transition_in_keys` and writes the predicted next
    agent and object states over ``("agent", "observation")`` and
    ``("objects", "observation")``.

    Training: :meth:`update_normalizers` with the real transitions, then
    :class:`~ceeus_torchrl.models.EnsembleDeltaLoss` on member-first batches
    (:func:`~ceeus_torchrl.models.ensemble_batch`) in any TorchRL loop, or
    :class:`~ceeus_torchrl.models.EnsembleTrainer`, which does both.

    Examples:
        >>> import inspect
        >>> from ceeus_torchrl.models import GNNEnsemble
        >>> issubclass(GNNEnsemble, EnsembleWorldModel)
        True
        >>> list(inspect.signature(GNNEnsemble).parameters)[:3]
        ['agent_dim', 'object_dim', 'action_dim']
        >>> model = GNNEnsemble.preset("playground", ensemble_size=3)
        >>> model.config["hidden"], model.ensemble_size
        (64, 3)
    """

    net_class: ClassVar[type[EnsembleDynamicsNet]]
    """The tensor-level net the wrapper builds."""

    preset_defaults: ClassVar[Mapping[str, Any]] = MappingProxyType({})
    """Constructor arguments of :meth:`preset` beyond the environment's sizes."""

    __signature__ = _NetSignature()

    module: EnsembleDynamicsNet

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        net = self.net_class(*args, **kwargs)
        super().__init__(
            net,
            in_keys=transition_in_keys(net.static_dim),
            out_keys=[AGENT_OBS, OBJECTS_OBS],
        )

    @classmethod
    def preset(cls: type[_Model], env: str, **overrides: Any) -> _Model:
        """The paper's model for ``env``.

        Args:
            env: ``"playground"``, ``"construction"`` or ``"robodesk"``.
            **overrides: any constructor argument; they replace the
                environment's sizes (:data:`~ceeus_torchrl.models.ENV_DIMS`),
                :attr:`preset_defaults` and the paper size
                (``training_preset(env, kind).model_kwargs()``: width, and depth where
                the env's model has its own).

        Returns:
            A freshly initialised model.
        """
        size = training_preset(env, cls.net_class.kind).model_kwargs()
        kwargs = {**ENV_DIMS[env], **cls.preset_defaults, **size}
        return cls(**{**kwargs, **overrides})

    @property
    def ensemble_size(self) -> int:
        """Number of members ``E``."""
        return self.module.ensemble_size

    def update_normalizers(self, data: TensorDictBase | ReplayBuffer) -> None:
        """Merge real transitions into the normalisers (exact running statistics).

        Call it with the training data before training, and with every new
        chunk as the data grows (each transition once: merging is exact, so
        chunks add up to the statistics of all data). To recompute the
        statistics on a whole buffer, :meth:`reset_normalizers` first.
        :class:`~ceeus_torchrl.models.EnsembleTrainer` does this itself.

        Args:
            data: transitions in the collector layout (any batch dims, e.g. a
                rollout or a sampled batch), or a replay buffer (all of it):
                ``("agent", "observation")``, ``("objects", "observation")``,
                ``("objects", "static")`` when the model has static features,
                ``"action"`` and ``("next", ...)`` of both observations.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from ceeus_torchrl.models import GNNEnsemble
            >>> model = GNNEnsemble(agent_dim=2, object_dim=3, action_dim=2, hidden=8)
            >>> data = TensorDict({
            ...     ("agent", "observation"): torch.zeros(10, 2),
            ...     ("objects", "observation"): torch.randn(10, 4, 3),
            ...     "action": torch.rand(10, 2),
            ...     ("next", "agent", "observation"): torch.ones(10, 2),
            ...     ("next", "objects", "observation"): torch.randn(10, 4, 3),
            ... }, [10])
            >>> model.update_normalizers(data)
            >>> model.normalizers()["agent_delta"].loc
            tensor([1., 1.])
        """
        # Imported here: training.py imports this module.
        from ceeus_torchrl.models.transitions import read_transitions

        if isinstance(data, torch.Tensor):
            raise TypeError(
                "update_normalizers takes a TensorDict or a replay buffer of transitions; "
                "the tensor-level method is model.module.update_normalizers(...)"
            )
        net = self.module
        t = read_transitions(
            data, static=net.static_dim > 0, device=next(net.parameters()).device
        )
        net.update_normalizers(
            t.agent, t.objects, t.static, t.action, t.next_agent, t.next_objects
        )

    def reset_normalizers(self) -> None:
        """Forget all normaliser statistics (:meth:`EnsembleDynamicsNet.reset_normalizers`)."""
        self.module.reset_normalizers()

    def normalizers(self) -> dict[str, RunningNormalizer]:
        """The normalisers by name (:meth:`EnsembleDynamicsNet.normalizers`)."""
        return self.module.normalizers()

    @property
    def config(self) -> dict[str, Any]:
        """Architecture config (``"class"`` plus constructor arguments), a copy."""
        return dict(self.module.config)
