"""``ICEMPlanner.reset`` is TorchRL's (the env's), ``reset_plan`` forgets the plan;
``compile=True`` where compiling cannot apply warns once and runs eagerly."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDictBase
from test_planner import SMALL, FastPointMassEnv, PointMassModelEnv, start_td
from test_training import _transitions
from torchrl.envs import EnvBase
from torchrl.modules import CEMPlanner

import ceeus_torchrl.compile as compile_module
from ceeus_torchrl.compile import CompileFallbackWarning
from ceeus_torchrl.models import EnsembleTrainer, GNNEnsemble
from ceeus_torchrl.planners import ICEMPlanner

TINY = {"planning_horizon": 4, "num_samples": 8, "num_elites": 3, "iterations": 2}


def start_episode(policy: torch.nn.Module, tensordict: TensorDictBase) -> TensorDictBase:
    """A generic helper written against TorchRL's planners."""
    return policy.reset(tensordict)


@pytest.mark.parametrize("env_class", [PointMassModelEnv, FastPointMassEnv])
def test_reset_is_the_env_reset_as_for_torchrl_planners(env_class: type[EnvBase]):
    env = env_class()
    icem = ICEMPlanner(env, **SMALL, seed=0)
    cem = CEMPlanner(env, planning_horizon=4, optim_steps=1, num_candidates=8, top_k=2)
    # What TorchRL's planner resolves reset to: the wrapped env's bound method.
    assert cem.reset.__self__ is env and cem.reset.__func__ is type(env).reset
    for batch in ((), (3,)):
        td = start_td(batch, offset=0.2)
        ours, theirs = start_episode(icem, td.clone()), start_episode(cem, td.clone())
        assert ours.batch_size == theirs.batch_size == torch.Size(batch)
        assert set(ours.keys(True)) == set(theirs.keys(True))
        assert (ours == theirs).all()
        assert (ours == env.reset(td.clone())).all()


def test_reset_leaves_the_plan_and_reset_plan_forgets_it():
    s0, s1 = start_td(), start_td()
    s1["pos"] = torch.tensor([0.5, -0.5])

    def third_action(forget: str) -> torch.Tensor:
        planner = ICEMPlanner(FastPointMassEnv(), **SMALL, seed=7)
        planner(s0.clone())
        planner(s1.clone())
        if forget == "reset_plan":
            planner.reset_plan()
            assert planner.planning_state()["mean"] is None
        elif forget == "reset":
            planner.reset(s0.clone())
            assert planner.planning_state()["mean"] is not None  # the plan is kept
        td = s0.clone()
        if forget == "is_init":
            td["is_init"] = torch.tensor([True])
        return planner(td)["action"]

    fresh = third_action("is_init")
    torch.testing.assert_close(third_action("reset_plan"), fresh)
    kept = third_action("reset")
    torch.testing.assert_close(kept, third_action("nothing"))
    assert not torch.allclose(kept, fresh)


def _fallbacks(record: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, CompileFallbackWarning)]


def test_compile_on_a_generic_env_warns_once_and_plans_eagerly():
    eager = ICEMPlanner(PointMassModelEnv(), **TINY, seed=3)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        planner = ICEMPlanner(PointMassModelEnv(), **TINY, seed=3, compile=True)
        actions = [planner(start_td())["action"] for _ in range(3)]
    (message,) = _fallbacks(record)
    # It points at the line that built the planner.
    assert [w.filename for w in record if w.category is CompileFallbackWarning] == [__file__]
    assert "PointMassModelEnv does not implement ImaginationEnv" in message
    assert "running eagerly" in message
    assert issubclass(CompileFallbackWarning, UserWarning)
    assert not planner.compiled
    for action in actions:
        torch.testing.assert_close(action, eager(start_td())["action"])
    # A dict of options is "compile" too.
    with pytest.warns(UserWarning, match="does not implement ImaginationEnv"):
        ICEMPlanner(PointMassModelEnv(), **TINY, compile={"mode": "default"})


def test_compile_unavailable_on_this_platform_warns_once(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(compile_module, "compile_unavailable_reason",
                        lambda: "torch.compile is unavailable here: Python 9 is not supported")
    monkeypatch.setattr(torch, "compile", lambda *a, **k: pytest.fail("torch.compile called"))
    eager = ICEMPlanner(FastPointMassEnv(), **TINY, seed=3, compile=False)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        planner = ICEMPlanner(FastPointMassEnv(), **TINY, seed=3, compile=True)
        for _ in range(3):
            torch.testing.assert_close(planner(start_td())["action"], eager(start_td())["action"])
    (message,) = _fallbacks(record)
    assert message.startswith("ICEMPlanner: compile=True cannot apply (torch.compile is unavailable")
    assert "Python 9" in message and not planner.compiled

    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        trainer = EnsembleTrainer(GNNEnsemble(4, 6, 2, static_dim=3, hidden=8), epochs=2,
                                  batch_size=16, seed=0, compile=True)
        trainer.fit(_transitions(40))
    (message,) = _fallbacks(record)
    assert [w.filename for w in record if w.category is CompileFallbackWarning] == [__file__]
    assert message.startswith("EnsembleTrainer: compile=True cannot apply")
    assert trainer.step_mode == "eager" and not trainer.compiled


def test_torch_compile_refusing_the_function_warns_once(monkeypatch: pytest.MonkeyPatch):
    def refusing(fn, **kwargs):
        raise RuntimeError("Windows not yet supported for torch.compile")

    monkeypatch.setattr(torch, "compile", refusing)
    with pytest.warns(UserWarning, match="torch.compile failed: RuntimeError: Windows") as record:
        planner = ICEMPlanner(FastPointMassEnv(), **TINY, seed=3, compile=True)
    assert len(_fallbacks(record.list)) == 1 and not planner.compiled
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning per call
        planner(start_td())
        planner(start_td())


def test_failing_first_compiled_call_warns_a_user_warning_once(monkeypatch: pytest.MonkeyPatch):
    def broken_compile(fn, **kwargs):
        def compiled(*args):
            raise RuntimeError("no C++ compiler")

        return compiled

    monkeypatch.setattr(torch, "compile", broken_compile)
    planner = ICEMPlanner(FastPointMassEnv(), **TINY, seed=3, compile=True)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for _ in range(3):
            planner(start_td())
    (message,) = _fallbacks(record)
    assert "torch.compile failed, running eagerly instead" in message


def test_a_misspelt_compile_option_is_an_error():
    with pytest.raises(TypeError, match="unexpected keyword argument 'moed'"):
        ICEMPlanner(FastPointMassEnv(), **TINY, compile={"moed": "default"})
