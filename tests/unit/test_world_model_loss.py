"""The world-model LossModule, the member-first batches it reads, and single-step training."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.objectives import LossModule

from ceeus_torchrl.models import (
    EnsembleBatchTransform,
    EnsembleDeltaLoss,
    EnsembleTrainer,
    GNNEnsemble,
    MLPEnsemble,
    ensemble_batch,
    member_losses,
    read_transitions,
)

E = 5


def _transitions(num: int, n: int = 3, seed: int = 0) -> TensorDict:
    """Learnable random transitions in the env's layout ("objects" has batch dims [num, n])."""
    g = torch.Generator().manual_seed(seed)
    agent = torch.randn(num, 4, generator=g)
    objects = torch.randn(num, n, 6, generator=g)
    action = torch.rand(num, 2, generator=g) * 2 - 1
    next_objects = objects.clone()
    next_objects[..., :2] += (agent[:, None, :2] - objects[..., :2]) * 0.1 + 0.05 * action[:, None]
    td = TensorDict(
        {
            "row": torch.arange(num),
            ("agent", "observation"): agent,
            ("objects", "observation"): objects,
            ("objects", "static"): torch.rand(num, n, 3, generator=g),
            "action": action,
            ("next", "agent", "observation"): agent + 0.1 * torch.cat([action, action], -1),
            ("next", "objects", "observation"): next_objects,
        },
        [num],
    )
    td["objects"].batch_size = [num, n]
    td["next", "objects"].batch_size = [num, n]
    return td


def test_ten_line_loop_trains_from_a_replay_buffer():
    torch.manual_seed(0)
    transitions = _transitions(1000)
    model = GNNEnsemble(agent_dim=4, object_dim=6, action_dim=2, static_dim=3, hidden=32)

    buffer = ReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=64,
                          transform=EnsembleBatchTransform(model.ensemble_size))
    buffer.extend(transitions)
    model.update_normalizers(transitions)
    untrained = copy.deepcopy(model)
    loss = EnsembleDeltaLoss(model)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    for _ in range(200):
        out = loss(buffer.sample())
        out["loss_world_model"].backward()
        optim.step()
        optim.zero_grad()

    # Every member on all transitions, before and after the 200 steps.
    every = ensemble_batch(transitions, E, mode="permutation")
    with torch.no_grad():
        before = EnsembleDeltaLoss(untrained)(every)["member_loss"]
        after = loss(every)["member_loss"]
    assert (after < 0.1 * before).all(), (before, after)


@pytest.mark.parametrize(
    "make",
    [
        lambda: GNNEnsemble(4, 6, 2, static_dim=3, hidden=16),
        lambda: MLPEnsemble(4, 6, 2, static_dim=3, num_objects=3, hidden=16),
    ],
    ids=["gnn", "mlp"],
)
def test_loss_equals_the_trainers_per_member_loss(make):
    """One full-batch step of the trainer: its loss is the loss module's on the same batch."""
    torch.manual_seed(0)
    model = make()
    data = _transitions(48)
    reference = copy.deepcopy(model)
    reference.update_normalizers(data)
    # The trainer's epoch order is ensemble_batch's "permutation" with the same generator.
    batch = ensemble_batch(data, E, mode="permutation", generator=torch.Generator().manual_seed(7))
    expected = EnsembleDeltaLoss(reference)(batch)
    trans = read_transitions(batch, static=True)
    tensors = [t.reshape(E, 48, *t.shape[1:]) for t in (
        trans.agent, trans.objects, trans.static, trans.action, trans.next_agent,
        trans.next_objects)]
    assert torch.equal(expected["member_loss"], member_losses(reference.module, *tensors))

    trainer = EnsembleTrainer(model, batch_size=48, epochs=1, seed=7, compile=False)
    assert trainer.loss_module.world_model is model
    result = trainer.fit(data)
    assert result.num_steps == 1
    assert torch.equal(result.train_loss, expected["member_loss"])
    torch.testing.assert_close(expected["loss_world_model"], expected["member_loss"].sum())


def test_loss_takes_any_batch_dims_after_the_members():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    model.update_normalizers(_transitions(60))
    batch = ensemble_batch(_transitions(60), E, mode="split")  # [5, 12]
    loss = EnsembleDeltaLoss(model)
    torch.testing.assert_close(loss(batch.reshape(E, 3, 4))["member_loss"],
                               loss(batch)["member_loss"])


def test_flat_or_member_last_batches_are_refused_with_the_fix():
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    loss = EnsembleDeltaLoss(model)
    data = _transitions(64)
    model.update_normalizers(data)
    with pytest.raises(ValueError, match="member-first.*EnsembleBatchTransform"):
        loss(data)
    with pytest.raises(ValueError, match="member-first"):
        loss(ensemble_batch(data, E).permute(1, 0))  # the imagination layout [B, E]
    with pytest.raises(KeyError, match="objects', 'static"):
        loss(ensemble_batch(data.exclude(("objects", "static")), E))
    with pytest.raises(TypeError, match="GNNEnsemble/MLPEnsemble"):
        EnsembleDeltaLoss(torch.nn.Linear(2, 2))


@pytest.mark.parametrize("mode", ["bootstrap", "split", "permutation"])
def test_ensemble_batch_draws_independent_real_rows_per_member(mode):
    data = _transitions(40)
    out = ensemble_batch(data, E, mode=mode, generator=torch.Generator().manual_seed(0))
    rows = 40 // E if mode == "split" else 40
    assert out.batch_size == (E, rows)
    # Nested TensorDicts keep their own trailing batch dims.
    assert out["objects"].batch_size == (E, rows, 3)
    assert out["next", "objects"].batch_size == (E, rows, 3)
    assert out["objects", "observation"].shape == (E, rows, 3, 6)
    # Every row is a real transition: all of its entries come from the same source row.
    assert (out == data[out["row"]]).all()
    # Members' rows differ.
    assert all(not torch.equal(out["row"][0], out["row"][m]) for m in range(1, E))
    if mode == "permutation":
        assert (out["row"].sort(dim=1).values == torch.arange(40)).all()
    if mode == "split":
        assert out["row"].unique().numel() == 40
    if mode == "bootstrap":
        assert out["row"].unique(dim=1).shape[1] > 1  # drawn with replacement, per member
        assert any(r.unique().numel() < 40 for r in out["row"])
    again = ensemble_batch(data, E, mode=mode, generator=torch.Generator().manual_seed(0))
    assert torch.equal(again["row"], out["row"])


def test_ensemble_batch_flattens_collector_batches():
    data = _transitions(24).reshape(4, 6)  # [envs, T]
    out = ensemble_batch(data, E)
    assert out.batch_size == (E, 24) and out["objects"].batch_size == (E, 24, 3)
    with pytest.raises(ValueError, match="multiple of 5"):
        ensemble_batch(data, E, mode="split")
    with pytest.raises(ValueError, match="mode"):
        ensemble_batch(data, E, mode="shuffle")


def test_transform_in_a_replay_buffer():
    data = _transitions(200)
    buffer = ReplayBuffer(storage=LazyTensorStorage(500), batch_size=E * 8,
                          sampler=SamplerWithoutReplacement(),
                          transform=EnsembleBatchTransform(E, mode="split"))
    buffer.extend(data)
    assert len(buffer) == 200  # writing is unchanged
    sample = buffer.sample()
    assert sample.batch_size == (E, 8) and sample["objects"].batch_size == (E, 8, 3)
    assert sample["row"].unique().numel() == E * 8  # disjoint rows for the members
    assert (sample == data[sample["row"]]).all()
    boot = ReplayBuffer(storage=LazyTensorStorage(500), batch_size=16,
                        transform=EnsembleBatchTransform(E))
    boot.extend(data)
    assert boot.sample().batch_size == (E, 16)
    with pytest.raises(ValueError, match="mode"):
        EnsembleBatchTransform(E, mode="shuffle")


def test_keys_follow_torchrl_conventions():
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    loss = EnsembleDeltaLoss(model)
    assert isinstance(loss, LossModule)
    assert loss.in_keys == [
        ("agent", "observation"), ("objects", "observation"), ("objects", "static"), "action",
        ("next", "agent", "observation"), ("next", "objects", "observation"),
    ]
    assert "action" in EnsembleDeltaLoss(GNNEnsemble(4, 6, 2, hidden=8)).in_keys
    assert ("objects", "static") not in EnsembleDeltaLoss(GNNEnsemble(4, 6, 2, hidden=8)).in_keys
    assert loss.out_keys == ["loss_world_model", "member_loss"]
    # The model is a registered submodule: the loss's parameters are the model's.
    assert [id(p) for p in loss.parameters()] == [id(p) for p in model.parameters()]
    assert loss.world_model is model

    data = _transitions(30)
    model.update_normalizers(data)
    batch = ensemble_batch(data, E, generator=torch.Generator().manual_seed(0))
    reference = loss(batch)
    assert reference.batch_size == () and set(reference.keys()) == set(loss.out_keys)
    assert reference["loss_world_model"].requires_grad
    assert not reference["member_loss"].requires_grad

    # set_keys renames the inputs, the successor keys follow under "next".
    renamed = batch.clone()
    renamed.rename_key_(("agent", "observation"), ("robot", "state"))
    renamed.rename_key_(("next", "agent", "observation"), ("next", "robot", "state"))
    renamed.rename_key_("action", "u")
    loss.set_keys(agent_observation=("robot", "state"), action="u")
    assert loss.in_keys[0] == ("robot", "state") and "u" in loss.in_keys
    assert ("next", "robot", "state") in loss.in_keys
    assert torch.equal(loss(renamed)["member_loss"], reference["member_loss"])
    loss.set_keys(agent_observation=None)  # back to the default
    assert loss.tensor_keys.agent_observation == ("agent", "observation")
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(reward="reward")
    loss.set_keys(action=None)

    # select_out_keys, as for TorchRL's own losses.
    loss.select_out_keys("loss_world_model")
    assert list(loss(batch).keys()) == ["loss_world_model"]


def test_update_normalizers_is_public_on_the_model():
    data = _transitions(90)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    in_chunks = copy.deepcopy(model)
    model.update_normalizers(data)
    buffer = ReplayBuffer(storage=LazyTensorStorage(100))
    buffer.extend(data[:50])
    in_chunks.update_normalizers(buffer)          # a replay buffer: all of it
    in_chunks.update_normalizers(data[50:].reshape(4, 10))   # any batch dims
    for name, norm in model.normalizers().items():
        torch.testing.assert_close(norm.loc, in_chunks.normalizers()[name].loc)
        torch.testing.assert_close(norm.scale, in_chunks.normalizers()[name].scale)
    # The trainer's running normalisers are the same statistics.
    trained = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    EnsembleTrainer(trained, epochs=0, compile=False).fit(data)
    assert all(torch.equal(a.loc, b.loc) and torch.equal(a.scale, b.scale)
               for a, b in zip(model.normalizers().values(), trained.normalizers().values(),
                               strict=True))
    model.reset_normalizers()
    assert int(model.normalizers()["agent"].count) == 0
    with pytest.raises(TypeError, match="model.module.update_normalizers"):
        model.update_normalizers(torch.zeros(3, 4))


@pytest.mark.parametrize("n", [1, 63, 64, 65, 130])
def test_steps_per_fit_matches_fit(n):
    trainer = EnsembleTrainer(GNNEnsemble(4, 6, 2, static_dim=3, hidden=8), batch_size=64,
                              epochs=2, seed=0, compile=False)
    assert trainer.steps_per_fit(n) == trainer.fit(_transitions(n)).num_steps
    assert trainer.steps_per_fit(n, epochs=1) == trainer.fit(_transitions(n), epochs=1).num_steps
    assert trainer.steps_per_fit(0) == 0
    with pytest.raises(ValueError):
        trainer.steps_per_fit(-1)


def test_a_model_whose_normalisers_were_never_fitted_is_refused():
    """The loss compares normalised deltas: unfitted normalisers give a clear error, once."""
    model = GNNEnsemble(agent_dim=2, object_dim=3, action_dim=2, hidden=8, ensemble_size=2)
    batch = TensorDict({
        ("agent", "observation"): torch.randn(2, 8, 2),
        ("objects", "observation"): torch.randn(2, 8, 4, 3),
        "action": torch.rand(2, 8, 2),
        ("next", "agent", "observation"): torch.randn(2, 8, 2),
        ("next", "objects", "observation"): torch.randn(2, 8, 4, 3),
    }, [2, 8])
    loss = EnsembleDeltaLoss(model)
    with pytest.raises(ValueError, match=r"never fitted \(agent, objects, action.*update_normalizers"):
        loss(batch)
    model.update_normalizers(batch.reshape(-1))
    assert loss(batch)["loss_world_model"].isfinite()
