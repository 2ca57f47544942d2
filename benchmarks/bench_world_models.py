"""GNN world-model forward throughput at the planner's shape, side by side.

Compares, in one run and on the same weights:

* ``edge-list``: the original cee-us formulation (node features gathered per
  edge with an edge index, ``scatter_add_`` for sums and counts, manual
  LayerNorm);
* ``dense factored``: :class:`ceeus_torchrl.models.GNNEnsemble`, eager
  (no autograd: the per-member inference kernels);
* ``dense factored + compile``: the same under ``torch.compile``;

both inside ``GNNEnsembleNet.prepared()`` (folded weights computed once, as
the planner does);

and prints graphs per second, the ratios and the model FLOP rate against the
measured fp32 matmul peak. Default shape: E = 5 members x 128 samples, 4
objects, CONSTRUCTION sizes (agent 10, object 12, action 4, hidden 128).

    python benchmarks/bench_world_models.py --threads 1
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import matmul_peak_gflops, set_threads, time_fn  # noqa: E402

from ceeus_torchrl.models import GNNEnsemble  # noqa: E402
from ceeus_torchrl.models.layers import EnsembleMLP  # noqa: E402


def _manual_mlp(mlp: EnsembleMLP, x: torch.Tensor) -> torch.Tensor:
    """Ensemble MLP with a hand-written LayerNorm, as the original code has it."""
    for i in range(mlp.num_layers):
        lin = mlp.linears[i]
        x = torch.baddbmm(lin.bias.unsqueeze(1), x, lin.weight)
        norm = mlp.norms[i]
        mean = x.mean(-1, keepdim=True)
        var = (x - mean).square().mean(-1, keepdim=True)
        x = (x - mean) / torch.sqrt(var + norm.eps) * norm.weight.unsqueeze(
            1
        ) + norm.bias.unsqueeze(1)
        x = torch.relu(x)
    return torch.baddbmm(mlp.last.bias.unsqueeze(1), x, mlp.last.weight)


class EdgeListGNN:
    """The gather/scatter (edge-list) formulation of the same GNN, on the same weights."""

    def __init__(self, model: GNNEnsemble, num_graphs: int, num_objects: int) -> None:
        net = model.module
        if len(net.edge_mlps) != 1:
            raise ValueError(
                "the edge-list reference implements one round of message passing"
            )
        self.net = net
        n = num_objects
        dev = next(net.parameters()).device
        ii, jj = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
        keep = ii != jj
        offsets = torch.arange(num_graphs).unsqueeze(1) * n
        self.row = (ii[keep].unsqueeze(0) + offsets).reshape(-1).to(dev)
        self.col = (jj[keep].unsqueeze(0) + offsets).reshape(-1).to(dev)
        self.edge_graph = (
            torch.arange(num_graphs).repeat_interleave(n * (n - 1)).to(dev)
        )
        self.node_graph = torch.arange(num_graphs).repeat_interleave(n).to(dev)
        self.b, self.n = num_graphs, n

    def __call__(
        self, agent: torch.Tensor, objects: torch.Tensor, action: torch.Tensor
    ):
        net, b, n = self.net, self.b, self.n
        e = agent.shape[1]
        g = net.agent_norm.normalize(agent).transpose(0, 1)  # [E, B, da]
        x = net.object_norm.normalize(objects).transpose(0, 1).reshape(e, b * n, -1)
        a = net.action_norm.normalize(action).unsqueeze(0).expand(e, b, -1)
        c = torch.cat([g, a], -1)
        edge_in = torch.cat([x[:, self.row], x[:, self.col], c[:, self.edge_graph]], -1)
        msg = _manual_mlp(net.edge_mlps[0], edge_in)  # [E, B*n(n-1), w]
        w = msg.shape[-1]
        row_idx = self.row.view(1, -1, 1).expand(e, -1, w)
        node_sum = torch.zeros(e, b * n, w, device=msg.device).scatter_add_(
            1, row_idx, msg
        )
        node_cnt = torch.zeros(e, b * n, w, device=msg.device).scatter_add_(
            1, row_idx, torch.ones_like(msg)
        )
        m = node_sum / node_cnt.clamp_min(1)
        dx = _manual_mlp(net.node_mlps[0], torch.cat([x, c[:, self.node_graph], m], -1))
        g_idx = self.edge_graph.view(1, -1, 1).expand(e, -1, w)
        glob_sum = torch.zeros(e, b, w, device=msg.device).scatter_add_(1, g_idx, msg)
        glob_cnt = torch.zeros(e, b, w, device=msg.device).scatter_add_(
            1, g_idx, torch.ones_like(msg)
        )
        dg = _manual_mlp(
            net.global_mlp, torch.cat([c, glob_sum / glob_cnt.clamp_min(1)], -1)
        )
        next_g = agent + net.agent_delta_norm.denormalize(dg).transpose(0, 1)
        next_x = objects + net.object_delta_norm.denormalize(dx).view(
            e, b, n, -1
        ).transpose(0, 1)
        return next_g, next_x


def gnn_mflop_per_graph(
    agent: int, obj: int, action: int, hidden: int, n: int, factored: bool
) -> float:
    """Matmul MFLOP per graph (2 per multiply-add; only the GEMMs are counted)."""
    c = agent + action
    w = hidden
    edges = n * (n - 1)
    if factored:
        edge = (
            n * 2 * obj * w + c * w + edges * w * w
        )  # per-node U, V; per-graph K; middle layer per edge
        node = (
            n * (obj * w + w * w + w * w + w * obj) + c * w
        )  # x block, folded message block, middle, out
        glob = c * w + w * w + w * w + w * agent
    else:
        edge = edges * ((2 * obj + c) * w + w * w + w * w)
        node = n * ((obj + c + w) * w + w * w + w * obj)
        glob = (c + w) * w + w * w + w * agent
    return 2 * (edge + node + glob) / 1e6


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--samples", type=int, default=128)
    parser.add_argument("--ensemble", type=int, default=5)
    parser.add_argument("--objects", type=int, default=4)
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-compile", action="store_true")
    args = parser.parse_args(argv)

    threads = set_threads(args.threads)
    dev = torch.device(args.device)
    torch.manual_seed(0)
    da, do, aa = 10, 12, 4
    model = (
        GNNEnsemble(da, do, aa, hidden=args.hidden, ensemble_size=args.ensemble)
        .to(dev)
        .eval()
    )
    for norm in model.module.normalizers().values():
        norm.update(torch.randn(256, norm.dim, device=dev) * 2 + 0.5)
    b, e, n = args.samples, args.ensemble, args.objects
    agent = torch.randn(b, e, da, device=dev)
    objects = torch.randn(b, e, n, do, device=dev)
    action = torch.rand(b, aa, device=dev) * 2 - 1
    edge_list = EdgeListGNN(model, b, n)

    variants = {
        "edge-list (original)": lambda: edge_list(agent, objects, action),
        "dense factored": lambda: model.module(agent, objects, action),
    }
    compile_s = None
    # As in the planner, the dense model runs inside ``prepared()``: its folded
    # inference weights are computed once, not at every step.
    with torch.no_grad(), model.module.prepared():
        if not args.no_compile:
            compiled = torch.compile(model.module, dynamic=False)
            t0 = time.perf_counter()
            compiled(agent, objects, action)
            compile_s = time.perf_counter() - t0
            variants["dense factored + compile"] = lambda: compiled(
                agent, objects, action
            )
        ref = variants["dense factored"]()
        for name, fn in variants.items():
            out = fn()
            err = max((o - r).abs().max().item() for o, r in zip(out, ref, strict=True))
            if err > 1e-4:
                raise RuntimeError(
                    f"{name} disagrees with the dense model by {err:.2e}"
                )
        # round-robin timing so that background load hits every variant alike
        results: dict[str, list[float]] = {k: [] for k in variants}
        for _ in range(3):
            for name, fn in variants.items():
                med, best = time_fn(
                    fn, repeats=max(args.repeats // 3, 3), warmup=2, device=dev
                )
                results[name].append(med)
                results[name].append(best)

    peak_med, peak_best = matmul_peak_gflops(device=dev)
    graphs = b * e
    mf_fact = gnn_mflop_per_graph(da, do, aa, args.hidden, n, factored=True)
    mf_ref = gnn_mflop_per_graph(da, do, aa, args.hidden, n, factored=False)
    print(f"device {dev}, threads {threads}, torch {torch.__version__}")
    print(
        f"shape: E={e} x {b} samples = {graphs} graphs, {n} objects, agent {da}, object {do}, action {aa}, hidden {args.hidden}"
    )
    print(
        f"fp32 mm peak (n=1024): median {peak_med:.0f} GFLOP/s, best {peak_best:.0f} GFLOP/s"
    )
    print(f"MFLOP/graph: per-edge {mf_ref:.3f}, factored {mf_fact:.3f}")
    if compile_s is not None:
        print(f"first torch.compile call: {compile_s:.1f} s")
    base = None
    print(
        f"{'variant':28s} {'ms/step med':>12s} {'(min)':>8s} {'graphs/s':>10s} {'ratio':>7s} {'GFLOP/s*':>9s}"
    )
    for name, samples in results.items():
        meds, bests = samples[0::2], samples[1::2]
        med, best = sorted(meds)[len(meds) // 2], min(bests)
        base = base or med
        gflops = graphs * mf_ref / 1e3 / med
        print(
            f"{name:28s} {med * 1e3:12.2f} {best * 1e3:8.2f} {graphs / med:10.0f} "
            f"{base / med:6.2f}x {gflops:9.1f}"
        )
    print(
        "ratio: speed-up over the edge-list formulation (medians); "
        "GFLOP/s*: the per-edge FLOPs over the time, the same work for every variant"
    )


if __name__ == "__main__":
    main()
