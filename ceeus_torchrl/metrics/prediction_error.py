"""Multi-step prediction error of an ensemble world model (paper §D: 50-step error)."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC


@torch.no_grad()
def multistep_prediction_error(model, data: TensorDict, horizon: int = 50) -> dict[str, float]:
    """Cumulative open-loop prediction error of an ensemble over ``horizon`` steps.

    From the start of every ``horizon``-step window of ``data``, each member
    predicts open loop under the real actions. Per step, three errors are
    averaged over windows and members and then summed over the horizon:
    ``"state MSE"`` (all dynamic dims, raw units), ``"obj pos"`` (mean L2 error
    of the object positions) and ``"agent pos"`` (L2 error of the agent
    position); ``"no-change ..."`` gives the same for predicting the start
    state throughout.

    Args:
        model: a ``GNNEnsemble`` / ``MLPEnsemble`` (its ``.module`` is called).
        data: episodes in the collector layout, batch ``[episodes, steps]``,
            with ``("objects", "static")``.
        horizon: window length.

    Returns:
        The errors by name, and ``"windows"``, the number of windows.
    """
    net = model.module
    ep, t_len = data.batch_size
    starts = list(range(0, t_len - horizon + 1, horizon))
    agent0 = torch.cat([data[AGENT_OBS][:, s] for s in starts])  # [W, 4]
    obj0 = torch.cat([data[OBJECTS_OBS][:, s] for s in starts])  # [W, N, 6]
    static = torch.cat([data[OBJECTS_STATIC][:, s] for s in starts])
    actions = torch.cat([data[ACTION][:, s : s + horizon] for s in starts])  # [W, H, 2]
    true_agent = torch.cat(
        [data[("next", *AGENT_OBS)][:, s : s + horizon] for s in starts]
    )
    true_obj = torch.cat(
        [data[("next", *OBJECTS_OBS)][:, s : s + horizon] for s in starts]
    )
    e = net.ensemble_size
    agent = agent0.unsqueeze(1).expand(-1, e, -1)
    objects = obj0.unsqueeze(1).expand(-1, e, -1, -1)
    totals = {"state MSE": 0.0, "obj pos": 0.0, "agent pos": 0.0}
    base = {"state MSE": 0.0, "obj pos": 0.0, "agent pos": 0.0}
    for t in range(horizon):
        agent, objects = net(agent, objects, static, actions[:, t])
        ta, to = true_agent[:, t].unsqueeze(1), true_obj[:, t].unsqueeze(1)
        for store, (pa, po) in (
            (totals, (agent, objects)),
            (base, (agent0.unsqueeze(1), obj0.unsqueeze(1))),
        ):
            sq = torch.cat([(pa - ta).square(), (po - to).square().flatten(-2)], -1)
            store["state MSE"] += sq.mean().item()
            store["obj pos"] += (po[..., :2] - to[..., :2]).norm(dim=-1).mean().item()
            store["agent pos"] += (pa[..., :2] - ta[..., :2]).norm(dim=-1).mean().item()
    return {
        **totals,
        **{f"no-change {k}": v for k, v in base.items()},
        "windows": float(agent0.shape[0]),
    }


__all__ = ["multistep_prediction_error"]
