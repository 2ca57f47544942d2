"""Tests of the RND intrinsic reward (ceeus_torchrl.rewards.rnd)."""

from __future__ import annotations

import copy
import io

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.transforms.rnd import RunningMeanStd
from torchrl.objectives import RNDLoss

from ceeus_torchrl.keys import AGENT_OBS, OBJECTS_OBS
from ceeus_torchrl.rewards import RNDFitResult, RNDReward, RNDTrainer

AGENT_DIM, OBJECT_DIM, N = 4, 3, 2
D = AGENT_DIM + N * OBJECT_DIM
SMALL = {"hidden": 64, "rep_dim": 32}


def make_rnd(seed: int = 0, **kwargs) -> RNDReward:
    torch.manual_seed(seed)
    return RNDReward(AGENT_DIM, OBJECT_DIM, N, **{**SMALL, **kwargs})


def transitions(t: int, seed: int = 0, shift: float = 0.0, batch: tuple[int, ...] = ()) -> TensorDict:
    """``t`` transitions (only their next states) in the collector layout."""
    g = torch.Generator().manual_seed(seed)
    shape = (*batch, t)
    agent = torch.randn(*shape, AGENT_DIM, generator=g) * 2.0 + 1.0 + shift
    objects = torch.randn(*shape, N, OBJECT_DIM, generator=g) * 0.5 - 3.0 + shift
    return TensorDict(
        {("next", *AGENT_OBS): agent, ("next", *OBJECTS_OBS): objects}, batch_size=shape
    )


def imagined(agent: torch.Tensor, objects: torch.Tensor) -> TensorDict:
    """An imagined-state TensorDict, batch size = the dims before E."""
    return TensorDict({AGENT_OBS: agent, OBJECTS_OBS: objects}, batch_size=agent.shape[:-2])


def next_states(data: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    return data[("next", *AGENT_OBS)], data[("next", *OBJECTS_OBS)]


def flat_of(rnd: RNDReward, data: TensorDict) -> torch.Tensor:
    return rnd.flat_state(*next_states(data))


def weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


# ------------------------------------------------------------------ module
def test_defaults_are_the_originals():
    """1 hidden layer of 256 ReLU units, 128-d output, orthogonal weights, zero biases."""
    torch.manual_seed(0)
    rnd = RNDReward(AGENT_DIM, OBJECT_DIM, N)
    for net in (rnd.predictor, rnd.target):
        linears = [m for m in net if isinstance(m, torch.nn.Linear)]
        assert [(m.in_features, m.out_features) for m in linears] == [(D, 256), (256, 128)]
        assert isinstance(net[1], torch.nn.ReLU) and len(net) == 3
        for m in linears:
            w = m.weight
            small = min(w.shape)
            gram = w @ w.T if w.shape[0] == small else w.T @ w
            torch.testing.assert_close(gram, torch.eye(small), atol=1e-4, rtol=0)
            assert torch.count_nonzero(m.bias) == 0
    # predictor and target are independent random networks
    assert not torch.equal(rnd.predictor[0].weight, rnd.target[0].weight)
    assert rnd.obs_clip == 5.0 and rnd.num_objects == N
    trainer = RNDTrainer(rnd)
    assert trainer.hparams == {"lr": 1e-4, "batch_size": 256, "epochs": 10, "seed": 0}
    assert isinstance(trainer.loss_module, RNDLoss)
    assert trainer.loss_module.update_fraction == 1.0
    assert trainer.loss_module.obs_rms is rnd.obs_rms
    assert trainer.loss_module.obs_clip == 5.0


def test_state_dict_holds_networks_and_statistics():
    rnd = make_rnd()
    assert isinstance(rnd.obs_rms, RunningMeanStd) and rnd.obs_rms.mean.shape == (D,)
    assert isinstance(rnd.error_rms, RunningMeanStd) and rnd.error_rms.mean.shape == ()
    keys = set(rnd.state_dict())
    for part in ("predictor.0.weight", "target.2.bias", "obs_rms.mean", "obs_rms.var",
                 "obs_rms.count", "error_rms.var", "error_rms.count"):
        assert f"module.{part}" in keys, part
    assert not any(p.requires_grad for p in rnd.target.parameters())
    assert all(p.requires_grad for p in rnd.predictor.parameters())
    # .to() moves the statistics too (dtype as a stand-in for the device)
    moved = copy.deepcopy(rnd).to(torch.float64)
    assert moved.obs_rms.mean.dtype == moved.error_rms.var.dtype == torch.float64


@pytest.mark.parametrize("batch", [(3,), (2, 3)])
def test_reward_shape_and_member_mean(batch):
    """``[*B, E, ...]`` -> ``[*B, 1]``, the mean of the members' bonuses."""
    rnd = make_rnd()
    RNDTrainer(rnd, epochs=1, batch_size=64).fit(transitions(200))
    e = 5
    agent = torch.randn(*batch, e, AGENT_DIM)
    objects = torch.randn(*batch, e, N, OBJECT_DIM)
    out = rnd(imagined(agent, objects))["reward"]
    assert out.shape == (*batch, 1) and out.dtype == torch.float32
    # the formula: error / running std, averaged over the members
    error = rnd.prediction_error(rnd.flat_state(agent, objects))
    assert error.shape == (*batch, e)
    expected = (error / rnd.error_rms.var.sqrt()).mean(-1, keepdim=True)
    torch.testing.assert_close(out, expected)
    # member-wise: one member alone gives its own bonus; copies of it, the same
    singles = torch.stack(
        [rnd(imagined(agent[..., m : m + 1, :], objects[..., m : m + 1, :, :]))["reward"]
         for m in range(e)], dim=-1
    )
    torch.testing.assert_close(out, singles.mean(-1))
    copies = rnd(imagined(agent[..., :1, :].expand(*batch, e, -1),
                          objects[..., :1, :, :].expand(*batch, e, -1, -1)))["reward"]
    torch.testing.assert_close(copies, singles[..., 0])


def test_reward_under_no_grad_and_low_precision_inputs():
    rnd = make_rnd()
    RNDTrainer(rnd, epochs=1, batch_size=64).fit(transitions(100))
    agent = torch.randn(4, 3, AGENT_DIM).to(torch.bfloat16)
    objects = torch.randn(4, 3, N, OBJECT_DIM).to(torch.bfloat16)
    with torch.no_grad():
        low = rnd(imagined(agent, objects))["reward"]
        full = rnd(imagined(agent.float(), objects.float()))["reward"]
    assert low.dtype == torch.float32 and not low.requires_grad
    torch.testing.assert_close(low, full)
    assert torch.isfinite(low).all() and (low > 0).all()


def test_input_is_normalised_and_clipped():
    """Far-out inputs are clipped at ±obs_clip after normalisation, like TorchRL's RNDLoss."""
    rnd = make_rnd(obs_clip=2.0)
    RNDTrainer(rnd, epochs=0).fit(transitions(300))
    flat = flat_of(rnd, transitions(10, seed=1))
    far = rnd.obs_rms.mean + 100.0 * rnd.obs_rms.var.sqrt()
    at_clip = rnd.obs_rms.mean + 2.0 * rnd.obs_rms.var.sqrt()
    torch.testing.assert_close(
        rnd.prediction_error(far.expand(3, -1)), rnd.prediction_error(at_clip.expand(3, -1))
    )
    loss = RNDLoss(rnd.predictor, rnd.target, obs_rms=rnd.obs_rms, obs_clip=2.0,
                   update_fraction=1.0)
    loss.set_keys(observation="x")
    out = loss(TensorDict({"x": flat}, [10]))["loss_predictor"]
    torch.testing.assert_close(out, rnd.prediction_error(flat).mean())


def test_wrong_object_count_or_dims_raise():
    rnd = make_rnd()
    with pytest.raises(ValueError, match="got 3 objects, but the RND MLP was built for 2"):
        rnd(imagined(torch.zeros(2, 5, AGENT_DIM), torch.zeros(2, 5, 3, OBJECT_DIM)))
    with pytest.raises(ValueError, match="agent state has 5 dims"):
        rnd(imagined(torch.zeros(2, 5, 5), torch.zeros(2, 5, N, OBJECT_DIM)))
    with pytest.raises(ValueError, match=r"does not end in \[N, 3\]"):
        rnd.flat_state(torch.zeros(2, AGENT_DIM), torch.zeros(2, N, 4))
    with pytest.raises(ValueError, match="different leading dims"):
        rnd.flat_state(torch.zeros(2, AGENT_DIM), torch.zeros(3, N, OBJECT_DIM))
    bad = transitions(20)
    bad[("next", *OBJECTS_OBS)] = torch.zeros(20, 4, OBJECT_DIM)
    with pytest.raises(ValueError, match="got 4 objects"):
        RNDTrainer(rnd).fit(bad)
    with pytest.raises(ValueError, match="obs_clip"):
        RNDReward(AGENT_DIM, OBJECT_DIM, N, obs_clip=0.0)
    with pytest.raises(ValueError, match="batch_size"):
        RNDTrainer(rnd, batch_size=0)
    with pytest.raises(KeyError, match="lack"):
        RNDTrainer(rnd).fit(TensorDict({("next", *AGENT_OBS): torch.zeros(5, AGENT_DIM)}, [5]))


# ---------------------------------------------------------------- training
def test_bonus_falls_on_trained_states_and_stays_high_on_novel_ones():
    rnd = make_rnd(seed=3)
    data = transitions(512, seed=0)
    seen = transitions(256, seed=1)  # fresh draws from the trained region
    novel = transitions(256, seed=2, shift=6.0)  # another region of state space
    untrained = copy.deepcopy(rnd)
    RNDTrainer(untrained, epochs=0).fit(data)  # the statistics only
    result = RNDTrainer(rnd, lr=1e-3, batch_size=64, epochs=30, seed=0).fit(data)
    assert result.loss.shape == (30,) and result.loss[-1] < 0.2 * result.loss[0]

    def error(m: RNDReward, d: TensorDict) -> torch.Tensor:
        with torch.no_grad():
            return m.prediction_error(flat_of(m, d)).mean()

    # the raw error (same input statistics) falls on the trained region; on the
    # novel one it stays well above it (and above the untrained error there)
    assert error(rnd, seen) < 0.2 * error(untrained, seen)
    assert error(rnd, novel) > 5.0 * error(rnd, seen)
    assert error(rnd, novel) > error(untrained, seen)

    # the bonus (error / its running std): novel states clearly above familiar ones
    def bonus(d: TensorDict) -> torch.Tensor:
        agent, objects = next_states(d)
        with torch.no_grad():
            return rnd(imagined(agent.unsqueeze(-2), objects.unsqueeze(-3)))["reward"]

    assert bonus(novel).mean() > 5.0 * bonus(seen).mean()
    assert bonus(novel).median() > bonus(seen).quantile(0.9)


def test_target_frozen_predictor_trained_only_predictor_optimised():
    rnd = make_rnd()
    target, predictor = weights(rnd.target), weights(rnd.predictor)
    trainer = RNDTrainer(rnd, epochs=2, batch_size=64)
    params = [p for g in trainer.optimizer.param_groups for p in g["params"]]
    assert {id(p) for p in params} == {id(p) for p in rnd.predictor.parameters()}
    trainer.fit(transitions(200))
    assert_same(weights(rnd.target), target)
    assert all(not torch.equal(predictor[k], v) for k, v in weights(rnd.predictor).items())


def test_same_seed_same_weights_other_seed_other_weights():
    data = transitions(300)

    def trained(seed: int) -> dict[str, torch.Tensor]:
        rnd = make_rnd(seed=7)
        RNDTrainer(rnd, batch_size=64, epochs=3, seed=seed).fit(data)
        return weights(rnd)

    assert_same(trained(0), trained(0))
    a, b = trained(0), trained(1)
    assert not torch.equal(a["module.predictor.0.weight"], b["module.predictor.0.weight"])
    # the statistics do not depend on the shuffling
    torch.testing.assert_close(a["module.obs_rms.mean"], b["module.obs_rms.mean"])


def test_steps_and_partial_last_batch():
    """The short last batch is kept (as the original's iterator): ceil(T / batch) steps per epoch."""
    rnd = make_rnd()
    trainer = RNDTrainer(rnd, batch_size=64, epochs=3)
    assert [trainer.steps_per_fit(t) for t in (0, 64, 65, 128)] == [0, 3, 6, 6]
    data = transitions(100, batch=(2,))  # [envs, T] batch dims are flattened
    result = trainer.fit(data)
    assert isinstance(result, RNDFitResult)
    assert result.num_steps == trainer.steps_per_fit(200) == 12 == trainer.total_steps
    assert result.loss.shape == (3,) and torch.isfinite(result.loss).all()
    assert trainer.seen == 200 and rnd.obs_rms.count.round() == 200
    zero = RNDTrainer(make_rnd(), epochs=0).fit(data)
    assert zero.num_steps == 0 and zero.loss.shape == (0,)


def test_grown_replay_buffer_adds_only_the_new_transitions():
    rnd = make_rnd()
    trainer = RNDTrainer(rnd, batch_size=64, epochs=1)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
    first, second = transitions(300, seed=0), transitions(200, seed=1, shift=1.0)
    buffer.extend(first)
    trainer.fit(buffer)
    assert trainer.seen == 300
    assert rnd.obs_rms.count.round() == 300 and rnd.error_rms.count.round() == 300
    with torch.no_grad():
        first_errors = rnd.prediction_error(flat_of(rnd, first))
    buffer.extend(second)
    result = trainer.fit(buffer)
    assert result.num_steps == trainer.steps_per_fit(500) == 8
    assert trainer.seen == 500
    assert rnd.obs_rms.count.round() == 500 and rnd.error_rms.count.round() == 500
    # the input statistics are those of all 500 states, each counted once
    flat = torch.cat([flat_of(rnd, first), flat_of(rnd, second)])
    torch.testing.assert_close(rnd.obs_rms.mean, flat.mean(0), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(rnd.obs_rms.var, flat.var(0, unbiased=False), atol=1e-4, rtol=1e-4)
    # the error statistics: the first 300 errors after the first fit, the last 200 after the second
    with torch.no_grad():
        second_errors = rnd.prediction_error(flat_of(rnd, second))
    errors = torch.cat([first_errors, second_errors])
    torch.testing.assert_close(rnd.error_rms.mean, errors.mean(), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(rnd.error_rms.var, errors.var(unbiased=False), atol=1e-5, rtol=1e-4)
    # a fit on the same buffer adds nothing
    count = rnd.obs_rms.count.clone()
    trainer.fit(buffer)
    assert torch.equal(rnd.obs_rms.count, count)


def test_shrunk_or_overwritten_data_raises():
    trainer = RNDTrainer(make_rnd(), epochs=1)
    trainer.fit(transitions(100))
    with pytest.raises(ValueError, match="shrank"):
        trainer.fit(transitions(50))
    small = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    small.extend(transitions(150))
    with pytest.raises(ValueError, match="overwritten"):
        RNDTrainer(make_rnd(), epochs=1).fit(small)
    with pytest.raises(ValueError, match="empty"):
        RNDTrainer(make_rnd()).fit(TensorDictReplayBuffer(storage=LazyTensorStorage(10)))


def test_resumed_trainer_equals_uninterrupted():
    """Module + trainer state through torch.save / torch.load(weights_only=True) resume exactly."""
    d1 = transitions(150, seed=0)
    d2 = torch.cat([d1, transitions(130, seed=1, shift=0.5)])

    straight = make_rnd(seed=5)
    trainer = RNDTrainer(straight, batch_size=64, epochs=2, seed=11)
    trainer.fit(d1)
    expected = trainer.fit(d2)

    first = make_rnd(seed=5)
    first_trainer = RNDTrainer(first, batch_size=64, epochs=2, seed=11)
    first_trainer.fit(d1)
    blob = io.BytesIO()
    torch.save({"rnd": first.state_dict(), "trainer": first_trainer.state_dict()}, blob)
    blob.seek(0)
    saved = torch.load(blob, weights_only=True)

    resumed = make_rnd(seed=99)  # other initial weights, all replaced
    resumed.load_state_dict(saved["rnd"])
    resumed_trainer = RNDTrainer(resumed, batch_size=64, epochs=2, seed=0)
    resumed_trainer.load_state_dict(saved["trainer"])
    assert resumed_trainer.seen == 150
    got = resumed_trainer.fit(d2)

    assert torch.equal(got.loss, expected.loss) and got.num_steps == expected.num_steps
    assert_same(weights(resumed), weights(straight))
    assert resumed_trainer.total_steps == trainer.total_steps
