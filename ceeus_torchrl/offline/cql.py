"""Goal-conditioned CQL with TorchRL's :class:`~torchrl.objectives.CQLLoss` (Table S8a).

:func:`make_cql_loss` builds the goal-conditioned actor (a tanh-Gaussian
:class:`~torchrl.modules.ProbabilisticActor`) and twin Q network
(:class:`~torchrl.modules.ValueOperator`) on the flat state and desired goal
(:mod:`ceeus_torchrl.offline.data`), each a 3 x 256 ReLU MLP by default, and
the loss with Table S8a's settings. The table's names are d3rlpy's; they map
to ``CQLLoss`` as follows:

==========================  ==============================================
Table S8a                   here
==========================  ==============================================
initial temperature 1.0     ``alpha_init=1.0`` (SAC's entropy coefficient)
temp learning rate 1e-4     ``temperature_lr``, the optimiser of ``log_alpha``
conservative weight w       ``min_q_weight = w / 2`` (fixed: α learning
                            rate 0.0, initial α 1.0, so no Lagrange tuning
                            and the α threshold only shifts the loss;
                            CQLLoss sums the two critics' terms where
                            d3rlpy averages them, so w / 2 gives d3rlpy's
                            weight relative to the TD error)
action samples 10           ``num_random=10``
n_critics 2                 CQLLoss's two Q networks, min over both
soft_q_backup No            ``deterministic_backup=True``: no entropy term
                            in the target (d3rlpy also takes the policy's
                            mean action there, CQLLoss a sample:
                            docs/deviations.md D51)
q_func_factory mean         a plain Q value; squared TD error (``l2``)
==========================  ==============================================

:class:`CQLTrainer` holds the three Adam optimisers (actor, critics,
temperature) and the soft target update (``tau``), and takes one gradient
step per batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import CQLLoss, SoftUpdate

from ceeus_torchrl.keys import ACTION
from ceeus_torchrl.offline.data import DESIRED_GOAL, OBSERVATION

__all__ = ["CQLSettings", "CQLTrainer", "make_cql_loss"]


@dataclass
class CQLSettings:
    """CQL's settings; the defaults are Table S8a's.

    Attributes:
        batch_size: transitions per gradient step.
        actor_lr: the actor's Adam learning rate.
        critic_lr: the Q networks' Adam learning rate.
        temperature_lr: the entropy temperature's Adam learning rate.
        initial_temperature: the entropy temperature's start.
        conservative_weight: weight of CQL's conservative term, averaged over the
            two critics (d3rlpy's; ``min_q_weight`` is half of it).
        action_samples: actions sampled per state for the conservative term.
        hidden: width of the actor's and critics' hidden layers.
        layers: number of hidden layers.
        gamma: discount.
        tau: soft target-update rate.
    """

    batch_size: int = 256
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    temperature_lr: float = 1e-4
    initial_temperature: float = 1.0
    conservative_weight: float = 10.0
    action_samples: int = 10
    hidden: int = 256
    layers: int = 3
    gamma: float = 0.99
    tau: float = 0.005

    def __post_init__(self) -> None:
        for name in ("batch_size", "action_samples", "hidden", "layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"CQLSettings.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("actor_lr", "critic_lr", "temperature_lr", "initial_temperature"):
            if not getattr(self, name) > 0:
                raise ValueError(f"CQLSettings.{name} must be > 0, got {getattr(self, name)}")
        if self.conservative_weight < 0:
            raise ValueError(
                f"CQLSettings.conservative_weight must be >= 0, got {self.conservative_weight}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"CQLSettings.gamma must be in (0, 1], got {self.gamma}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"CQLSettings.tau must be in (0, 1], got {self.tau}")


def make_cql_loss(observation_dim: int, goal_dim: int, action_dim: int,
                  settings: CQLSettings | None = None,
                  device: torch.device | str = "cpu") -> CQLLoss:
    """The goal-conditioned actor, twin critics and ``CQLLoss`` (actions in ``[-1, 1]``).

    The actor reads ``observation`` and ``desired_goal`` and writes
    ``action``; its deterministic mode (``ExplorationType.DETERMINISTIC``) is
    the tanh of the Gaussian's mean. ``loss.actor_network`` is the policy.

    Examples:
        >>> from tensordict import TensorDict
        >>> loss = make_cql_loss(4, 2, 2, CQLSettings(hidden=8, layers=1))
        >>> td = TensorDict({"observation": torch.zeros(3, 4), "desired_goal": torch.zeros(3, 2)}, [3])
        >>> loss.actor_network(td)["action"].shape
        torch.Size([3, 2])
    """
    settings = CQLSettings() if settings is None else settings
    cells = [settings.hidden] * settings.layers
    spec = Bounded(-1.0, 1.0, (action_dim,), dtype=torch.float32, device=device)
    trunk = MLP(in_features=observation_dim + goal_dim, out_features=2 * action_dim,
                num_cells=cells, activation_class=nn.ReLU, device=device)
    actor_module = TensorDictSequential(
        TensorDictModule(trunk, in_keys=[OBSERVATION, DESIRED_GOAL], out_keys=["actor_params"]),
        TensorDictModule(NormalParamExtractor(), in_keys=["actor_params"],
                         out_keys=["loc", "scale"]),
    )
    actor = ProbabilisticActor(
        actor_module, in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high, "tanh_loc": False},
        return_log_prob=True)
    critic = ValueOperator(
        MLP(in_features=observation_dim + goal_dim + action_dim, out_features=1, num_cells=cells,
            activation_class=nn.ReLU, device=device),
        in_keys=[OBSERVATION, DESIRED_GOAL, ACTION])
    loss = CQLLoss(
        actor, critic, loss_function="l2", alpha_init=settings.initial_temperature,
        action_spec=spec, min_q_weight=settings.conservative_weight / 2,
        num_random=settings.action_samples, max_q_backup=False, deterministic_backup=True,
        with_lagrange=False, temperature=1.0)
    loss.make_value_estimator(gamma=settings.gamma)
    return loss


class CQLTrainer:
    """Adam for the actor, critics and temperature, and the soft target update.

    Args:
        loss: from :func:`make_cql_loss`.
        settings: the learning rates and ``tau``.

    Examples:
        >>> from tensordict import TensorDict
        >>> loss = make_cql_loss(3, 2, 2, CQLSettings(hidden=8, layers=1))
        >>> batch = TensorDict({"observation": torch.zeros(4, 3), "desired_goal": torch.zeros(4, 2),
        ...     "action": torch.zeros(4, 2), "next": {"observation": torch.zeros(4, 3),
        ...     "desired_goal": torch.zeros(4, 2), "reward": torch.ones(4, 1),
        ...     "done": torch.zeros(4, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
        >>> sorted(CQLTrainer(loss, CQLSettings()).step(batch))[:3]
        ['alpha', 'entropy', 'loss_actor']
    """

    def __init__(self, loss: CQLLoss, settings: CQLSettings) -> None:
        self.loss = loss
        self.target_update = SoftUpdate(loss, tau=settings.tau)
        self.optimizers = {
            "actor": torch.optim.Adam(loss.actor_network_params.flatten_keys().values(),
                                      lr=settings.actor_lr),
            "critic": torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(),
                                       lr=settings.critic_lr),
            "temperature": torch.optim.Adam([loss.log_alpha], lr=settings.temperature_lr),
        }

    def step(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """One gradient step of all three parts on ``batch``; the losses, detached.

        The losses are summed for one backward pass: ``CQLLoss`` detaches
        what each part must not move (the critics in the actor loss, the
        actor in the critics' targets and conservative term).
        """
        out = self.loss(batch)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_cql"] + out["loss_alpha"]
        for optimizer in self.optimizers.values():
            optimizer.zero_grad(set_to_none=True)
        total.backward()
        for optimizer in self.optimizers.values():
            optimizer.step()
        self.target_update.step()
        return {k: v.detach() for k, v in out.items() if k != "loss_actor_bc"}

    def state_dict(self) -> dict[str, Any]:
        """Networks, target networks, temperature and optimisers."""
        return {"loss": self.loss.state_dict(),
                "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        for name, optimizer in self.optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
