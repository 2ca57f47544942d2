"""Random Network Distillation (RND), the intrinsic reward of the GNN+RND / MLP+RND baselines.

The paper's RND baselines (supplementary §E) plan with a world model as
CEE-US does, but reward the planner with the novelty bonus of a separate RND
module instead of the ensemble's disagreement: the error of a trained
*predictor* MLP at matching a frozen, random *target* MLP on the predicted
next state. The module is trained on all free-play data after the world model
in every iteration (:class:`RNDTrainer`), so familiar states earn a small
bonus and new ones a large bonus.

The defaults are the original code's (docs/deviations.md D44): predictor and target with 1 hidden layer of 256
ReLU units and a 128-d output, orthogonal weights (gain 1) and zero biases;
inputs normalised with running mean/std and clipped to ±5; Adam, learning rate
1e-4, batch 256, 10 epochs per fit over all transitions, the last short batch
kept; every sample trains the predictor (no update fraction); the bonus is the
mean squared error over the 128 output dims divided by the running std of that
error. TorchRL's pieces do the work: :class:`~torchrl.objectives.RNDLoss` is the
training loss and :class:`~torchrl.envs.transforms.rnd.RunningMeanStd` keeps both
running statistics.

Choices of this implementation (where the original does otherwise or says
nothing):

- The input is the flat dynamic state ``cat(agent, objects.flatten(-2))`` of
  the next state; the original feeds its preprocessed observation, which also
  holds the objects' static features, and trains on the buffer's (current)
  observations.
- Both running statistics are TorchRL's ``RunningMeanStd`` (Welford, initial
  count 1e-4) over all real transitions seen so far, updated once per fit with
  the new ones only. The error statistics are updated after training, with the
  new transitions' errors; the original updates them at every planning call
  with the imagined states' errors (``rnd.error_rms.update(err)`` does that,
  outside a compiled loop).
- The bonus divides by ``sqrt(max(var, 1e-8))`` (TorchRL's ``RNDTransform``)
  where the original divides by ``sqrt(var) + 1e-8``; the input std floor is
  ``RunningMeanStd``'s (1e-4) where the original's is about 1e-3.
- With an ensemble, the bonus of every member's predicted state is averaged
  over the members (the original's RND baselines plan with a single model).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import ReplayBuffer
from torchrl.envs.transforms.rnd import RunningMeanStd
from torchrl.objectives import RNDLoss

from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_OBS
from ceeus_torchrl.models.training import TrainerState
from ceeus_torchrl.models.transitions import transition_entry, transitions_tensordict

__all__ = ["RNDFitResult", "RNDReward", "RNDTrainer"]

_MIN_ERROR_VAR = 1e-8
"""Floor of the error variance the bonus divides by (TorchRL's ``RNDTransform``)."""


def _rnd_mlp(in_dim: int, hidden: int, num_hidden_layers: int, out_dim: int) -> nn.Sequential:
    """An MLP with ReLU hidden layers, orthogonal weights (gain 1) and zero biases."""
    dims = [in_dim] + [hidden] * num_hidden_layers
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ReLU()]
    layers.append(nn.Linear(dims[-1], out_dim))
    for layer in layers:
        if isinstance(layer, nn.Linear):
            nn.init.orthogonal_(layer.weight)
            nn.init.zeros_(layer.bias)
    return nn.Sequential(*layers)


class _RNDNet(nn.Module):
    """Tensor-level RND: ``forward(agent, objects) -> bonus [*B, 1]``."""

    def __init__(
        self,
        agent_dim: int,
        object_dim: int,
        num_objects: int,
        hidden: int,
        num_hidden_layers: int,
        rep_dim: int,
        obs_clip: float,
    ) -> None:
        super().__init__()
        self.agent_dim = agent_dim
        self.object_dim = object_dim
        self.num_objects = num_objects
        self.obs_clip = obs_clip
        in_dim = agent_dim + num_objects * object_dim
        self.predictor = _rnd_mlp(in_dim, hidden, num_hidden_layers, rep_dim)
        self.target = _rnd_mlp(in_dim, hidden, num_hidden_layers, rep_dim)
        self.target.requires_grad_(False)
        self.obs_rms = RunningMeanStd(shape=(in_dim,))
        self.error_rms = RunningMeanStd(shape=())

    def flat_state(self, agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        # Shape checks only (static under torch.compile): no host sync.
        if agent.shape[-1] != self.agent_dim:
            raise ValueError(
                f"RNDReward: agent state has {agent.shape[-1]} dims, expected {self.agent_dim}"
            )
        if objects.dim() < 2 or objects.shape[-1] != self.object_dim:
            raise ValueError(
                f"RNDReward: object state of shape {tuple(objects.shape)} does not end in "
                f"[N, {self.object_dim}]"
            )
        if objects.shape[-2] != self.num_objects:
            raise ValueError(
                f"RNDReward: got {objects.shape[-2]} objects, but the RND MLP was built for "
                f"{self.num_objects} (its input size is fixed)"
            )
        if objects.shape[:-2] != agent.shape[:-1]:
            raise ValueError(
                f"RNDReward: agent {tuple(agent.shape)} and objects {tuple(objects.shape)} "
                "have different leading dims"
            )
        return torch.cat(
            [agent.to(torch.float32), objects.to(torch.float32).flatten(-2)], dim=-1
        )

    def prediction_error(self, flat: torch.Tensor) -> torch.Tensor:
        # The formula of TorchRL's RNDLoss (per sample, reduction="none").
        obs = self.obs_rms.normalize(flat).clamp(-self.obs_clip, self.obs_clip)
        with torch.no_grad():
            target = self.target(obs)
        return (self.predictor(obs) - target).pow(2).mean(-1)

    def forward(self, agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        if agent.dim() < 2:
            raise ValueError(
                f"RNDReward: agent state {tuple(agent.shape)} lacks the ensemble dim [*B, E, d]"
            )
        error = self.prediction_error(self.flat_state(agent, objects))  # [*B, E]
        bonus = error / self.error_rms.var.clamp_min(_MIN_ERROR_VAR).sqrt()
        return bonus.mean(-1, keepdim=True)


class RNDReward(TensorDictModule):
    """Intrinsic reward: the RND novelty bonus of the predicted next state.

    Reads the imagined (predicted next) state with the ensemble dim, agent
    ``[*B, E, agent_dim]`` and objects ``[*B, E, N, object_dim]`` (any float
    dtype, computed in fp32), and writes ``"reward"`` ``[*B, 1]``: the bonus
    ``mean_k (f_k(s) - g_k(s))^2 / sigma`` of every member's state ``s``,
    averaged over the E members, where ``s`` is the flat dynamic state
    ``cat(agent, objects.flatten(-2))`` normalised with :attr:`obs_rms` and
    clipped to ``±obs_clip``, ``f`` is the :attr:`predictor`, ``g`` the frozen
    random :attr:`target`, ``k`` runs over the ``rep_dim`` outputs and
    ``sigma`` is the running std of that error (:attr:`error_rms`, floored at 1e-4).
    Static features and goals are not read. The forward has static shapes and
    no host syncs, so it runs inside a compiled planning loop; :class:`RNDTrainer`
    trains the predictor and updates both statistics.

    Args:
        agent_dim: agent state dims.
        object_dim: dynamic state dims of one object.
        num_objects: the object count N (fixed: the networks are MLPs).
        hidden: units of every hidden layer (256, as the original).
        num_hidden_layers: hidden layers of the predictor and the target (1,
            as the original).
        rep_dim: output (representation) dims (128, as the original).
        obs_clip: clip of the normalised input (5, as the original).
        agent_key: key of the agent state.
        objects_key: key of the object dynamic state.
        out_key: key of the reward.

    Raises:
        ValueError: on a non-positive size, or (when called) states of other
            dims or another object count than the module was built for.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> reward = RNDReward(agent_dim=10, object_dim=12, num_objects=4)
        >>> td = TensorDict(
        ...     {"agent": {"observation": torch.randn(3, 5, 10)},
        ...      "objects": {"observation": torch.randn(3, 5, 4, 12)}},
        ...     batch_size=[3],
        ... )
        >>> reward(td)["reward"].shape
        torch.Size([3, 1])
        >>> bool((reward(td)["reward"] > 0).all())
        True
    """

    def __init__(
        self,
        agent_dim: int,
        object_dim: int,
        num_objects: int,
        *,
        hidden: int = 256,
        num_hidden_layers: int = 1,
        rep_dim: int = 128,
        obs_clip: float = 5.0,
        agent_key: NestedKey = AGENT_OBS,
        objects_key: NestedKey = OBJECTS_OBS,
        out_key: NestedKey = "reward",
    ) -> None:
        if agent_dim < 0 or object_dim < 0 or num_objects < 0:
            raise ValueError(
                f"RNDReward: agent_dim, object_dim and num_objects must be >= 0, got "
                f"{agent_dim}, {object_dim}, {num_objects}"
            )
        if agent_dim + num_objects * object_dim < 1:
            raise ValueError("RNDReward: the flat state has no dims")
        if hidden < 1 or num_hidden_layers < 0 or rep_dim < 1:
            raise ValueError(
                f"RNDReward: hidden and rep_dim must be >= 1 and num_hidden_layers >= 0, "
                f"got {hidden}, {rep_dim}, {num_hidden_layers}"
            )
        if not obs_clip > 0:
            raise ValueError(f"RNDReward: obs_clip must be > 0, got {obs_clip}")
        module = _RNDNet(
            int(agent_dim),
            int(object_dim),
            int(num_objects),
            int(hidden),
            int(num_hidden_layers),
            int(rep_dim),
            float(obs_clip),
        )
        super().__init__(module, in_keys=[agent_key, objects_key], out_keys=[out_key])
        self.hparams = {
            "agent_dim": int(agent_dim),
            "object_dim": int(object_dim),
            "num_objects": int(num_objects),
            "hidden": int(hidden),
            "num_hidden_layers": int(num_hidden_layers),
            "rep_dim": int(rep_dim),
            "obs_clip": float(obs_clip),
        }

    # The parts live on the tensor module (state_dict keys "module.<name>.*").
    @property
    def predictor(self) -> nn.Module:
        """The trained predictor MLP."""
        return self.module.predictor

    @property
    def target(self) -> nn.Module:
        """The frozen random target MLP (``requires_grad=False``)."""
        return self.module.target

    @property
    def obs_rms(self) -> RunningMeanStd:
        """Running mean/std of the flat state, ``[agent_dim + N * object_dim]``."""
        return self.module.obs_rms

    @property
    def error_rms(self) -> RunningMeanStd:
        """Running mean/std (shape ``()``) of the prediction error the bonus divides by."""
        return self.module.error_rms

    @property
    def num_objects(self) -> int:
        """The object count the networks take."""
        return self.module.num_objects

    @property
    def obs_clip(self) -> float:
        """Clip of the normalised input."""
        return self.module.obs_clip

    def flat_state(self, agent: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        """The network input before normalisation, ``cat(agent, objects.flatten(-2))`` in fp32.

        Args:
            agent: ``[*B, agent_dim]``.
            objects: ``[*B, N, object_dim]``.

        Returns:
            ``[*B, agent_dim + N * object_dim]``.

        Raises:
            ValueError: on other dims or another object count than the module's.
        """
        return self.module.flat_state(agent, objects)

    def prediction_error(self, flat: torch.Tensor) -> torch.Tensor:
        """The unnormalised prediction error of flat states.

        The input is normalised with :attr:`obs_rms` and clipped to
        ``±obs_clip``; the error is the squared difference of predictor and
        target outputs averaged over the ``rep_dim`` outputs (TorchRL's
        ``RNDLoss`` per sample). Differentiable in the predictor's parameters.

        Args:
            flat: ``[..., agent_dim + N * object_dim]`` (:meth:`flat_state`).

        Returns:
            ``[...]``.
        """
        return self.module.prediction_error(flat)


@dataclass
class RNDFitResult:
    """Result of one :meth:`RNDTrainer.fit` call.

    Attributes:
        loss: ``[epochs]`` mean predictor loss (the prediction error) per epoch,
            over its steps.
        num_steps: gradient steps taken.
    """

    loss: torch.Tensor
    num_steps: int


class RNDTrainer(TrainerState):
    """Trains an :class:`RNDReward` on all real transitions, as the original does every iteration.

    Each :meth:`fit` call

    1. updates ``rnd.obs_rms`` with the next states of the transitions not
       seen before (running statistics over all data; the buffer must be
       append-only, as it grows between calls),
    2. runs ``epochs`` epochs over ALL transitions, in a fresh permutation per
       epoch (the trainer's own generator), in batches of ``batch_size`` (the
       last batch may be short, as the original's), each an Adam step on the
       predictor through :attr:`loss_module`, and
    3. updates ``rnd.error_rms`` with the (trained) predictor's errors on the
       new transitions.

    Two trainers with the same seed, initial weights and data give identical
    weights. The optimiser and generator state persist across calls
    (:meth:`state_dict`).

    Args:
        rnd: the module to train.
        lr: Adam learning rate (1e-4, as the original).
        batch_size: transitions per step (256, as the original).
        epochs: epochs per :meth:`fit` call (10, as the original).
        seed: seed of the shuffling generator.

    Raises:
        ValueError: on a non-positive ``lr`` or ``batch_size``, or negative ``epochs``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rnd = RNDReward(agent_dim=2, object_dim=3, num_objects=4, hidden=16, rep_dim=8)
        >>> T = 100
        >>> data = TensorDict({
        ...     ("next", "agent", "observation"): torch.randn(T, 2),
        ...     ("next", "objects", "observation"): torch.randn(T, 4, 3),
        ... }, [T])
        >>> trainer = RNDTrainer(rnd, batch_size=32, epochs=2, seed=0)
        >>> result = trainer.fit(data)
        >>> result.loss.shape, result.num_steps, trainer.steps_per_fit(T)
        (torch.Size([2]), 8, 8)
        >>> int(rnd.obs_rms.count)
        100
    """

    def __init__(
        self,
        rnd: RNDReward,
        *,
        lr: float = 1e-4,
        batch_size: int = 256,
        epochs: int = 10,
        seed: int = 0,
    ) -> None:
        if not lr > 0:
            raise ValueError(f"RNDTrainer: lr must be > 0, got {lr}")
        if batch_size < 1 or epochs < 0:
            raise ValueError(
                f"RNDTrainer: batch_size must be >= 1 and epochs >= 0, got {batch_size}, {epochs}"
            )
        self.rnd = rnd
        self.loss_module = RNDLoss(
            rnd.predictor,
            rnd.target,
            obs_rms=rnd.obs_rms,
            obs_clip=rnd.obs_clip,
            reduction="mean",
            update_fraction=1.0,  # every sample trains (the original's mean over the batch)
        )
        """TorchRL's loss over the flat states (key ``"observation"``)."""
        self.loss_module.set_keys(observation="observation")
        self.batch_size = int(batch_size)
        self.epochs = int(epochs)
        self.hparams = {
            "lr": float(lr),
            "batch_size": int(batch_size),
            "epochs": int(epochs),
            "seed": int(seed),
        }
        self.optimizer = torch.optim.Adam(rnd.predictor.parameters(), lr=lr)
        self.generator = torch.Generator()
        self.generator.manual_seed(int(seed))
        self.seen = 0
        """Transitions already in the running statistics."""
        self.total_steps = 0

    @property
    def device(self) -> torch.device:
        return next(self.rnd.predictor.parameters()).device

    def steps_per_fit(self, num_transitions: int) -> int:
        """Gradient steps of one :meth:`fit` over ``num_transitions`` transitions.

        Args:
            num_transitions: transitions in the buffer at the :meth:`fit` call.

        Returns:
            ``epochs * ceil(num_transitions / batch_size)``.

        Examples:
            >>> trainer = RNDTrainer(RNDReward(2, 3, 1, hidden=8, rep_dim=4))
            >>> trainer.steps_per_fit(512), trainer.steps_per_fit(513), trainer.steps_per_fit(0)
            (20, 30, 0)
        """
        n = int(num_transitions)
        if n < 0:
            raise ValueError(f"RNDTrainer: num_transitions must be >= 0, got {num_transitions}")
        return self.epochs * -(-n // self.batch_size)

    def _read(self, data: ReplayBuffer | TensorDictBase) -> torch.Tensor:
        """All next states of ``data`` as flat fp32 states ``[T, D]`` on the module's device."""
        td = transitions_tensordict(data, "RNDTrainer.fit")
        expected = ("the collector layout (('next', 'agent', 'observation'), "
                    "('next', 'objects', 'observation'))")
        parts = []
        for key, trailing in ((("next", *AGENT_OBS), 1), (("next", *OBJECTS_OBS), 2)):
            value = transition_entry(td, key, "RNDTrainer.fit", expected)
            parts.append(value.reshape(-1, *value.shape[value.dim() - trailing :]))
        flat = self.rnd.flat_state(*parts)
        return flat.to(self.device)

    @torch.no_grad()
    def _errors(self, flat: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
        return torch.cat(
            [self.rnd.prediction_error(flat[i : i + chunk]) for i in range(0, len(flat), chunk)]
        )

    def fit(self, data: ReplayBuffer | TensorDictBase) -> RNDFitResult:
        """Update the input statistics, train ``epochs`` epochs on all of ``data``, update the error statistics.

        Args:
            data: a TorchRL replay buffer (its whole storage is read) or a
                TensorDict of transitions (any batch dims, flattened in
                storage order) with ``("next", "agent", "observation")`` and
                ``("next", "objects", "observation")``. Transitions already
                seen by an earlier call must come first, unchanged.

        Returns:
            The per-epoch losses (:class:`RNDFitResult`).

        Raises:
            ValueError: on empty data, or data that shrank or was overwritten
                since the last call (the running statistics need an
                append-only buffer).
        """
        flat = self._read(data)
        n = flat.shape[0]
        if n == 0:
            raise ValueError("RNDTrainer.fit: no transitions")
        if n < self.seen:
            raise ValueError(
                f"RNDTrainer.fit: the data shrank ({n} < {self.seen} transitions already seen); "
                "the running statistics need an append-only buffer"
            )
        write_count = getattr(data, "write_count", None) if isinstance(data, ReplayBuffer) else None
        if write_count is not None and write_count > n:
            raise ValueError(
                "RNDTrainer.fit: the replay buffer has overwritten old transitions; the running "
                "statistics need an append-only buffer"
            )
        new = flat[self.seen :]
        if len(new):
            self.rnd.obs_rms.update(new)

        self.rnd.train()
        bs, device = self.batch_size, self.device
        # Epoch means stay on the device until the end: no host sync per step.
        epoch_loss = torch.zeros(self.epochs, device=device)
        steps = 0
        for epoch in range(self.epochs):
            perm = torch.randperm(n, generator=self.generator).to(device)
            total = torch.zeros((), device=device)
            count = 0
            for start in range(0, n, bs):
                batch = flat[perm[start : start + bs]]
                td = TensorDict({"observation": batch}, batch_size=batch.shape[:1])
                loss = self.loss_module(td)["loss_predictor"]
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                total += loss.detach()
                count += 1
            epoch_loss[epoch] = total / count
            steps += count
        self.total_steps += steps

        if len(new):
            self.rnd.error_rms.update(self._errors(new))
        self.seen = n
        return RNDFitResult(loss=epoch_loss.cpu(), num_steps=steps)

    # persistence: TrainerState's state_dict / load_state_dict (the module's weights and
    # statistics are restored with ``rnd.load_state_dict``).
