"""What a free-play iteration logs of its training: losses per member, held-out losses, RND."""

from __future__ import annotations


def train_metrics(result) -> dict[str, float]:
    """Per-member and mean losses of one training call, for the logger."""
    out = {"train/loss": result.train_loss.mean().item(), "train/steps": result.num_steps}
    out.update({f"train/loss_member_{i}": v for i, v in enumerate(result.train_loss.tolist())})
    if result.held_out_loss is not None:
        out["heldout/loss"] = result.held_out_loss.mean().item()
        out.update({f"heldout/loss_member_{i}": v
                    for i, v in enumerate(result.held_out_loss.tolist())})
    return out


def rnd_metrics(result) -> dict[str, float]:
    """The RND module's training of one iteration (none without ``intrinsic_reward=rnd``)."""
    if result is None:
        return {}
    return {"rnd/loss": result.loss[-1].item(), "rnd/steps": result.num_steps}
