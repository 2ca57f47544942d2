"""The paper's names of the free-play methods (the tables' and plots' method column)."""

from __future__ import annotations


def method_name(policy: str, model: str, intrinsic_reward: str = "disagreement") -> str:
    """The paper's name of a free-play method.

    Examples:
        >>> method_name("icem", "gnn"), method_name("icem", "mlp"), method_name("random", "gnn")
        ('CEE-US', 'MLP + iCEM', 'random exploration (GNN)')
        >>> method_name("scripted", "gnn")
        'scripted exploration (GNN)'
        >>> method_name("icem", "gnn", "rnd"), method_name("icem", "mlp", "rnd")
        ('GNN + RND', 'MLP + RND')
    """
    if policy in ("random", "scripted"):
        return f"{policy} exploration ({model.upper()})"
    if intrinsic_reward == "rnd":
        return f"{model.upper()} + RND"
    return "CEE-US" if model == "gnn" else f"{model.upper()} + iCEM"
