"""Prediction errors of an ensemble world model in the state's raw units.

Two measures:

* :func:`multistep_prediction_error`, the paper's model analysis (supplementary
  §D, Fig. S6): from the start state of a window of a held-out episode and its
  real action sequence, the ensemble predicts open loop for ``horizon`` steps
  and the **mean prediction across the members** is compared with the real
  states. The error of a step is the squared error summed over the state's
  dims (per part: agent dims, object dims, all dims), averaged over windows;
  the paper's *cumulative error* is its sum over the horizon. A "predict no
  change" baseline (the start state throughout) is computed alongside.
* :func:`heldout_state_error`, the one-step error of the ensemble-mean
  prediction on a fixed held-out set, as a mean squared error per dim in raw
  units. Unlike the normalised held-out loss it does not depend on the
  normalisers, so it compares runs trained on different data.

The ensemble-mean reading (``prediction="ensemble_mean"``, the default): every
member rolls out its own open-loop trajectory, as the members do when the
planner imagines with them, and the mean over members is compared at each
step. ``prediction="fed_back_mean"`` instead feeds the members' mean back as
the next input of every member; ``prediction="per_member"`` averages each
member's own error (the error of an average member, not of the ensemble).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from torch import nn

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC

PARTS = ("agent", "objects", "all")
"""The parts of the state an error is reported for: agent dims, object dims, all dims."""

PREDICTIONS = ("ensemble_mean", "fed_back_mean", "per_member")
ERRORS = ("squared", "absolute")

Prediction = Literal["ensemble_mean", "fed_back_mean", "per_member"]
ErrorKind = Literal["squared", "absolute"]


@dataclass
class MultistepError:
    """The open-loop errors of :func:`multistep_prediction_error`.

    ``per_step[part]`` is a ``[horizon]`` tensor: at step ``t`` (the
    prediction of the state ``t + 1`` steps after the window start) the
    error summed over the part's dims, averaged over windows.
    ``cumulative[part]`` is its sum over the horizon (the paper's
    cumulative error). ``baseline_*`` are the same for "predict no change".
    """

    horizon: int
    windows: int
    prediction: str
    error: str
    per_step: dict[str, torch.Tensor] = field(default_factory=dict)
    baseline_per_step: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def cumulative(self) -> dict[str, float]:
        """The per-step errors summed over the horizon, per part."""
        return {k: float(v.sum()) for k, v in self.per_step.items()}

    @property
    def baseline_cumulative(self) -> dict[str, float]:
        """The no-change baseline's cumulative errors, per part."""
        return {k: float(v.sum()) for k, v in self.baseline_per_step.items()}

    def as_dict(self) -> dict[str, Any]:
        """Plain numbers and lists (for JSON)."""
        return {
            "horizon": self.horizon, "windows": self.windows, "prediction": self.prediction,
            "error": self.error, "cumulative": self.cumulative,
            "baseline_cumulative": self.baseline_cumulative,
            "per_step": {k: v.tolist() for k, v in self.per_step.items()},
            "baseline_per_step": {k: v.tolist() for k, v in self.baseline_per_step.items()},
        }


def _net(model: nn.Module) -> nn.Module:
    """The tensor-level net: a world model's ``.module``, or the net itself."""
    return getattr(model, "module", model)


def _device(net: nn.Module, fallback: torch.device) -> torch.device:
    param = next(iter(net.parameters()), None)
    return fallback if param is None else param.device


def _predict(net: nn.Module, agent: torch.Tensor, objects: torch.Tensor,
             static: torch.Tensor | None, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # The nets take static object features only when they have any (CONSTRUCTION has none).
    if getattr(net, "static_dim", 0):
        return net(agent, objects, static, action)
    return net(agent, objects, action)


def _part_errors(pred_agent: torch.Tensor, pred_objects: torch.Tensor, true_agent: torch.Tensor,
                 true_objects: torch.Tensor, error: str) -> dict[str, torch.Tensor]:
    """Per-sample errors summed over each part's dims (no reduction over the batch)."""
    fn = torch.square if error == "squared" else torch.abs
    agent = fn(pred_agent - true_agent).sum(-1)
    objects = fn(pred_objects - true_objects).sum((-2, -1))
    return {"agent": agent, "objects": objects, "all": agent + objects}


@torch.no_grad()
def multistep_prediction_error(
    model: nn.Module,
    data: TensorDictBase,
    horizon: int = 50,
    *,
    prediction: Prediction = "ensemble_mean",
    error: ErrorKind = "squared",
    stride: int | None = None,
) -> MultistepError:
    """Open-loop ``horizon``-step prediction error of an ensemble, in raw state units.

    Every window of ``horizon`` steps of every episode (starting every
    ``stride`` steps; default ``horizon``: non-overlapping windows) is
    predicted from its start state under the real actions, all windows in
    one batch.

    Args:
        model: a ``GNNEnsemble`` / ``MLPEnsemble`` (its ``.module`` is
            called) or a tensor-level ensemble net (``net(agent, objects,
            [static,] action)`` in the imagination layout, ``ensemble_size``).
        data: held-out episodes in the collector layout, batch ``[episodes,
            steps]`` (or ``[steps]``, one episode), as ``task.heldout_episodes``
            returns them.
        horizon: steps predicted open loop (the paper: 50).
        prediction: ``"ensemble_mean"`` (each member rolls out its own
            trajectory; their mean is compared at each step: the paper's
            "mean prediction across ensemble members"), ``"fed_back_mean"``
            (the mean is fed back as every member's next input) or
            ``"per_member"`` (each member's own error, averaged over members).
        error: ``"squared"`` (default) or ``"absolute"`` error per dim,
            summed over the part's dims.
        stride: steps between window starts.

    Returns:
        A :class:`MultistepError` with per-step curves and cumulative totals
        for the parts ``agent``, ``objects`` and ``all``, and the "predict no
        change" baseline.

    Raises:
        ValueError: for an unknown ``prediction`` / ``error`` or episodes
            shorter than ``horizon``.

    Examples:
        >>> from ceeus_torchrl.metrics import directed_random_episodes
        >>> from ceeus_torchrl.models import GNNEnsemble
        >>> data = directed_random_episodes(1, seed=3, max_episode_steps=20)
        >>> model = GNNEnsemble(agent_dim=4, object_dim=6, action_dim=2, static_dim=3, hidden=8)
        >>> result = multistep_prediction_error(model, data, horizon=10)
        >>> result.windows, result.per_step["all"].shape, sorted(result.cumulative)
        (2, torch.Size([10]), ['agent', 'all', 'objects'])
    """
    if prediction not in PREDICTIONS:
        raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
    if error not in ERRORS:
        raise ValueError(f"error must be one of {ERRORS}, got {error!r}")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if data.batch_dims == 1:
        data = data.unsqueeze(0)
    if data.batch_dims != 2:
        raise ValueError(f"data must be episodes, batch [episodes, steps], got {tuple(data.batch_size)}")
    steps = data.batch_size[1]
    if steps < horizon:
        raise ValueError(f"the episodes have {steps} steps, fewer than horizon={horizon}")
    stride = horizon if stride is None else int(stride)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    net = _net(model)
    device = _device(net, data.device or torch.device("cpu"))

    # Windows [W = episodes x starts]: start states, actions and true next states.
    starts = torch.arange(0, steps - horizon + 1, stride)
    index = starts[:, None] + torch.arange(horizon)  # [S, H]

    def windows(key) -> torch.Tensor:
        value = data.get(key).to(device)  # [ep, T, ...]
        return value[:, index].flatten(0, 1)  # [W, H, ...]

    actions = windows(ACTION)
    true_agent, true_objects = windows(("next", *AGENT_OBS)), windows(("next", *OBJECTS_OBS))
    agent0, objects0 = windows(AGENT_OBS)[:, 0], windows(OBJECTS_OBS)[:, 0]
    static = (windows(OBJECTS_STATIC)[:, 0] if getattr(net, "static_dim", 0) else None)

    e = int(net.ensemble_size)
    agent = agent0.unsqueeze(1).expand(-1, e, -1)  # [W, E, d_agent]
    objects = objects0.unsqueeze(1).expand(-1, e, -1, -1)  # [W, E, N, d_obj]
    member_static = None if static is None else static.unsqueeze(1).expand(-1, e, -1, -1)
    curves: dict[str, list[torch.Tensor]] = {p: [] for p in PARTS}
    # Tensors only inside the loop: one host sync at the end, not one per step.
    for t in range(horizon):
        agent, objects = _predict(net, agent, objects, member_static, actions[:, t])
        truth_agent, truth_objects = true_agent[:, t], true_objects[:, t]
        if prediction == "per_member":
            errs = _part_errors(agent, objects, truth_agent.unsqueeze(1),
                                truth_objects.unsqueeze(1), error)
            errs = {k: v.mean(1) for k, v in errs.items()}  # over members
        else:
            mean_agent, mean_objects = agent.mean(1), objects.mean(1)
            errs = _part_errors(mean_agent, mean_objects, truth_agent, truth_objects, error)
            if prediction == "fed_back_mean":
                agent = mean_agent.unsqueeze(1).expand(-1, e, -1)
                objects = mean_objects.unsqueeze(1).expand(-1, e, -1, -1)
        for part in PARTS:
            curves[part].append(errs[part].mean(0))  # over windows
    # No change: the start state stays the prediction of every step.
    base = _part_errors(agent0.unsqueeze(1), objects0.unsqueeze(1), true_agent, true_objects, error)
    return MultistepError(
        horizon=horizon, windows=int(actions.shape[0]), prediction=prediction, error=error,
        per_step={p: torch.stack(curves[p]).cpu() for p in PARTS},
        baseline_per_step={p: base[p].mean(0).cpu() for p in PARTS},
    )


HELDOUT_ERROR_KEYS = ("heldout/error_agent", "heldout/error_objects")
"""The keys :func:`heldout_state_error` returns (logged by free play)."""


@torch.no_grad()
def heldout_state_error(model: nn.Module, heldout: TensorDictBase, *,
                        chunk: int = 8192) -> dict[str, float]:
    """One-step error of the ensemble-mean prediction on held-out transitions, in raw units.

    The members' predicted next states are averaged and compared with the
    real next states: the mean squared error per dim, averaged over
    transitions and the part's dims (for the objects: over objects too), in
    the state's own units (metres, radians, ... squared). It does not depend
    on the model's normalisers, so runs with different data compare.

    Args:
        model: a ``GNNEnsemble`` / ``MLPEnsemble`` or a tensor-level ensemble net.
        heldout: transitions of any batch shape: ``heldout_episodes(...)``
            (``[episodes, T]``) or flat ``[N]``.
        chunk: transitions predicted per call (bounds the memory).

    Returns:
        ``{"heldout/error_agent": ..., "heldout/error_objects": ...}``
        (:data:`HELDOUT_ERROR_KEYS`).

    Examples:
        >>> from ceeus_torchrl.metrics import directed_random_episodes
        >>> from ceeus_torchrl.models import GNNEnsemble
        >>> data = directed_random_episodes(1, seed=3, max_episode_steps=5)
        >>> model = GNNEnsemble(agent_dim=4, object_dim=6, action_dim=2, static_dim=3, hidden=8)
        >>> sorted(heldout_state_error(model, data))
        ['heldout/error_agent', 'heldout/error_objects']
    """
    net = _net(model)
    flat = heldout.reshape(-1)
    device = _device(net, flat.device or torch.device("cpu"))
    e = int(net.ensemble_size)
    sums = torch.zeros(2, dtype=torch.float64, device=device)
    for begin in range(0, flat.shape[0], chunk):
        part = flat[begin:begin + chunk]
        agent, objects = part.get(AGENT_OBS).to(device), part.get(OBJECTS_OBS).to(device)
        static = (part.get(OBJECTS_STATIC).to(device).unsqueeze(1).expand(-1, e, -1, -1)
                  if getattr(net, "static_dim", 0) else None)
        pred_agent, pred_objects = _predict(
            net, agent.unsqueeze(1).expand(-1, e, -1), objects.unsqueeze(1).expand(-1, e, -1, -1),
            static, part.get(ACTION).to(device))
        sums[0] += (pred_agent.mean(1) - part.get(("next", *AGENT_OBS)).to(device)).square().sum()
        sums[1] += (pred_objects.mean(1)
                    - part.get(("next", *OBJECTS_OBS)).to(device)).square().sum()
    agent_dims = flat.get(AGENT_OBS)[0].numel()
    object_dims = flat.get(OBJECTS_OBS)[0].numel()  # objects x dims
    n = max(1, flat.shape[0])
    totals = sums.cpu().tolist()
    return {"heldout/error_agent": totals[0] / (n * agent_dims),
            "heldout/error_objects": totals[1] / (n * object_dims)}


def error_table(results: Mapping[str, MultistepError]) -> str:
    """A Markdown table: cumulative error per part for each labelled result, then no change.

    Examples:
        >>> r = MultistepError(2, 1, "ensemble_mean", "squared",
        ...                    {p: torch.ones(2) for p in PARTS}, {p: torch.full((2,), 3.0) for p in PARTS})
        >>> print(error_table({"GNN": r}).splitlines()[2])
        | GNN | 2.0000 | 2.0000 | 2.0000 |
    """
    lines = ["| model | agent | objects | all |", "|---|---|---|---|"]
    for label, r in results.items():
        c = r.cumulative
        lines.append(f"| {label} | " + " | ".join(f"{c[p]:.4f}" for p in PARTS) + " |")
    if results:
        b = next(iter(results.values())).baseline_cumulative
        lines.append("| no change | " + " | ".join(f"{b[p]:.4f}" for p in PARTS) + " |")
    return "\n".join(lines) + "\n"


__all__ = [
    "HELDOUT_ERROR_KEYS",
    "PARTS",
    "MultistepError",
    "error_table",
    "heldout_state_error",
    "multistep_prediction_error",
]
