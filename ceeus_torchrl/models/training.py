"""Fitting an ensemble world model on a replay buffer of real transitions.

See docs/method.md, "Training", for the training scheme; the paper's settings are in
:mod:`ceeus_torchrl.models.presets`.

**Transition layout** (TorchRL collector layout): every item of the buffer is
one real transition with root entries ``("agent", "observation")``,
``("objects", "observation")``, ``("objects", "static")`` (when the model has
static features) and ``"action"``, and the successor state under
``("next", "agent", "observation")`` and ``("next", "objects", "observation")``.
This is what ``Collector`` batches hold, so ``buffer.extend(batch.reshape(-1))``
is all a free-play loop needs. Other entries are ignored. All transitions of
one buffer must have the same object count.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import ReplayBuffer

from ceeus_torchrl.compile import CompiledOrEager, compile_or_none
from ceeus_torchrl.models.loss import (
    EnsembleDeltaLoss,
    _member_permutations,
    _net,
    member_losses,
)
from ceeus_torchrl.models.presets import (
    NORMALIZER_MODES,
    training_preset,
)
from ceeus_torchrl.models.transitions import (
    Transitions,
    read_transitions,
)

__all__ = [
    "EnsembleTrainer",
    "TrainResult",
    "TrainerState",
]


@dataclass
class TrainResult:
    """Result of one :meth:`EnsembleTrainer.fit` call (losses in normalised space).

    Attributes:
        train_loss: ``[E]`` per-member mean training loss over the last epoch.
        train_loss_per_epoch: ``[epochs, E]``.
        held_out_loss: ``[E]`` per-member loss on the held-out data after training.
        held_out_loss_per_epoch: ``[epochs, E]`` when requested.
        num_transitions: transitions trained on.
        num_steps: gradient steps taken.
    """

    train_loss: torch.Tensor
    train_loss_per_epoch: torch.Tensor
    held_out_loss: torch.Tensor | None
    held_out_loss_per_epoch: torch.Tensor | None
    num_transitions: int
    num_steps: int


class TrainerState:
    """Saving and restoring a trainer: optimiser, shuffling generator and counters.

    The saved state also records the trainer's hyperparameters (``hparams``,
    for the record: they are not restored).

    For a trainer with ``optimizer``, ``generator`` (a ``torch.Generator``),
    ``seen`` (transitions trained on so far), ``total_steps`` and ``hparams``
    attributes; the state is plain tensors, dicts and numbers, so
    ``torch.load(weights_only=True)`` reads it. The weights are not in it
    (they are the module's own ``state_dict``).

    Examples:
        >>> import torch
        >>> class Tiny(TrainerState):
        ...     def __init__(self):
        ...         self.optimizer = torch.optim.SGD(torch.nn.Linear(1, 1).parameters(), lr=0.1)
        ...         self.generator, self.seen, self.total_steps, self.hparams = torch.Generator(), 3, 7, {}
        >>> a, b = Tiny(), Tiny()
        >>> b.seen = b.total_steps = 0
        >>> b.load_state_dict(a.state_dict())
        >>> b.seen, b.total_steps
        (3, 7)
    """

    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    seen: int
    total_steps: int
    hparams: dict[str, Any]

    def state_dict(self) -> dict[str, Any]:
        """Optimiser state, shuffling generator, counters and hyperparameters."""
        return {
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "seen": int(self.seen),
            "total_steps": int(self.total_steps),
            "hparams": dict(self.hparams),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.seen = int(state["seen"])
        self.total_steps = int(state.get("total_steps", 0))


class EnsembleTrainer(TrainerState):
    """Trains an ensemble transition model on all real data, as CEE-US does.

    Each :meth:`fit` call first updates the normalisers with the data not seen
    before (``normalizer_mode="running"``) or recomputes them on the whole
    buffer (``"full_buffer"``), then runs ``epochs`` epochs over ALL
    transitions, every member with its own random permutation, in batches of
    ``[E, batch_size]`` (the last batch may be short). The loss is
    :attr:`loss_module`, an :class:`~ceeus_torchrl.models.EnsembleDeltaLoss`:
    the MSE in normalised space, averaged over the batch and all output dims
    (agent dims and every object's dynamic dims, equally weighted) per
    member, summed over members. The Adam optimiser (eps 1e-4, coupled L2
    weight decay) and its state persist across calls; the buffer may grow
    between calls.

    To train with your own loop instead (any sampler, single steps), use
    :class:`~ceeus_torchrl.models.EnsembleDeltaLoss` on member-first batches
    (:func:`~ceeus_torchrl.models.ensemble_batch`) and
    :meth:`EnsembleWorldModel.update_normalizers
    <ceeus_torchrl.models.EnsembleWorldModel.update_normalizers>`.

    Args:
        model: a :class:`~ceeus_torchrl.models.GNNEnsemble` or
            :class:`~ceeus_torchrl.models.MLPEnsemble` (or its ``.module``).
        lr: learning rate.
        weight_decay: coupled L2 weight decay.
        batch_size: transitions per member per step.
        epochs: epochs per :meth:`fit` call.
        adam_eps: Adam epsilon.
        normalizer_mode: ``"running"`` (exact running statistics; needs an
            append-only buffer) or ``"full_buffer"``.
        seed: seed of the trainer's own shuffling generator.
        compile: ``torch.compile`` the training step (forward, loss and
            backward; a dict is passed to ``torch.compile`` over
            :func:`~ceeus_torchrl.compile.default_compile_kwargs`). ``None``
            compiles on CUDA only. Compiled, every step has the same shapes
            (a short last batch is padded with rows of weight 0, which
            changes no loss or gradient) and Adam runs as one fused kernel;
            the losses agree with the eager trainer's to float rounding
            (docs/method.md, "Training"). If compiling fails the trainer
            warns once and trains eagerly.

    The defaults are the GNN's PLAYGROUND settings; :meth:`preset` takes the
    paper's for any model and environment (:func:`training_preset`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ceeus_torchrl.models import GNNEnsemble
        >>> model = GNNEnsemble(agent_dim=2, object_dim=3, action_dim=2, hidden=8)
        >>> T = 64
        >>> data = TensorDict({
        ...     ("agent", "observation"): torch.randn(T, 2),
        ...     ("objects", "observation"): torch.randn(T, 3, 3),
        ...     "action": torch.rand(T, 2),
        ...     ("next", "agent", "observation"): torch.randn(T, 2),
        ...     ("next", "objects", "observation"): torch.randn(T, 3, 3),
        ... }, [T])
        >>> trainer = EnsembleTrainer(model, epochs=2, batch_size=16, seed=0)
        >>> trainer.fit(data).train_loss.shape
        torch.Size([5])
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        lr: float = 1e-4,
        weight_decay: float = 5e-5,
        batch_size: int = 125,
        epochs: int = 25,
        adam_eps: float = 1e-4,
        normalizer_mode: str = "running",
        seed: int | None = None,
        compile: bool | Mapping[str, Any] | None = None,
    ) -> None:
        if normalizer_mode not in NORMALIZER_MODES:
            raise ValueError(
                f"normalizer_mode must be one of {NORMALIZER_MODES}, got {normalizer_mode!r}"
            )
        if batch_size < 1 or epochs < 0:
            raise ValueError(
                f"batch_size must be >= 1 and epochs >= 0, got {batch_size}, {epochs}"
            )
        self.model = model
        self.net = _net(model)
        self.loss_module = EnsembleDeltaLoss(model)
        """The loss of every step (its formula, :func:`~ceeus_torchrl.models.member_losses`,
        is what the compiled step compiles)."""
        self.batch_size = int(batch_size)
        self.epochs = int(epochs)
        self.normalizer_mode = normalizer_mode
        self.hparams = {
            "lr": float(lr),
            "weight_decay": float(weight_decay),
            "batch_size": int(batch_size),
            "epochs": int(epochs),
            "adam_eps": float(adam_eps),
            "normalizer_mode": normalizer_mode,
        }
        device = self.device
        if compile is None:
            compile = device.type == "cuda"
        self._step: CompiledOrEager | None = compile_or_none(
            member_losses, compile, device, owner="EnsembleTrainer"
        )
        self.compiled = self._step is not None
        """Whether the training step is compiled."""
        self.optimizer = torch.optim.Adam(
            self.net.parameters(),
            lr=lr,
            eps=adam_eps,
            weight_decay=weight_decay,
            # One kernel for all parameters (CPU and CUDA); the eager trainer keeps
            # the reference implementation.
            fused=True if self.compiled else None,
        )
        self.generator = torch.Generator()
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))
        self.seen = 0
        self.total_steps = 0

    @classmethod
    def preset(cls, model: nn.Module, env: str, **overrides: Any) -> EnsembleTrainer:
        """A trainer with the paper's settings for ``model``'s kind on ``env``.

        All of :meth:`TrainingPreset.trainer_kwargs
        <ceeus_torchrl.models.TrainingPreset.trainer_kwargs>` are applied,
        the normaliser mode included.

        Args:
            model: the ensemble to train (its class picks ``"gnn"`` or ``"mlp"``).
            env: ``"playground"``, ``"construction"`` or ``"robodesk"``.
            **overrides: any constructor argument.

        Returns:
            The trainer.

        Examples:
            >>> from ceeus_torchrl.models import GNNEnsemble
            >>> model = GNNEnsemble.preset("construction", hidden=8)
            >>> trainer = EnsembleTrainer.preset(model, "construction", epochs=1)
            >>> trainer.normalizer_mode, trainer.hparams["lr"], trainer.epochs
            ('full_buffer', 1e-05, 1)
        """
        preset = training_preset(env, getattr(_net(model), "kind", None))
        return cls(model, **{**preset.trainer_kwargs(), **overrides})

    @property
    def step_mode(self) -> str:
        """How training steps run: ``"compiled"``, ``"eager"`` (not compiled, or
        compiling failed) or ``"untried"`` (compiled, no step taken yet)."""
        return "eager" if self._step is None else self._step.state

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def steps_per_fit(self, num_transitions: int, *, epochs: int | None = None) -> int:
        """Gradient steps of one :meth:`fit` over ``num_transitions`` transitions.

        Args:
            num_transitions: transitions in the buffer at the :meth:`fit` call.
            epochs: the ``epochs`` override of that call (default: the trainer's).

        Returns:
            ``epochs * ceil(num_transitions / batch_size)``.

        Examples:
            >>> from ceeus_torchrl.models import GNNEnsemble
            >>> trainer = EnsembleTrainer(GNNEnsemble(2, 3, 2, hidden=8), batch_size=125, epochs=25)
            >>> trainer.steps_per_fit(1000), trainer.steps_per_fit(1001), trainer.steps_per_fit(0)
            (200, 225, 0)
        """
        n = int(num_transitions)
        epochs = self.epochs if epochs is None else int(epochs)
        if n < 0 or epochs < 0:
            raise ValueError(
                f"num_transitions and epochs must be >= 0, got {num_transitions}, {epochs}"
            )
        return epochs * -(-n // self.batch_size)

    # --------------------------------------------------------------- losses
    def _step_losses(
        self, batch: Transitions, weight: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loss to backpropagate, detached per-member losses [E])`` of a member-first batch.

        Eager through :attr:`loss_module`; a compiled step (``weight`` given)
        runs the compiled :func:`member_losses`, the loss module's formula.
        """
        if self._step is not None and weight is not None:
            losses = self._step(
                self.net,
                batch.agent,
                batch.objects,
                batch.static,
                batch.action,
                batch.next_agent,
                batch.next_objects,
                weight,
            )
            return losses.sum(), losses.detach()
        out = self.loss_module(batch.to_tensordict())
        return out["loss_world_model"], out["member_loss"]

    def _epoch_batches(
        self, n: int
    ) -> Iterator[tuple[torch.Tensor, torch.Tensor | None]]:
        """One epoch's ``(indices [E, b], weights [E, b] or None)``, every member shuffled.

        Eager: the batches of ``batch_size`` in a fresh permutation per member,
        the last one possibly short. Compiled: the same batches, the last one
        padded to ``batch_size`` with index 0 and weight 0 (static shapes),
        every row of a batch weighted ``1 / rows`` (the mean of the eager path).
        """
        e, bs, device = self.net.ensemble_size, self.batch_size, self.device
        perms = _member_permutations(e, n, self.generator).to(device)
        if self._step is None:
            for start in range(0, n, bs):
                yield perms[:, start : start + bs], None
            return
        full = torch.full((e, bs), 1.0 / bs, device=device)
        for start in range(0, n, bs):
            rows = min(bs, n - start)
            idx = perms[:, start : start + rows]
            if rows == bs:
                yield idx, full
                continue
            pad = bs - rows
            idx = torch.cat([idx, idx.new_zeros(e, pad)], dim=1)
            weight = torch.cat(
                [full.new_full((e, rows), 1.0 / rows), full.new_zeros(e, pad)], dim=1
            )
            yield idx, weight

    @torch.no_grad()
    def evaluate(
        self, data: ReplayBuffer | TensorDictBase | Transitions, *, chunk: int = 4096
    ) -> torch.Tensor:
        """Per-member one-step loss ``[E]`` (normalised MSE) on ``data``, every member on all of it."""
        trans = data if isinstance(data, Transitions) else self._read(data)
        e = self.net.ensemble_size
        total = torch.zeros(e, device=self.device, dtype=torch.float64)
        n = len(trans)
        if n == 0:
            raise ValueError("evaluate: no transitions")
        for start in range(0, n, chunk):
            part = trans.slice(start, start + chunk)
            idx = torch.arange(len(part), device=self.device).expand(e, -1)
            total += self._step_losses(part.index(idx))[1].double() * len(part)
        return (total / n).float()

    # -------------------------------------------------------------- training
    def _read(self, data: ReplayBuffer | TensorDictBase) -> Transitions:
        return read_transitions(
            data, static=self.net.static_dim > 0, device=self.device
        )

    def update_normalizers(
        self,
        data: ReplayBuffer | TensorDictBase | Transitions,
        *,
        write_count: int | None = None,
    ) -> None:
        """Refresh the normalisers from ``data`` as ``normalizer_mode`` says."""
        trans = data if isinstance(data, Transitions) else self._read(data)
        net = self.net
        if self.normalizer_mode == "full_buffer":
            net.reset_normalizers()
            new = trans
        else:
            if write_count is not None and write_count > len(trans):
                raise ValueError(
                    "the replay buffer has overwritten old transitions; running normaliser "
                    "statistics need an append-only buffer (use normalizer_mode='full_buffer')"
                )
            if len(trans) < self.seen:
                raise ValueError(
                    f"the data shrank ({len(trans)} < {self.seen} transitions already seen); "
                    "running statistics need an append-only buffer (use normalizer_mode='full_buffer')"
                )
            new = trans.slice(self.seen)
        if len(new):
            net.update_normalizers(
                new.agent,
                new.objects,
                new.static,
                new.action,
                new.next_agent,
                new.next_objects,
            )
        self.seen = len(trans)

    def fit(
        self,
        data: ReplayBuffer | TensorDictBase,
        *,
        held_out: ReplayBuffer | TensorDictBase | None = None,
        epochs: int | None = None,
        update_normalizers: bool = True,
        held_out_every_epoch: bool = False,
    ) -> TrainResult:
        """Update the normalisers, then train ``epochs`` epochs on all of ``data``.

        Args:
            data: the replay buffer (or a TensorDict) of real transitions.
            held_out: optional held-out transitions for the held-out loss.
            epochs: overrides the trainer's ``epochs`` for this call.
            update_normalizers: refresh the normalisers first (default).
            held_out_every_epoch: also evaluate the held-out loss after each epoch.

        Returns:
            The per-member losses (:class:`TrainResult`).
        """
        trans = self._read(data)
        if update_normalizers:
            self.update_normalizers(
                trans,
                write_count=getattr(data, "write_count", None)
                if isinstance(data, ReplayBuffer)
                else None,
            )
        held = None if held_out is None else self._read(held_out)
        epochs = self.epochs if epochs is None else int(epochs)
        e, n = self.net.ensemble_size, len(trans)
        self.net.train()
        held_per_epoch = (
            torch.zeros(epochs, e)
            if (held is not None and held_out_every_epoch)
            else None
        )
        steps = 0
        # Epoch means stay on the device until the end: no host sync per epoch.
        epoch_means = torch.zeros(epochs, e, device=self.device)
        for epoch in range(epochs):
            count = 0
            for idx, weight in self._epoch_batches(n):
                loss, losses = self._step_losses(trans.index(idx), weight)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                epoch_means[epoch] += losses
                count += 1
                steps += 1
            epoch_means[epoch] /= max(count, 1)
            if held_per_epoch is not None:
                held_per_epoch[epoch] = self.evaluate(held).cpu()
        per_epoch = epoch_means.cpu()
        self.total_steps += steps
        held_loss = None
        if held is not None:
            held_loss = (
                held_per_epoch[-1]
                if held_per_epoch is not None and epochs
                else self.evaluate(held).cpu()
            )
        return TrainResult(
            train_loss=per_epoch[-1] if epochs else torch.full((e,), float("nan")),
            train_loss_per_epoch=per_epoch,
            held_out_loss=held_loss,
            held_out_loss_per_epoch=held_per_epoch,
            num_transitions=n,
            num_steps=steps,
        )

    # ---------------------------------------------------------- persistence
    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        super().load_state_dict(state)
        for group in self.optimizer.param_groups:  # the saved state's trainer may differ
            group["fused"], group["foreach"] = (True, None) if self.compiled else (None, None)
