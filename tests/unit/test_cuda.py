"""The GPU path: compiled planning and training on CUDA, and what of it runs on a CPU.

The ``gpu`` tests need a CUDA device and are skipped without one; on a GPU
machine run ``python -m pytest -q -m gpu``. The CPU tests check the CUDA-graph
handling of :class:`~ceeus_torchrl.compile.CompiledOrEager`, which on a CPU
compiles without graphs but takes the same code path.
"""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.modules import WorldModelWrapper

from ceeus_torchrl.compile import CompiledOrEager, default_compile_kwargs
from ceeus_torchrl.envs import ObjectCentricModelEnv
from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC
from ceeus_torchrl.models import EnsembleTrainer, GNNEnsemble
from ceeus_torchrl.planners import ICEMPlanner
from ceeus_torchrl.rewards import EnsembleDisagreementReward

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.mark.slow
def test_cuda_graph_mode_returns_independent_outputs():
    """Outputs of one call survive the next (graph replays reuse their memory on CUDA)."""
    step = CompiledOrEager(lambda x: (x * 2, x + 1), {"dynamic": False, "mode": "reduce-overhead"},
                           owner="test")
    first = step(torch.ones(3))
    second = step(torch.full((3,), 5.0))
    torch.testing.assert_close(first[0], torch.full((3,), 2.0))
    torch.testing.assert_close(second[1], torch.full((3,), 6.0))
    assert first[0].data_ptr() != second[0].data_ptr()


def test_default_compile_kwargs_per_device():
    assert default_compile_kwargs(torch.device("cpu")) == {"dynamic": False}
    assert default_compile_kwargs("cuda:0") == {"dynamic": False, "mode": "reduce-overhead"}


def _transitions(num: int, device: str) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            AGENT_OBS: torch.randn(num, 4, generator=g),
            OBJECTS_OBS: torch.randn(num, 3, 6, generator=g),
            OBJECTS_STATIC: torch.rand(num, 3, 3, generator=g),
            ACTION: torch.rand(num, 2, generator=g),
            ("next", *AGENT_OBS): torch.randn(num, 4, generator=g),
            ("next", *OBJECTS_OBS): torch.randn(num, 3, 6, generator=g),
        },
        [num],
    ).to(device)


@pytest.mark.gpu
@pytest.mark.slow
@cuda
def test_compiled_training_on_cuda_matches_eager_and_cpu():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16)
    runs = {}
    for name, device, compile in (("cpu", "cpu", False), ("eager", "cuda", False),
                                  ("graphs", "cuda", True)):
        trainer = EnsembleTrainer(copy.deepcopy(model).to(device), epochs=5, batch_size=32,
                                  seed=0, compile=compile)
        runs[name] = trainer.fit(_transitions(150, device)).train_loss_per_epoch
        if compile:
            assert trainer.step_mode == "compiled"
    torch.testing.assert_close(runs["graphs"], runs["eager"], rtol=1e-4, atol=0)
    torch.testing.assert_close(runs["eager"], runs["cpu"], rtol=1e-3, atol=0)


@pytest.mark.gpu
@pytest.mark.slow
@cuda
def test_compiled_planning_on_cuda_matches_eager():
    torch.manual_seed(0)
    model = GNNEnsemble(4, 6, 2, static_dim=3, hidden=16).to("cuda")
    state_spec = Composite(
        agent=Composite(observation=Unbounded((4,))),
        objects=Composite(observation=Unbounded((3, 6)), static=Unbounded((3, 3)), shape=(3,)),
    )
    env = ObjectCentricModelEnv(
        WorldModelWrapper(model, EnsembleDisagreementReward()),
        state_spec=state_spec, action_spec=Bounded(-1.0, 1.0, (2,)), ensemble_size=5,
        device="cuda",
    )
    budget = {"planning_horizon": 8, "num_samples": 32, "num_elites": 4, "iterations": 2}
    state = state_spec.rand((4,)).to("cuda")
    actions = {}
    for compile in (False, True):
        planner = ICEMPlanner(env, seed=0, compile=compile, **budget)
        for _ in range(3):  # later calls replay the graphs
            actions[compile] = planner(state.clone())["action"]
    torch.testing.assert_close(actions[True], actions[False], rtol=1e-4, atol=1e-5)
