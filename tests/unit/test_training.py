"""The compiled training step: same losses as the eager trainer, static shapes, fallback."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC
from ceeus_torchrl.models import (
    EnsembleTrainer,
    GNNEnsemble,
    MLPEnsemble,
    member_losses,
    read_transitions,
)
from ceeus_torchrl.models.layers import relu_from_output


def _transitions(num: int, n: int = 3, seed: int = 0) -> TensorDict:
    """Random transitions whose next state depends on state and action (learnable)."""
    g = torch.Generator().manual_seed(seed)
    agent = torch.randn(num, 4, generator=g)
    objects = torch.randn(num, n, 6, generator=g)
    action = torch.rand(num, 2, generator=g) * 2 - 1
    pull = (agent[:, None, :2] - objects[..., :2]) * 0.1
    next_objects = objects.clone()
    next_objects[..., :2] += pull + 0.05 * action[:, None]
    next_agent = agent + 0.1 * torch.cat([action, action], -1)
    return TensorDict(
        {
            AGENT_OBS: agent,
            OBJECTS_OBS: objects,
            OBJECTS_STATIC: torch.rand(num, n, 3, generator=g),
            ACTION: action,
            ("next", *AGENT_OBS): next_agent,
            ("next", *OBJECTS_OBS): next_objects,
        },
        [num],
    )


@pytest.mark.parametrize(
    "make",
    [
        lambda: GNNEnsemble(4, 6, 2, static_dim=3, hidden=16),
        lambda: MLPEnsemble(4, 6, 2, static_dim=3, num_objects=3, hidden=16),
    ],
    ids=["gnn", "mlp"],
)
def test_padded_batch_gives_the_same_losses_and_gradients(make):
    torch.manual_seed(0)
    model = make()
    net = model.module
    data = _transitions(40)
    net.update_normalizers(*_tensors(read_transitions(data, static=True)))
    trans = read_transitions(data, static=True)
    e = net.ensemble_size
    idx = torch.stack([torch.randperm(40)[:7] for _ in range(e)])  # a short last batch
    padded = torch.cat([idx, idx.new_zeros(e, 5)], dim=1)
    weight = torch.cat([torch.full((e, 7), 1 / 7), torch.zeros(e, 5)], dim=1)

    def losses_and_grads(index, w):
        net.zero_grad(set_to_none=True)
        losses = member_losses(net, *_tensors(trans.index(index)), w)
        losses.sum().backward()
        return losses.detach(), [p.grad.clone() for p in net.parameters()]

    ref_loss, ref_grads = losses_and_grads(idx, None)
    pad_loss, pad_grads = losses_and_grads(padded, weight)
    torch.testing.assert_close(pad_loss, ref_loss)
    for a, b in zip(pad_grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b)
    # The padding rows really are in the batch: weighting them changes the loss.
    _, other = losses_and_grads(padded, torch.full((e, 12), 1 / 12))
    assert any(not torch.allclose(a, b) for a, b in zip(other, ref_grads, strict=True))


def _tensors(t):
    return t.agent, t.objects, t.static, t.action, t.next_agent, t.next_objects


def test_relu_from_output_has_relu_gradients():
    x = torch.randn(50, requires_grad=True)
    y = torch.randn(50)
    (relu_from_output(x) * y).sum().backward()
    expected = torch.autograd.grad((torch.relu(x) * y).sum(), x)[0]
    torch.testing.assert_close(x.grad, expected)


@pytest.mark.slow
def test_compiled_training_matches_eager_over_hundreds_of_steps():
    """Same seed, same batches: the compiled trainer's losses follow the eager trainer's."""
    torch.manual_seed(0)
    eager_model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    compiled_model = copy.deepcopy(eager_model)
    kwargs = {"lr": 1e-3, "batch_size": 64, "epochs": 20, "seed": 3}
    eager = EnsembleTrainer(eager_model, compile=False, **kwargs)
    compiled = EnsembleTrainer(compiled_model, compile=True, **kwargs)
    data, held = _transitions(600), _transitions(100, seed=1)
    eager_losses, compiled_losses = [], []
    for size in (150, 300):  # the buffer grows; 300 = 4 x 64 + 44 (a padded last batch)
        a = eager.fit(data[:size], held_out=held)
        b = compiled.fit(data[:size], held_out=held)
        assert a.num_steps == b.num_steps
        eager_losses.append(torch.cat([a.train_loss_per_epoch.flatten(), a.held_out_loss]))
        compiled_losses.append(torch.cat([b.train_loss_per_epoch.flatten(), b.held_out_loss]))
    assert compiled.step_mode == "compiled"
    assert compiled.optimizer.param_groups[0]["fused"] is True
    assert eager.total_steps == compiled.total_steps == 20 * (3 + 5)
    eager_losses, compiled_losses = torch.cat(eager_losses), torch.cat(compiled_losses)
    # Training lowered the loss, and both trainers followed the same trajectory.
    assert eager_losses[-2] < 0.5 * eager_losses[0]
    torch.testing.assert_close(compiled_losses, eager_losses, rtol=2e-4, atol=0)


def test_compile_failure_falls_back_to_eager_training():
    def broken_backend(graph, inputs):
        raise RuntimeError("no compiler here")

    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
    reference = copy.deepcopy(model)
    trainer = EnsembleTrainer(model, epochs=2, batch_size=16, seed=0,
                              compile={"backend": broken_backend})
    with pytest.warns(RuntimeWarning, match="EnsembleTrainer: torch.compile failed"):
        result = trainer.fit(_transitions(40))
    assert trainer.step_mode == "eager"
    expected = EnsembleTrainer(reference, epochs=2, batch_size=16, seed=0,
                               compile=False).fit(_transitions(40))
    torch.testing.assert_close(result.train_loss, expected.train_loss, rtol=1e-5, atol=0)


def test_weight_decay_reaches_the_optimiser_and_shrinks_the_weights():
    """Two trainings from the same seed and data: decay 0.5 leaves strictly smaller weights."""
    norms = []
    for decay in (0.0, 0.5):
        torch.manual_seed(0)
        model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
        trainer = EnsembleTrainer(model, epochs=3, batch_size=16, seed=0, lr=1e-2,
                                  weight_decay=decay, compile=False)
        trainer.fit(_transitions(64))
        norms.append(sum(p.detach().norm() ** 2 for p in model.parameters()).sqrt().item())
    assert norms[1] < 0.99 * norms[0], norms


def test_adam_eps_reaches_the_optimiser_and_changes_the_steps():
    """A large epsilon damps Adam's steps: the same seed and data move the weights less."""
    moved = []
    for eps in (1e-4, 1.0):
        torch.manual_seed(0)
        model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=8)
        start = [p.detach().clone() for p in model.parameters()]
        trainer = EnsembleTrainer(model, epochs=2, batch_size=16, seed=0, lr=1e-2,
                                  weight_decay=0.0, adam_eps=eps, compile=False)
        assert trainer.optimizer.param_groups[0]["eps"] == eps
        trainer.fit(_transitions(64))
        moved.append(sum((p.detach() - s).norm() ** 2
                         for p, s in zip(model.parameters(), start, strict=True)).sqrt().item())
    assert moved[1] < 0.5 * moved[0], moved
