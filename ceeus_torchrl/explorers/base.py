"""What every scripted explorer shares: batches, episode starts, seeding and action noise.

A scripted explorer is a hand-written, noisy controller that makes the robot
touch, push, grasp, lift and drop objects, with no model and no planning. Its
data are rich in object interactions, so a world model trained on them can be
checked on the zero-shot tasks apart from whether curious free play finds such
interactions (docs/results.md, "Zero-shot by parts").

:class:`ScriptedExplorer` is a TensorDict module: it reads the observation and
``"is_init"`` (TorchRL's ``InitTracker``) and writes ``"action"``, for a single
env or a batch. A subclass implements two methods on one env's NumPy
observation: :meth:`ScriptedExplorer.new_episode` (the per-episode state) and
:meth:`ScriptedExplorer.act` (one action, in [-1, 1]).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS

__all__ = ["ScriptedExplorer", "Waypoint", "WaypointExplorer"]


class ScriptedExplorer(TensorDictModuleBase):
    """Base class of the noisy scripted explorers (one subclass per env).

    Each env of a batch has its own episode state and its own NumPy generator,
    seeded at the start of every episode from ``seed`` and the episode's first
    observation. An episode's actions are thus fixed by the explorer's seed and
    the env's (seeded) reset, whatever else was drawn before: a collection is
    reproducible, and a run resumed at an episode boundary continues exactly,
    on any worker.

    Args:
        action_dim: the env's action size.
        noise_std: std of the Gaussian noise added to every scripted action
            (before clipping to [-1, 1]).
        seed: the explorer's seed.
    """

    in_keys = [AGENT_OBS, OBJECTS_OBS, "is_init"]
    out_keys = [ACTION]

    def __init__(self, action_dim: int, *, noise_std: float = 0.1, seed: int = 0) -> None:
        super().__init__()
        if not noise_std >= 0:
            raise ValueError(f"{type(self).__name__}: noise_std must be >= 0, got {noise_std}")
        self.action_dim = int(action_dim)
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self._states: list[dict[str, Any] | None] = []
        self._rngs: list[np.random.Generator] = []

    # ------------------------------------------------------------ subclass hooks
    def new_episode(self, rng: np.random.Generator, agent: np.ndarray,
                    objects: np.ndarray) -> dict[str, Any]:
        """The state of a new episode from its first observation (float64 arrays)."""
        raise NotImplementedError

    def act(self, state: dict[str, Any], rng: np.random.Generator, agent: np.ndarray,
            objects: np.ndarray) -> np.ndarray:
        """One scripted action ``[action_dim]`` (noise is added by the caller); may update ``state``."""
        raise NotImplementedError

    # ------------------------------------------------------------ TensorDict API
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        agent = tensordict.get(AGENT_OBS).detach().to("cpu", torch.float64)
        objects = tensordict.get(OBJECTS_OBS).detach().to("cpu", torch.float64)
        agent = agent.reshape(-1, agent.shape[-1]).numpy()
        objects = objects.reshape(-1, *objects.shape[-2:]).numpy()
        rows = agent.shape[0]
        init = tensordict.get("is_init", None)
        # Without "is_init" an env's episode state lives on until the batch shape changes.
        init = (np.zeros(rows, dtype=bool) if init is None
                else init.detach().cpu().reshape(rows, -1)[:, 0].numpy())
        if len(self._states) != rows:  # a new batch shape: every env starts afresh
            self._states, self._rngs = [None] * rows, [None] * rows
        actions = np.empty((rows, self.action_dim))
        for i in range(rows):
            if init[i] or self._states[i] is None:
                self._rngs[i] = self._episode_generator(agent[i], objects[i])
                self._states[i] = self.new_episode(self._rngs[i], agent[i], objects[i])
            rng = self._rngs[i]
            action = np.asarray(self.act(self._states[i], rng, agent[i], objects[i]), float)
            actions[i] = action + self.noise_std * rng.standard_normal(self.action_dim)
        actions = np.clip(actions, -1.0, 1.0)
        device = tensordict.device or tensordict.get(AGENT_OBS).device
        tensordict.set(ACTION, torch.as_tensor(actions, dtype=torch.float32, device=device)
                       .reshape(*batch, self.action_dim))
        return tensordict

    def _episode_generator(self, agent: np.ndarray, objects: np.ndarray) -> np.random.Generator:
        """The generator of an episode: from the seed and the episode's first observation."""
        first = np.concatenate([agent.ravel(), objects.ravel()])
        words = np.frombuffer(first.astype(np.float64).tobytes(), dtype=np.uint32)
        return np.random.default_rng(np.random.SeedSequence([self.seed, *words.tolist()]))

    @staticmethod
    def toward(position: np.ndarray, target: np.ndarray, scale: float) -> np.ndarray:
        """The action that moves ``position`` to ``target`` by at most ``scale`` per unit action."""
        return np.clip((np.asarray(target) - position) / scale, -1.0, 1.0)


class Waypoint(NamedTuple):
    """One leg of a scripted plan.

    Attributes:
        target: the point ``[3]`` to move to, from the objects ``[N, d]`` (re-read
            every step, so it follows a moving object); ``None`` holds still.
        fingers: the finger action during the leg (+1 open, -1 closed).
        tolerance: the leg ends once the hand is this close to the target (0: never).
        max_steps: the leg ends after this many steps in any case.
    """

    target: Callable[[np.ndarray], np.ndarray] | None
    fingers: float
    tolerance: float
    max_steps: int


class WaypointExplorer(ScriptedExplorer):
    """An explorer whose skills are plans of :class:`Waypoint` for a mocap-driven hand.

    A subclass draws the next plan (:meth:`plan`) whenever the last one is
    done, says where the hand is (:attr:`hand`: a slice of the agent vector)
    and how far one unit of action moves it (:attr:`step_scale`, m), and lays
    out the action (:meth:`action`).
    """

    hand: slice = slice(0, 3)
    step_scale: float

    def plan(self, state: dict[str, Any], rng: np.random.Generator,
             objects: np.ndarray) -> list[Waypoint]:
        """The waypoints of the next skill."""
        raise NotImplementedError

    def action(self, move: np.ndarray, fingers: float) -> np.ndarray:
        """The env's action from the hand's move ``[3]`` and the finger action."""
        return np.append(move, fingers)

    def limit(self, state: dict[str, Any], target: np.ndarray) -> np.ndarray:
        """Keep a target where the hand may go (default: anywhere)."""
        return target

    def new_episode(self, rng, agent, objects) -> dict[str, Any]:
        return {"plan": [], "steps": 0, "hold": None}

    def act(self, state, rng, agent, objects) -> np.ndarray:
        hand = agent[self.hand]
        while True:
            if not state["plan"]:
                state.update(plan=list(self.plan(state, rng, objects)), steps=0, hold=None)
            leg = state["plan"][0]
            if leg.target is None:  # hold where the hand is
                if state["hold"] is None:
                    state["hold"] = hand.copy()
                target = state["hold"]
            else:
                target = np.asarray(leg.target(objects), dtype=float)
            reached = leg.tolerance > 0 and np.linalg.norm(target - hand) < leg.tolerance
            if state["steps"] < leg.max_steps and not reached:
                break
            state["plan"].pop(0)
            state["steps"], state["hold"] = 0, None
        state["steps"] += 1
        move = self.toward(hand, self.limit(state, target), self.step_scale)
        return self.action(move, leg.fingers)
