"""The world-model loss as a TorchRL ``LossModule``, and the member-first batches it reads.

**Layout.** The loss reads *member-first* transition batches: a TensorDict of
batch size ``[E, *B]`` whose slice ``[e]`` holds the transitions member ``e``
trains on (the layout of :class:`tensordict.nn.EnsembleModule` outputs, and
the one :class:`~ceeus_torchrl.models.EnsembleTrainer` uses internally). A
replay buffer samples plain ``[B]`` batches; :func:`ensemble_batch`, or
:class:`EnsembleBatchTransform` as the buffer's ``transform``, gives them the
ensemble dim with independent rows per member. Nested TensorDicts (the
``"objects"`` entry has batch size ``[B, N]``) keep their own trailing batch
dims. The imagination layout ``[*B, E, ...]`` of the model's ``forward`` is
for planning, not for this loss.

Examples:
    One training step on a replay-buffer sample:

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
    >>> from ceeus_torchrl.models import EnsembleBatchTransform, EnsembleDeltaLoss, GNNEnsemble
    >>> model = GNNEnsemble(agent_dim=2, object_dim=3, action_dim=2, hidden=8)
    >>> T = 32
    >>> data = TensorDict({
    ...     ("agent", "observation"): torch.randn(T, 2),
    ...     ("objects", "observation"): torch.randn(T, 4, 3),
    ...     "action": torch.rand(T, 2),
    ...     ("next", "agent", "observation"): torch.randn(T, 2),
    ...     ("next", "objects", "observation"): torch.randn(T, 4, 3),
    ... }, [T])
    >>> buffer = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=8,
    ...                       transform=EnsembleBatchTransform(model.ensemble_size))
    >>> _ = buffer.extend(data)
    >>> model.update_normalizers(data)
    >>> loss = EnsembleDeltaLoss(model)
    >>> out = loss(buffer.sample())
    >>> out["loss_world_model"].backward()
    >>> out["member_loss"].shape
    torch.Size([5])
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import unravel_key
from torch import nn
from torchrl.envs import Transform
from torchrl.objectives import LossModule

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC
from ceeus_torchrl.models._base import EnsembleDynamicsNet
from ceeus_torchrl.models.transitions import transition_entry

__all__ = [
    "EnsembleBatchTransform",
    "EnsembleDeltaLoss",
    "ensemble_batch",
    "member_losses",
]

BatchMode = Literal["bootstrap", "permutation", "split"]
_MODES = ("bootstrap", "permutation", "split")


def member_losses(
    net: EnsembleDynamicsNet,
    agent: torch.Tensor,
    objects: torch.Tensor,
    static: torch.Tensor | None,
    action: torch.Tensor,
    next_agent: torch.Tensor,
    next_objects: torch.Tensor,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-member normalised delta MSE ``[E]`` of a member-first batch ``[E, b, ...]``.

    The one home of the training loss: :class:`EnsembleDeltaLoss` computes it
    from a TensorDict, and :class:`~ceeus_torchrl.models.EnsembleTrainer`'s
    compiled step compiles this function. The squared error of the normalised
    deltas is averaged over all output dims (agent dims and every object's
    dynamic dims, equally weighted) and over the batch: a plain mean, or the
    weighted sum ``sum_b weight[e, b] * error[e, b]`` when ``weight``
    ``[E, b]`` is given (the compiled training step pads a short last batch
    with zero-weight rows, so that every step has the same shapes).

    Args:
        net: the ensemble's tensor-level net.
        agent: ``[E, b, d_agent]``.
        objects: ``[E, b, N, d_obj]``.
        static: ``[E, b, N, d_static]``, ``None`` for models without static features.
        action: ``[E, b, d_action]``.
        next_agent: ``[E, b, d_agent]``.
        next_objects: ``[E, b, N, d_obj]``.
        weight: optional per-row weights ``[E, b]``.

    Returns:
        The loss of each member.

    Examples:
        >>> import torch
        >>> from ceeus_torchrl.models import GNNEnsemble
        >>> net = GNNEnsemble(agent_dim=2, object_dim=3, action_dim=2, hidden=8).module
        >>> g, x, a = torch.randn(5, 4, 2), torch.randn(5, 4, 3, 3), torch.rand(5, 4, 2)
        >>> mean = member_losses(net, g, x, None, a, g, x)
        >>> padded = member_losses(net, g, x, None, a, g, x, torch.tensor([0.5, 0.5, 0.0, 0.0]))
        >>> mean.shape, bool(torch.allclose(padded, member_losses(net, g[:, :2], x[:, :2], None,
        ...                                                         a[:, :2], g[:, :2], x[:, :2])))
        (torch.Size([5]), True)
    """
    pg, px = net.predict_normalized_deltas(agent, objects, static, action)
    tg, tx = net.normalized_targets(agent, objects, next_agent, next_objects)
    dims = tg.shape[-1] + tx.shape[-2] * tx.shape[-1]
    se = (pg - tg).square().sum(-1) + (px - tx).square().flatten(-2).sum(-1)
    if weight is None:
        return se.mean(dim=-1) / dims
    return (se * weight).sum(dim=-1) / dims


def _net(model: nn.Module) -> EnsembleDynamicsNet:
    """The tensor-level net of a ``GNNEnsemble``/``MLPEnsemble`` (or the net itself)."""
    net = model.module if isinstance(model, TensorDictModuleBase) else model
    if not isinstance(net, EnsembleDynamicsNet):
        raise TypeError(
            f"expected a GNNEnsemble/MLPEnsemble (or their .module), got {type(model).__name__}"
        )
    return net


def _checked_batch_args(ensemble_size: int, mode: str) -> int:
    """``ensemble_size`` as an int, after checking it and ``mode`` (:func:`ensemble_batch`)."""
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    if int(ensemble_size) < 1:
        raise ValueError(f"ensemble_size must be >= 1, got {ensemble_size}")
    return int(ensemble_size)


def _member_permutations(
    ensemble_size: int, num_rows: int, generator: torch.Generator | None
) -> torch.Tensor:
    """``[E, num_rows]``: an independent random permutation of the rows per member."""
    return torch.rand(ensemble_size, num_rows, generator=generator).argsort(dim=1)


def ensemble_batch(
    tensordict: TensorDictBase,
    ensemble_size: int,
    *,
    mode: BatchMode = "bootstrap",
    generator: torch.Generator | None = None,
) -> TensorDictBase:
    """Give a plain transition batch its member-first ensemble dim, rows drawn per member.

    The batch dims of ``tensordict`` are flattened to ``[B]`` first (e.g. a
    collector's ``[envs, T]``). Every entry is indexed along the batch dims
    only, so nested TensorDicts keep their trailing batch dims (``"objects"``
    goes from ``[B, N]`` to ``[E, B', N]``).

    Args:
        tensordict: transitions with at least one batch dim.
        ensemble_size: number of members ``E``.
        mode: how each member picks its rows.

            * ``"bootstrap"`` (default): ``B`` rows drawn with replacement,
              independently per member: ``[E, B]``. Use it on a replay-buffer
              sample of ``B`` transitions.
            * ``"split"``: ``B`` is split in ``E`` consecutive parts of
              ``B / E`` rows, one per member: ``[E, B / E]``. With a random
              sampler and ``batch_size = E * b`` every member gets its own
              ``b`` draws from the whole buffer.
            * ``"permutation"``: all ``B`` rows in an independent random order
              per member: ``[E, B]``, the epoch order of
              :class:`~ceeus_torchrl.models.EnsembleTrainer` (slice
              ``[:, i:i + b]`` for its batches).
        generator: random generator of the row draws (default: torch's global one).

    Returns:
        A new TensorDict of batch size ``[E, B']``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"i": torch.arange(6), ("objects", "observation"): torch.zeros(6, 4, 3)},
        ...                 [6])
        >>> td["objects"].batch_size = [6, 4]
        >>> out = ensemble_batch(td, 3, generator=torch.Generator().manual_seed(0))
        >>> out.batch_size, out["objects"].batch_size, out["objects", "observation"].shape
        (torch.Size([3, 6]), torch.Size([3, 6, 4]), torch.Size([3, 6, 4, 3]))
        >>> ensemble_batch(td, 3, mode="split")["i"]
        tensor([[0, 1],
                [2, 3],
                [4, 5]])
        >>> ensemble_batch(td, 3, mode="permutation")["i"].sort(dim=1).values[0]
        tensor([0, 1, 2, 3, 4, 5])
    """
    e = _checked_batch_args(ensemble_size, mode)
    if tensordict.batch_dims == 0:
        raise ValueError(
            "ensemble_batch: the transitions need a batch dim, got batch size []"
        )
    flat = tensordict if tensordict.batch_dims == 1 else tensordict.reshape(-1)
    n = flat.shape[0]
    if mode == "split":
        if n % e:
            raise ValueError(
                f"ensemble_batch(mode='split'): {n} rows do not split into {e} members; "
                f"sample a multiple of {e}"
            )
        return flat.reshape(e, n // e)
    if mode == "bootstrap":
        idx = torch.randint(n, (e, n), generator=generator)
    else:
        idx = _member_permutations(e, n, generator)
    if flat.device is not None:
        idx = idx.to(flat.device)
    return flat[idx]


class EnsembleBatchTransform(Transform):
    """Replay-buffer transform: every sampled batch gets its member-first ensemble dim.

    Applies :func:`ensemble_batch` to each sample, so a ``[B]`` sample comes
    out ``[E, B]`` (``"bootstrap"``, ``"permutation"``) or ``[E, B / E]``
    (``"split"``), ready for :class:`EnsembleDeltaLoss`. It changes the
    batch size, so use it with a plain :class:`~torchrl.data.ReplayBuffer`:
    a :class:`~torchrl.data.TensorDictReplayBuffer` writes the ``[B]``
    sample indices into the output and fails. Writing (``extend``) is
    unchanged. It is not an environment transform.

    Args:
        ensemble_size: number of members ``E``.
        mode: ``"bootstrap"``, ``"split"`` or ``"permutation"`` (see :func:`ensemble_batch`).
        generator: random generator of the row draws (default: torch's global one).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> buffer = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=20,
        ...                       transform=EnsembleBatchTransform(5, mode="split"))
        >>> _ = buffer.extend(TensorDict({"action": torch.rand(50, 2)}, [50]))
        >>> buffer.sample()["action"].shape
        torch.Size([5, 4, 2])
    """

    def __init__(
        self,
        ensemble_size: int,
        *,
        mode: BatchMode = "bootstrap",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.ensemble_size = _checked_batch_args(ensemble_size, mode)
        self.mode: BatchMode = mode
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return ensemble_batch(
            tensordict, self.ensemble_size, mode=self.mode, generator=self.generator
        )

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "EnsembleBatchTransform is a replay-buffer transform, not an environment one"
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(ensemble_size={self.ensemble_size}, mode={self.mode!r})"
        )


class EnsembleDeltaLoss(LossModule):
    """TorchRL loss of an ensemble world model: the normalised delta MSE per member.

    The loss :class:`~ceeus_torchrl.models.EnsembleTrainer` optimises
    (:func:`member_losses`): each member's squared error between predicted
    and real normalised deltas (next state minus state), averaged over its
    batch rows and all output dims (agent dims and every object's dynamic
    dims, equally weighted), summed over members. The normalisers are part
    of the model and are not updated here (a model whose normalisers were
    never fitted is refused with a ``ValueError``): call
    :meth:`model.update_normalizers(transitions)
    <ceeus_torchrl.models.EnsembleWorldModel.update_normalizers>` on the
    data first (again whenever it grows, as the trainer does).

    **Input**: a member-first TensorDict ``[E, *B]`` (module docstring;
    :func:`ensemble_batch` / :class:`EnsembleBatchTransform` make one from a
    plain sample) with the entries of :attr:`in_keys`: agent and object
    observations, static object features when the model has them, the
    action, and the successor state under ``("next", ...)``. Other entries
    are ignored. The model's device is the data's: move a sample with
    ``.to(device)`` (or keep the storage there).

    **Output**: ``"loss_world_model"``, the scalar to backpropagate, and
    ``"member_loss"``, the detached per-member losses ``[E]`` (not named
    ``loss_*``: TorchRL's trainers sum every ``loss_*`` entry).

    The model is a registered submodule (``loss.world_model``), so
    ``loss.parameters()`` are the model's parameters. Keys can be renamed
    with :meth:`set_keys` (:class:`_AcceptedKeys`); the successor keys are
    always ``("next", key)``.

    Args:
        world_model: a :class:`~ceeus_torchrl.models.GNNEnsemble` or
            :class:`~ceeus_torchrl.models.MLPEnsemble` (or its ``.module``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ceeus_torchrl.models import GNNEnsemble
        >>> model = GNNEnsemble(agent_dim=2, object_dim=3, action_dim=2, hidden=8)
        >>> loss = EnsembleDeltaLoss(model)
        >>> loss.in_keys
        [('agent', 'observation'), ('objects', 'observation'), 'action', ('next', 'agent', 'observation'), ('next', 'objects', 'observation')]
        >>> batch = TensorDict({
        ...     ("agent", "observation"): torch.randn(5, 16, 2),
        ...     ("objects", "observation"): torch.randn(5, 16, 4, 3),
        ...     "action": torch.rand(5, 16, 2),
        ...     ("next", "agent", "observation"): torch.randn(5, 16, 2),
        ...     ("next", "objects", "observation"): torch.randn(5, 16, 4, 3),
        ... }, [5, 16])
        >>> model.update_normalizers(batch.reshape(-1))  # the statistics the loss compares in
        >>> out = loss(batch)
        >>> sorted(out.keys()), out["loss_world_model"].shape
        (['loss_world_model', 'member_loss'], torch.Size([]))
        >>> bool(torch.allclose(out["loss_world_model"], out["member_loss"].sum()))
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (:meth:`~EnsembleDeltaLoss.set_keys`).

        The successor state is read from ``("next", key)`` of the state keys.

        Attributes:
            agent_observation: agent state. Defaults to ``("agent", "observation")``.
            objects_observation: dynamic object state. Defaults to
                ``("objects", "observation")``.
            objects_static: static object features (read only when the model
                has them). Defaults to ``("objects", "static")``.
            action: the action. Defaults to ``"action"``.
        """

        agent_observation: NestedKey = AGENT_OBS
        objects_observation: NestedKey = OBJECTS_OBS
        objects_static: NestedKey = OBJECTS_STATIC
        action: NestedKey = ACTION

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    out_keys_default: tuple[str, ...] = ("loss_world_model", "member_loss")

    def __init__(self, world_model: nn.Module) -> None:
        super().__init__()
        _net(world_model)  # fail early on anything else
        self.world_model = world_model
        self._in_keys: list[NestedKey] | None = None
        self._out_keys: list[NestedKey] | None = None
        self._normalizers_checked = False  # once: the check reads the counts (a host sync)

    def _require_fitted_normalizers(self) -> None:
        unfitted = [name for name, norm in self.net.normalizers().items()
                    if float(norm.count) <= norm.count_init]
        if unfitted:
            raise ValueError(
                f"EnsembleDeltaLoss: the model's normalisers were never fitted "
                f"({', '.join(unfitted)}): call model.update_normalizers(transitions) on the "
                "training data first (the loss compares normalised deltas)")
        self._normalizers_checked = True

    @property
    def net(self) -> EnsembleDynamicsNet:
        """The model's tensor-level net."""
        return _net(self.world_model)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator: a key change only refreshes the in_keys.
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        state = [keys.agent_observation, keys.objects_observation]
        in_keys: list[NestedKey] = list(state)
        if self.net.static_dim > 0:
            in_keys.append(keys.objects_static)
        in_keys.append(keys.action)
        in_keys += [unravel_key(("next", key)) for key in state]
        self._in_keys = in_keys

    @property
    def in_keys(self) -> list[NestedKey]:
        """The entries :meth:`forward` reads."""
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[NestedKey]:
        """The entries :meth:`forward` writes: ``["loss_world_model", "member_loss"]``."""
        if self._out_keys is None:
            self._out_keys = list(self.out_keys_default)
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values: list[NestedKey]) -> None:
        self._out_keys = values

    def _read(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        return transition_entry(tensordict, key, type(self).__name__,
                                f"the transition entries {self.in_keys}")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Loss of a member-first batch ``[E, *B]``.

        Args:
            tensordict: the batch (entries :attr:`in_keys`).

        Returns:
            A TensorDict with no batch dims: ``"loss_world_model"`` (scalar,
            with gradient) and ``"member_loss"`` (``[E]``, detached).
        """
        net, keys = self.net, self.tensor_keys
        e = net.ensemble_size
        agent = self._read(tensordict, keys.agent_observation)
        if agent.dim() < 3 or agent.shape[0] != e:
            raise ValueError(
                f"{type(self).__name__}: the batch must be member-first, agent "
                f"[E={e}, *B, {net.agent_dim}], got shape {tuple(agent.shape)}; give a "
                "sampled batch its ensemble dim with ensemble_batch(...) or "
                "ReplayBuffer(transform=EnsembleBatchTransform(E))"
            )
        lead = agent.shape[:-1]

        def rows(key: NestedKey, trailing: int) -> torch.Tensor:
            # [E, *B, ...] -> [E, M, ...]: a view for contiguous data, so the
            # trainer's [E, b] batches reach member_losses unchanged.
            value = self._read(tensordict, key)
            if value.shape[: len(lead)] != lead or value.dim() != len(lead) + trailing:
                raise ValueError(
                    f"{type(self).__name__}: {key!r} must be [E, *B] = {tuple(lead)} "
                    f"plus {trailing} trailing dim(s), got shape {tuple(value.shape)}"
                )
            return value.reshape(e, -1, *value.shape[len(lead) :])

        if not self._normalizers_checked:
            self._require_fitted_normalizers()
        state = (keys.agent_observation, keys.objects_observation)
        losses = member_losses(
            net,
            rows(state[0], 1),
            rows(state[1], 2),
            rows(keys.objects_static, 2) if net.static_dim > 0 else None,
            rows(keys.action, 1),
            rows(unravel_key(("next", state[0])), 1),
            rows(unravel_key(("next", state[1])), 2),
        )
        return TensorDict(
            {"loss_world_model": losses.sum(), "member_loss": losses.detach()},
            batch_size=[],
        )
