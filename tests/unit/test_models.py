from __future__ import annotations

import inspect
import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC
from ceeus_torchrl.models import (
    EnsembleLayerNorm,
    EnsembleLinear,
    EnsembleMLP,
    EnsembleTrainer,
    EnsembleWorldModel,
    GNNEnsemble,
    GNNEnsembleNet,
    MLPEnsemble,
    MLPEnsembleNet,
    RunningNormalizer,
    build_world_model,
    ensemble_init_,
    load_world_model,
    off_diagonal,
    read_transitions,
    save_world_model,
    training_preset,
)

E = 5


def _randomise(model, seed: int = 0) -> None:
    """Random LayerNorm affines and normaliser statistics, so nothing is trivially 1/0."""
    g = torch.Generator().manual_seed(seed)
    net = model.module
    with torch.no_grad():
        for mod in net.modules():
            if isinstance(mod, EnsembleLayerNorm):
                mod.weight.copy_(1 + 0.3 * torch.randn(mod.weight.shape, generator=g))
                mod.bias.copy_(0.3 * torch.randn(mod.bias.shape, generator=g))
            if isinstance(mod, EnsembleLinear):
                mod.bias.copy_(0.2 * torch.randn(mod.bias.shape, generator=g))
    for norm in net.normalizers().values():
        norm.update(
            1.5 * torch.randn(50, norm.dim, generator=g, dtype=torch.float64) + 0.7
        )


def _state(b, n, model, seed=1, per_member_action=False):
    g = torch.Generator().manual_seed(seed)
    net = model.module
    agent = torch.randn(b, E, net.agent_dim, generator=g)
    objects = torch.randn(b, E, n, net.object_dim, generator=g)
    static = (
        torch.rand(b, n, net.static_dim, generator=g)
        .unsqueeze(1)
        .expand(b, E, n, net.static_dim)
    )
    shape = (b, E, net.action_dim) if per_member_action else (b, net.action_dim)
    action = torch.rand(shape, generator=g) * 2 - 1
    return agent, objects, static, action


# ----------------------------------------------------------------- layers
def test_ensemble_linear_matches_member_loop():
    layer = EnsembleLinear(7, 3, ensemble_size=E)
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(E, 4, 2, 7)
    out = layer(x)
    for m in range(E):
        ref = x[m] @ layer.weight[m] + layer.bias[m]
        torch.testing.assert_close(out[m], ref)


def test_layer_norm_per_member_affine():
    norm = EnsembleLayerNorm(6, ensemble_size=E)
    with torch.no_grad():
        norm.weight.normal_()
        norm.bias.normal_()
    x = torch.randn(E, 3, 6)
    out = norm(x)
    for m in range(E):
        ref = torch.nn.functional.layer_norm(
            x[m], (6,), norm.weight[m], norm.bias[m], 1e-5
        )
        torch.testing.assert_close(out[m], ref)


def test_init_truncated_and_untruncated():
    torch.manual_seed(0)
    w = ensemble_init_(torch.empty(E, 100, 400), "truncated_normal")  # the paper's text
    std = 1 / (2 * 100**0.5)
    assert w.abs().max() <= 2 * std + 1e-7
    assert (
        abs(w.std().item() - std * 0.88) < 0.05 * std
    )  # truncation at 2 sigma shrinks std to 0.88
    w2 = ensemble_init_(torch.empty(E, 100, 400), "original_untruncated")
    assert w2.abs().max() > 2 * std
    assert abs(w2.std().item() - std) < 0.02 * std
    with pytest.raises(ValueError, match="init"):
        ensemble_init_(torch.empty(E, 3, 3), "xavier")


def test_default_init_is_the_original_untruncated():
    """The default init is the original code's (behind the published numbers), everywhere."""
    from ceeus_torchrl.models.layers import DEFAULT_INIT

    assert DEFAULT_INIT == "original_untruncated"
    torch.manual_seed(0)
    default = ensemble_init_(torch.empty(E, 100, 400))
    torch.manual_seed(0)
    torch.testing.assert_close(
        default, ensemble_init_(torch.empty(E, 100, 400), "original_untruncated")
    )
    for cls in (EnsembleLinear, EnsembleMLP, GNNEnsemble, GNNEnsembleNet, MLPEnsemble,
                MLPEnsembleNet):
        assert inspect.signature(cls).parameters["init"].default == DEFAULT_INIT, cls
    assert GNNEnsemble(4, 6, 2, hidden=8).config["init"] == "original_untruncated"
    assert MLPEnsemble(4, 6, 2, 3, hidden=8).config["init"] == "original_untruncated"
    truncated = GNNEnsemble(4, 6, 2, hidden=8, init="truncated_normal")
    assert truncated.config["init"] == "truncated_normal"


def test_mlp_layer_structure():
    mlp = EnsembleMLP(5, 16, 3, num_layers=2, ensemble_size=E)
    assert len(mlp.linears) == 3 and len(mlp.norms) == 2
    assert tuple(mlp.first.weight.shape) == (E, 5, 16)
    assert mlp(torch.randn(E, 9, 5)).shape == (E, 9, 3)


# ------------------------------------------------------------- normaliser
@pytest.mark.parametrize("ddof", [0, 1])
def test_running_normalizer_is_exact(ddof):
    torch.manual_seed(0)
    data = (
        torch.randn(1000, 3, dtype=torch.float64) * torch.tensor([1.0, 5.0, 1e-8]) + 3
    )
    norm = RunningNormalizer(3, ddof=ddof)
    for chunk in data.split([1, 10, 289, 700]):
        norm.update(chunk)
    torch.testing.assert_close(norm.mean, data.mean(0))
    torch.testing.assert_close(norm.std, data.std(0, correction=ddof))
    assert norm.scale[2] == 1.0  # std < 1e-6 -> 1
    torch.testing.assert_close(
        norm.normalize(data.float())[:, :2].mean(0), torch.zeros(2), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(
        norm.denormalize(norm.normalize(data.float())), data.float()
    )


def test_normalizer_count_init_reproduces_original_running_sums():
    torch.manual_seed(1)
    data = torch.randn(40, 2, dtype=torch.float64) + 2
    norm = RunningNormalizer(2, count_init=1)
    norm.update(data[:13])
    norm.update(data[13:])
    count = 1 + 40
    mean = data.sum(0) / count
    std = (data.square().sum(0) / count - mean.square()).sqrt()
    torch.testing.assert_close(norm.mean, mean)
    torch.testing.assert_close(norm.std, std)


def test_normalizer_stats_in_state_dict():
    norm = RunningNormalizer(2)
    norm.update(torch.randn(10, 2) * 3)
    other = RunningNormalizer(2)
    other.load_state_dict(norm.state_dict())
    torch.testing.assert_close(other.scale, norm.scale)
    assert set(norm.state_dict()) == {"count", "mean", "m2", "loc", "scale"}


# -------------------------------------------------------------------- GNN
def _reference_gnn(net, agent, objects, static, action):
    """Plain per-edge CEE-US GNN (docs/method.md) on the same parameters, member loop."""
    outs_g, outs_x = [], []
    b, e, n, _ = objects.shape
    if action.dim() == 2:
        action = action.unsqueeze(1).expand(b, e, -1)

    def mlp(m_layers, member, h):
        for i in range(m_layers.num_layers):
            lin = m_layers.linears[i]
            h = h @ lin.weight[member] + lin.bias[member]
            ln = m_layers.norms[i]
            h = torch.nn.functional.layer_norm(
                h, (h.shape[-1],), ln.weight[member], ln.bias[member], ln.eps
            )
            h = torch.relu(h)
        last = m_layers.last
        return h @ last.weight[member] + last.bias[member]

    for m in range(e):
        g = net.agent_norm.normalize(agent[:, m])
        x = net.object_norm.normalize(objects[:, m])
        if net.static_norm is not None:
            x = torch.cat([x, net.static_norm.normalize(static[:, m])], -1)
        a = net.action_norm.normalize(action[:, m])
        c = torch.cat([g, a], -1)
        for edge, node in zip(net.edge_mlps, net.node_mlps, strict=True):
            msgs = torch.zeros(b, n, edge.last.out_features)
            all_edges = []
            for i in range(n):
                per_i = []
                for j in range(n):
                    if i == j:
                        continue
                    per_i.append(mlp(edge, m, torch.cat([x[:, i], x[:, j], c], -1)))
                if per_i:
                    msgs[:, i] = torch.stack(per_i, 0).mean(0)
                all_edges += per_i
            ebar = (
                torch.stack(all_edges, 0).mean(0)
                if all_edges
                else torch.zeros(b, edge.last.out_features)
            )
            x = torch.stack(
                [
                    mlp(node, m, torch.cat([x[:, i], c, msgs[:, i]], -1))
                    for i in range(n)
                ],
                1,
            )
        dg = mlp(net.global_mlp, m, torch.cat([c, ebar], -1))
        outs_g.append(agent[:, m] + net.agent_delta_norm.denormalize(dg))
        outs_x.append(objects[:, m] + net.object_delta_norm.denormalize(x))
    return torch.stack(outs_g, 1), torch.stack(outs_x, 1)


def test_off_diagonal():
    t = torch.arange(16).view(4, 4, 1)
    got = off_diagonal(t).squeeze(-1)
    ref = torch.stack(
        [torch.cat([t[i, :i], t[i, i + 1 :]]).squeeze(-1) for i in range(4)]
    )
    assert torch.equal(got, ref)


@pytest.mark.parametrize("n", [1, 2, 4])
@pytest.mark.parametrize("rounds", [1, 2])
def test_dense_factored_gnn_equals_per_edge_reference(n, rounds):
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16, message_passing_rounds=rounds)
    _randomise(model)
    agent, objects, static, action = _state(3, n, model)
    got = model.module(agent, objects, static, action)
    ref = _reference_gnn(model.module, agent, objects, static, action)
    for a, b in zip(got, ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_gnn_permutation_equivariant():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    _randomise(model)
    agent, objects, static, action = _state(5, 4, model)
    perm = torch.tensor([2, 0, 3, 1])
    g1, x1 = model.module(agent, objects, static, action)
    g2, x2 = model.module(agent, objects[:, :, perm], static[:, :, perm], action)
    torch.testing.assert_close(g1, g2, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(x1[:, :, perm], x2, atol=1e-5, rtol=1e-5)


def test_gnn_built_for_four_runs_on_two_and_six():
    model = GNNEnsemble.preset("construction", hidden=32)
    for n in (2, 6):
        agent, objects, static, action = _state(3, n, model)
        g, x = model.module(agent, objects, action)
        assert g.shape == (3, E, 10) and x.shape == (3, E, n, 12)
        assert torch.isfinite(x).all()


def test_members_differ_and_shared_action_broadcasts():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    agent, objects, static, action = _state(2, 3, model)
    agent = agent[:, :1].expand_as(agent)
    objects = objects[:, :1].expand_as(objects)
    g, x = model.module(agent, objects, static, action)
    assert (x[:, 0] - x[:, 1]).abs().max() > 1e-4
    assert (g[:, 0] - g[:, 1]).abs().max() > 1e-4
    g2, x2 = model.module(agent, objects, static, action.unsqueeze(1).expand(2, E, 2))
    torch.testing.assert_close(g, g2)
    torch.testing.assert_close(x, x2)
    # static without the member dim is broadcast as well
    g3, _ = model.module(agent, objects, static[:, 0], action)
    torch.testing.assert_close(g, g3)


def test_prediction_is_input_plus_denormalised_delta():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    _randomise(model)
    net = model.module
    agent, objects, static, action = _state(2, 3, model, per_member_action=True)
    g, x = net(agent, objects, static, action)
    flat = [t.transpose(0, 1).contiguous() for t in (agent, objects, static, action)]
    dg, dx = net.predict_normalized_deltas(*flat)
    torch.testing.assert_close(
        g, agent + net.agent_delta_norm.denormalize(dg).transpose(0, 1)
    )
    torch.testing.assert_close(
        x, objects + net.object_delta_norm.denormalize(dx).transpose(0, 1)
    )
    # zero output layers and zero-mean delta stats: the model predicts "no change"
    with torch.no_grad():
        for mlp in [*net.node_mlps, net.global_mlp]:
            mlp.last.weight.zero_()
            mlp.last.bias.zero_()
    net.agent_delta_norm.reset()
    net.object_delta_norm.reset()
    g, x = net(agent, objects, static, action)
    torch.testing.assert_close(g, agent)
    torch.testing.assert_close(x, objects)


def test_tensordict_module_keys_and_layout():
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    assert model.in_keys == [AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC, ACTION]
    assert model.out_keys == [AGENT_OBS, OBJECTS_OBS]
    assert GNNEnsemble(10, 12, 4, hidden=8).in_keys == [AGENT_OBS, OBJECTS_OBS, ACTION]
    agent, objects, static, action = _state(3, 4, model)
    td = TensorDict(
        {
            AGENT_OBS: agent,
            OBJECTS_OBS: objects,
            OBJECTS_STATIC: static,
            ACTION: action,
        },
        [3],
    )
    out = model(td.clone())
    g, x = model.module(agent, objects, static, action)
    torch.testing.assert_close(out[AGENT_OBS], g)
    torch.testing.assert_close(out[OBJECTS_OBS], x)


def test_bad_shapes_raise_clear_errors():
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    agent, objects, static, action = _state(3, 4, model)
    with pytest.raises(ValueError, match="agent must be"):
        model.module(agent[:, :3], objects, static, action)
    with pytest.raises(ValueError, match="expects"):
        model.module(agent, objects, action)
    with pytest.raises(ValueError, match="action"):
        model.module(agent, objects, static, action[:, :1])


def test_mlp_ensemble_fixed_object_count():
    model = MLPEnsemble.preset("playground", num_objects=4, hidden=32)
    assert model.module.mlp.num_layers == 3 and not len(model.module.mlp.norms)
    agent, objects, static, action = _state(3, 4, model)
    g, x = model.module(agent, objects, static, action)
    assert g.shape == agent.shape and x.shape == objects.shape
    assert (x[:, 0] - x[:, 1]).abs().max() > 1e-5
    agent, objects, static, action = _state(3, 6, model)
    with pytest.raises(ValueError, match="built for 4 objects"):
        model.module(agent, objects, static, action)


def test_wrappers_take_their_nets_signature():
    for wrapper, net_class in ((GNNEnsemble, GNNEnsembleNet), (MLPEnsemble, MLPEnsembleNet)):
        assert issubclass(wrapper, EnsembleWorldModel) and wrapper.net_class is net_class
        assert inspect.signature(wrapper) == inspect.signature(net_class)
    gnn = GNNEnsemble(4, 6, 2, 3, 8, 1, 3, 2, layer_norm_eps=1e-3)
    assert isinstance(gnn.module, GNNEnsembleNet) and gnn.ensemble_size == 3
    assert gnn.config["message_passing_rounds"] == 2 and gnn.config["layer_norm_eps"] == 1e-3
    mlp = MLPEnsemble(4, 6, 2, 3, 0, 8, 2, 4, activation="relu")
    assert mlp.num_objects == 3 and mlp.ensemble_size == 4
    assert mlp.in_keys == [AGENT_OBS, OBJECTS_OBS, ACTION]
    with pytest.raises(TypeError):
        GNNEnsemble(4, 6, 2, hiden=8)


def test_saved_config_layout_is_unchanged():
    """Configs as checkpoints store them (this layout must keep loading)."""
    gnn = {
        "class": "GNNEnsemble", "agent_dim": 4, "object_dim": 6, "action_dim": 2,
        "static_dim": 3, "hidden": 8, "num_layers": 2, "ensemble_size": 5,
        "message_passing_rounds": 1, "init": "truncated_normal", "layer_norm_eps": 1e-5,
        "normalizer_count_init": 0, "normalizer_ddof": 0,
    }
    mlp = {
        "class": "MLPEnsemble", "agent_dim": 4, "object_dim": 6, "action_dim": 2,
        "num_objects": 4, "static_dim": 3, "hidden": 8, "num_layers": 3,
        "ensemble_size": 5, "activation": "silu", "layer_norm": False,
        "init": "truncated_normal", "normalizer_count_init": 0, "normalizer_ddof": 0,
    }
    for config in (gnn, mlp):
        model = build_world_model(config)
        assert model.config == config
        assert list(model.config) == list(config)


@pytest.mark.parametrize("kind", ["gnn", "mlp"])
def test_model_presets_use_the_paper_widths(kind):
    wrapper = GNNEnsemble if kind == "gnn" else MLPEnsemble
    for env in ("playground", "construction"):
        model = wrapper.preset(env, ensemble_size=2)
        assert model.config["hidden"] == training_preset(env, kind).hidden
        assert model.ensemble_size == 2
    assert MLPEnsemble.preset("playground").num_objects == 4
    with pytest.raises(ValueError, match="env must be one of"):
        wrapper.preset("mars")


# --------------------------------------------------------------- training
def _synthetic_transitions(num: int, n: int = 3, seed: int = 0) -> TensorDict:
    """PLAYGROUND-like data: a damped point agent pushes discs (smooth soft contact) that glide."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(num, 2, generator=g) * 3 - 1.5
    vel = torch.randn(num, 2, generator=g)
    obj_pos = torch.rand(num, n, 2, generator=g) * 3 - 1.5
    obj_vel = torch.randn(num, n, 2, generator=g) * 0.3
    theta = torch.randn(num, n, 1, generator=g)
    action = torch.rand(num, 2, generator=g) * 2 - 1
    dt = 0.04
    new_vel = vel + dt * (100 * action - 50 * vel) / 4.2
    new_pos = pos + dt * new_vel
    diff = obj_pos - new_pos.unsqueeze(1)
    push = 2.0 * diff * torch.exp(-diff.square().sum(-1, keepdim=True))
    new_obj_vel = 0.95 * obj_vel + push
    new_obj_pos = obj_pos + dt * new_obj_vel
    objects = torch.cat([obj_pos, theta, obj_vel, torch.zeros(num, n, 1)], -1)
    next_objects = torch.cat(
        [new_obj_pos, theta, new_obj_vel, torch.zeros(num, n, 1)], -1
    )
    static = torch.rand(n, 3, generator=g).expand(num, n, 3)
    return TensorDict(
        {
            AGENT_OBS: torch.cat([pos, vel], -1),
            OBJECTS_OBS: objects,
            OBJECTS_STATIC: static,
            ACTION: action,
            ("next", *AGENT_OBS): torch.cat([new_pos, new_vel], -1),
            ("next", *OBJECTS_OBS): next_objects,
        },
        [num],
    )


def _no_change_loss(trainer, data):
    trans = read_transitions(data, static=True)
    tg, tx = trainer.net.normalized_targets(
        trans.agent, trans.objects, trans.next_agent, trans.next_objects
    )
    zg = trainer.net.agent_delta_norm.normalize(torch.zeros_like(tg))
    zx = trainer.net.object_delta_norm.normalize(torch.zeros_like(tx))
    dims = tg.shape[-1] + tx.shape[-2] * tx.shape[-1]
    return (
        (zg - tg).square().sum(-1) + (zx - tx).square().flatten(-2).sum(-1)
    ).mean() / dims


def test_training_grows_buffer_and_persists_optimizer(tmp_path):
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
    data = _synthetic_transitions(600)
    buffer.extend(data[:200])
    trainer = EnsembleTrainer(model, lr=1e-3, epochs=2, batch_size=50, seed=0)
    res = trainer.fit(buffer)
    assert (
        res.train_loss.shape == (E,)
        and res.num_steps == 2 * 4
        and res.num_transitions == 200
    )
    step_after_first = trainer.optimizer.state_dict()["state"][0]["step"].item()
    buffer.extend(data[200:])
    res2 = trainer.fit(
        buffer, held_out=_synthetic_transitions(100, seed=1), held_out_every_epoch=True
    )
    assert res2.num_transitions == 600 and res2.held_out_loss.shape == (E,)
    assert res2.held_out_loss_per_epoch.shape == (2, E)
    assert (
        trainer.optimizer.state_dict()["state"][0]["step"].item()
        == step_after_first + 2 * 12
    )
    # running normaliser statistics equal those of all data seen
    torch.testing.assert_close(
        model.module.agent_norm.mean, data[AGENT_OBS].double().mean(0)
    )
    obj = data[OBJECTS_OBS].reshape(-1, 6).double()
    torch.testing.assert_close(model.module.object_norm.mean, obj.mean(0))
    delta = (data[("next", *OBJECTS_OBS)] - data[OBJECTS_OBS]).reshape(-1, 6).double()
    torch.testing.assert_close(
        model.module.object_delta_norm.std, delta.std(0, correction=0)
    )
    # full-buffer mode recomputes the same statistics
    full = EnsembleTrainer(
        GNNEnsemble(4, 6, 2, static_dim=3, hidden=16),
        normalizer_mode="full_buffer",
        epochs=0,
    )
    full.fit(buffer)
    torch.testing.assert_close(full.net.object_norm.mean, model.module.object_norm.mean)


def test_training_reports_missing_keys():
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    data = _synthetic_transitions(20).exclude(("next", *AGENT_OBS))
    with pytest.raises(KeyError, match="collector layout"):
        EnsembleTrainer(model, epochs=1).fit(data)


def test_training_beats_no_change_baseline_synthetic():
    torch.manual_seed(0)
    # The 0.3 margin was set for this seed under the paper's truncated init.
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=32, init="truncated_normal")
    trainer = EnsembleTrainer(
        model, lr=3e-3, weight_decay=0.0, epochs=8, batch_size=125, seed=0
    )
    train, held = _synthetic_transitions(3000), _synthetic_transitions(500, seed=1)
    res = trainer.fit(train, held_out=held)
    baseline = _no_change_loss(trainer, held)
    assert res.held_out_loss.max() < 0.3 * baseline, (res.held_out_loss, baseline)
    assert res.train_loss_per_epoch[-1].mean() < res.train_loss_per_epoch[0].mean()


@pytest.mark.parametrize("kind", ["gnn", "mlp"])
def test_trainer_preset_applies_the_normalizer_mode(kind):
    """The recipe's normaliser modes: running on PLAYGROUND, full buffer on CONSTRUCTION."""
    expected = {"playground": "running", "construction": "full_buffer"}
    for env, mode in expected.items():
        preset = training_preset(env, kind)
        assert preset.normalizer_mode == mode
        wrapper = GNNEnsemble if kind == "gnn" else MLPEnsemble
        model = wrapper.preset(env, hidden=8)
        trainer = EnsembleTrainer.preset(model, env)
        assert trainer.normalizer_mode == mode
        assert trainer.hparams == preset.trainer_kwargs()
        assert EnsembleTrainer.preset(model.module, env).normalizer_mode == mode
        assert EnsembleTrainer.preset(model, env, normalizer_mode="running").normalizer_mode == "running"
    # The mode changes what fit() does: full_buffer forgets the old statistics.
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    trainer = EnsembleTrainer.preset(model, "construction", epochs=0)
    trainer.fit(_synthetic_transitions(50, seed=0))
    second = _synthetic_transitions(50, seed=1)
    trainer.fit(second)
    torch.testing.assert_close(
        model.module.agent_norm.mean, second[AGENT_OBS].double().mean(0)
    )


def test_training_presets_match_the_paper():
    """Tables S2/S7 (the recipes read their model sizes from these presets)."""
    paper = {
        ("gnn", "playground"): (64, 1e-4, 5e-5, 125, 25),
        ("gnn", "construction"): (128, 1e-5, 1e-3, 125, 25),
        ("mlp", "playground"): (128, 1e-4, 5e-5, 128, 50),
        ("mlp", "construction"): (256, 1e-4, 5e-5, 256, 50),
    }
    for (kind, env), values in paper.items():
        p = training_preset(env, kind)
        assert (p.hidden, p.lr, p.weight_decay, p.batch_size, p.epochs) == values
        assert p.adam_eps == 1e-4
    with pytest.raises(ValueError, match="model must be one of"):
        training_preset("playground", "transformer")
    with pytest.raises(AttributeError):
        training_preset("playground").lr = 1.0  # frozen


def _playground_transitions(episodes: int, seed: int) -> TensorDict:
    from torchrl.envs.utils import step_mdp

    from ceeus_torchrl.envs import PlaygroundEnv

    env = PlaygroundEnv(seed=seed)
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(episodes):
        # sticky random actions (held for 10 steps) so that the agent travels and hits objects
        acts = (
            (torch.rand(20, 1, 2, generator=g) * 2 - 1)
            .expand(20, 10, 2)
            .reshape(200, 2)
        )
        td = env.reset()
        steps = []
        for t in range(env.max_episode_steps):
            td.set(ACTION, acts[t % 200])
            td = env.step(td)
            steps.append(td.exclude("success", ("next", "success")))
            td = step_mdp(td)
        out.append(torch.stack(steps))
    return torch.cat(out)


@pytest.mark.slow
def test_training_beats_no_change_baseline_playground():
    pytest.importorskip("mujoco")
    try:
        from ceeus_torchrl.envs import PlaygroundEnv  # noqa: F401
    except ImportError:
        pytest.skip("PlaygroundEnv not available")
    torch.manual_seed(0)
    train, held = (
        _playground_transitions(12, seed=0),
        _playground_transitions(3, seed=1),
    )
    model = GNNEnsemble.preset("playground", hidden=32)
    trainer = EnsembleTrainer(model, lr=2e-3, weight_decay=0.0, epochs=15, seed=0)
    res = trainer.fit(train, held_out=held)
    baseline = _no_change_loss(trainer, held)
    print("held-out", res.held_out_loss.tolist(), "no-change", float(baseline))
    assert res.held_out_loss.max() < 0.5 * baseline, (res.held_out_loss, baseline)


# ------------------------------------------------------------- checkpoint
def test_save_load_roundtrip(tmp_path):
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    trainer = EnsembleTrainer(model, epochs=1, batch_size=50, seed=0)
    trainer.fit(_synthetic_transitions(100))
    path = save_world_model(
        tmp_path / "ckpt" / "model.pt", model, trainer, extra={"iteration": 3}
    )
    assert os.listdir(path.parent) == ["model.pt"]  # no temp file left behind
    raw = torch.load(path, weights_only=True)
    assert raw["config"] == model.config and "optimizer" in raw["trainer"]

    loaded = load_world_model(path)
    assert loaded.checkpoint_extra == {"iteration": 3}
    agent, objects, static, action = _state(2, 4, model)
    for a, b in zip(
        model.module(agent, objects, static, action),
        loaded.module(agent, objects, static, action),
        strict=True,
    ):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(
        loaded.module.object_norm.scale, model.module.object_norm.scale
    )

    fresh = build_world_model(model.config)
    fresh_trainer = EnsembleTrainer(fresh, epochs=1, batch_size=50)
    load_world_model(path, fresh, fresh_trainer)
    assert fresh_trainer.seen == 100
    s1, s2 = trainer.optimizer.state_dict(), fresh_trainer.optimizer.state_dict()
    torch.testing.assert_close(s1["state"][0]["exp_avg"], s2["state"][0]["exp_avg"])

    with pytest.raises(ValueError, match="hidden"):
        load_world_model(path, GNNEnsemble(4, 6, 2, static_dim=3, hidden=32))
    with pytest.raises(ValueError, match="class"):
        load_world_model(
            path, MLPEnsemble(4, 6, 2, num_objects=4, static_dim=3, hidden=16)
        )


def test_load_checks_env_object_count_and_corrupt_files(tmp_path):
    """load_world_model refuses a model of another env, an MLP for a new count and a bad file."""
    mlp = MLPEnsemble(4, 6, 2, num_objects=4, static_dim=3, hidden=16)
    path = save_world_model(tmp_path / "mlp.pt", mlp, extra={"env": "playground"})
    assert load_world_model(path, env="playground", num_objects=4).num_objects == 4
    with pytest.raises(ValueError, match="trained in 'playground', not in 'construction'"):
        load_world_model(path, env="construction")
    with pytest.raises(ValueError, match="exactly 4 objects"):
        load_world_model(path, num_objects=6)
    gnn = save_world_model(tmp_path / "gnn.pt", GNNEnsemble(4, 6, 2, static_dim=3, hidden=16))
    assert load_world_model(gnn, num_objects=6) is not None  # any count
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        load_world_model(bad)


def test_no_grad_fast_path_equals_autograd_path():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    _randomise(model)
    agent, objects, static, action = _state(3, 4, model)
    with torch.no_grad():
        fast = model.module(agent, objects, static, action)
    slow = model.module(agent, objects, static, action)
    assert slow[0].requires_grad
    for a, b in zip(fast, slow, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.slow
def test_compiled_gnn_matches_eager():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    _randomise(model)
    agent, objects, static, action = _state(2, 3, model)
    compiled = torch.compile(model.module, dynamic=False)
    with torch.no_grad():
        for a, b in zip(
            compiled(agent, objects, static, action),
            model.module(agent, objects, static, action),
            strict=True,
        ):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("n", [1, 2, 4])
@pytest.mark.parametrize("rounds", [1, 2])
@pytest.mark.parametrize("prepared", [False, True])
def test_inference_kernels_equal_per_edge_reference(n, rounds, prepared):
    """The no-grad per-member kernels (and the prepared weights) keep the maths."""
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16, message_passing_rounds=rounds)
    _randomise(model)
    net = model.module
    agent, objects, static, action = _state(3, n, model)
    with torch.no_grad():
        ref = _reference_gnn(net, agent, objects, static, action)
        if prepared:
            with net.prepared():
                got = net(agent, objects, static, action)
                again = net(agent, objects, static, action)
            for a, b in zip(got, again, strict=True):
                assert torch.equal(a, b)
        else:
            got = net(agent, objects, static, action)
    for a, b in zip(got, ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_prepared_weights_follow_in_place_updates():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    _randomise(model)
    net = model.module
    agent, objects, static, action = _state(3, 4, model)
    with torch.no_grad():
        before = net(agent, objects, static, action)
        with net.prepared():
            with net.prepared():  # nesting reuses the same weights
                torch.testing.assert_close(net(agent, objects, static, action), before)
                cached = net._prepared.weights
            assert cached is not None and net._prepared.weights is cached
            # An in-place update (optimiser step, load_state_dict) invalidates them.
            net.edge_mlps[0].last.weight.mul_(1.5)
            net.node_mlps[0].first.bias.add_(0.1)
            inside = net(agent, objects, static, action)
            assert net._prepared.weights is not cached
        assert net._prepared.weights is None
        after = net(agent, objects, static, action)
    for a, b in zip(inside, after, strict=True):
        torch.testing.assert_close(a, b)
    assert not torch.allclose(inside[1], before[1])
    # With autograd the prepared weights are never used.
    with net.prepared():
        grad_out = net(agent, objects, static, action)
    assert grad_out[0].requires_grad
    for a, b in zip(grad_out, after, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.slow
def test_compiled_gnn_with_prepared_weights_matches_eager():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8, message_passing_rounds=2)
    _randomise(model)
    agent, objects, static, action = _state(2, 3, model)
    net = model.module
    compiled = torch.compile(net, dynamic=False)
    with torch.no_grad():
        ref = net(agent, objects, static, action)
        for _ in range(2):  # a fresh set of prepared weights per block
            with net.prepared():
                got = compiled(agent, objects, static, action)
            for a, b in zip(got, ref, strict=True):
                torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
        # bfloat16 GEMMs: compiled and eager round alike.
        with net.prepared(matmul_dtype=torch.bfloat16):
            eager_low = net(agent, objects, static, action)
            got = compiled(agent, objects, static, action)
        for a, b in zip(got, eager_low, strict=True):
            torch.testing.assert_close(a, b, atol=2e-2, rtol=2e-2)


@pytest.mark.parametrize("rounds", [1, 2])
def test_bfloat16_matmuls_stay_close_to_float32(rounds):
    """prepared(matmul_dtype=bfloat16) rounds the hidden GEMMs only: ~0.4 % error."""
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=32, message_passing_rounds=rounds)
    _randomise(model)
    net = model.module
    agent, objects, static, action = _state(16, 4, model)
    with torch.no_grad():
        with net.prepared():
            ref = net(agent, objects, static, action)
        with net.prepared(matmul_dtype=torch.bfloat16):
            low = net(agent, objects, static, action)
            assert net._prepared.weights["members"][0]["rounds"][0]["w_m"].dtype == torch.bfloat16
            with net.prepared():  # an inner block keeps the outer precision
                assert torch.equal(net(agent, objects, static, action)[1], low[1])
            with pytest.raises(ValueError, match="nested"):
                with net.prepared(matmul_dtype=torch.float16):
                    pass
    for r, lo, inp in zip(ref, low, (agent, objects), strict=True):
        assert lo.dtype == torch.float32
        delta = (r - inp).abs().mean()
        err = (lo - r).abs().mean()
        assert 0 < err < 0.02 * delta
    with pytest.raises(ValueError, match="floating"):
        with net.prepared(matmul_dtype=torch.int8):
            pass


def test_the_robodesk_gnn_trains_as_the_original():
    """robodesk/common/gnn_ensemble.yaml: width 256, batch 250, 20 epochs, running stats."""
    from ceeus_torchrl.models import training_preset

    p = training_preset("robodesk", "gnn")
    assert (p.hidden, p.batch_size, p.epochs, p.normalizer_mode, p.lr, p.weight_decay) == (
        256, 250, 20, "running", 1e-5, 1e-3)


def test_the_robodesk_mlp_is_the_originals():
    """robodesk/common/mlp_ensemble.yaml: 4 x 1024 SiLU, lr 1e-4, decay 5e-5, batch 256,
    50 epochs, running normaliser; the recipe's model_preset and MLPEnsemble.preset agree."""
    from helpers import load_config

    from ceeus_torchrl.models import MLPEnsemble, training_preset

    p = training_preset("robodesk", "mlp")
    assert (p.hidden, p.num_layers, p.lr, p.weight_decay, p.batch_size, p.epochs,
            p.normalizer_mode) == (1024, 4, 1e-4, 5e-5, 256, 50, "running")
    cfg = load_config("cee_us", "env=robodesk", "model=mlp")
    assert (cfg.model.hidden, cfg.model.num_layers, cfg.model.train.batch_size) == (1024, 4, 256)
    model = MLPEnsemble.preset("robodesk", ensemble_size=2)
    assert (model.config["hidden"], model.config["num_layers"]) == (1024, 4)
    assert training_preset("construction", "mlp").num_layers is None  # the kind's default, 3
    assert load_config("cee_us", "env=construction", "model=mlp").model.num_layers == 3


def test_weights_stored_in_half_precision_load_back_into_the_same_model(tmp_path):
    """save_world_model(weights_dtype=float16): half the file, the normalisers exact, the
    predictions within float16 rounding of the original's."""
    from ceeus_torchrl.models import load_world_model, save_world_model

    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=64)
    model.module.agent_norm.update(torch.randn(50, 4) * 3)
    full = save_world_model(tmp_path / "full.pt", model, extra={"env": "playground"})
    half = save_world_model(tmp_path / "half.pt", model, extra={"env": "playground"},
                            weights_dtype=torch.float16)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    loaded = load_world_model(half)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    torch.testing.assert_close(loaded.module.agent_norm.scale, model.module.agent_norm.scale)
    inputs = (torch.randn(8, 5, 4), torch.randn(8, 5, 3, 6), torch.randn(8, 3, 3), torch.rand(8, 2))
    want, got = model.module(*inputs), loaded.module(*inputs)
    for w, o in zip(want, got, strict=True):
        torch.testing.assert_close(o, w, rtol=2e-2, atol=2e-2)
