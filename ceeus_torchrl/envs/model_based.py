"""The object-centric model-based env: imagination inside a world-model ensemble.

:class:`ObjectCentricModelEnv` is an ordinary TorchRL ``ModelBasedEnvBase``
and implements :class:`ceeus_torchrl.planners.ImaginationEnv`, the small
interface of the planner's tensor fast path. The imagined-step loop exists
once, in :meth:`ObjectCentricModelEnv.imagine`.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator, Mapping
from contextlib import ExitStack, contextmanager

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import WorldModelWrapper

from ceeus_torchrl.keys import ACTION, REWARD_PER_MEMBER
from ceeus_torchrl.planners.imagination import State, StepFn

__all__ = ["REWARD_PER_MEMBER", "ObjectCentricModelEnv"]

_STATE_ROOTS = ("agent", "objects")


def _unbatch(spec, batch_dims: int):
    for _ in range(batch_dims):
        spec = spec[0]
    return spec


class ObjectCentricModelEnv(ModelBasedEnvBase):
    """A never-done TorchRL model env over an ensemble world model.

    The env is batch-unlocked with ``batch_size=()``; a td of batch ``[*B]``
    carries every state leaf with the ensemble dim right after the batch dims
    (agent ``[*B, E, d_agent]``, objects ``[*B, E, N, d_obj]``, static and goal
    expanded likewise), so each member rolls out its own trajectory under the
    shared action ``[*B, A]``. State keys are those of the real env. A state
    without the ensemble dim (a real observation) is expanded on the way in,
    by :meth:`reset` and by :meth:`step` alike, so TorchRL's own
    ``CEMPlanner``/``MPPIPlanner`` can drive the env from real tds unchanged.

    The reward is the reward module's ``"reward"``: if the module returns it
    per member (``[*B, E, 1]``), the env reports the member mean and keeps
    the per-member values under ``"reward_per_member"``.

    Besides the TensorDict path, :meth:`expand_state` and :meth:`imagine` are
    the tensor fast path (:class:`ceeus_torchrl.planners.ImaginationEnv`):
    :meth:`imagine_step` is one imagined step, :meth:`imagine` the loop over the horizon that
    calls the raw modules with static shapes and no TensorDict per step.

    Args:
        world_model: ``WorldModelWrapper(transition_model, reward_model)``; the
            transition writes the next state over the state keys (docs/library.md, "Conventions").
        state_spec: observation spec of the state keys WITHOUT the ensemble dim
            (the real env's, un-batched).
        action_spec: the action spec (un-batched).
        ensemble_size: ``E``; defaults to ``transition.ensemble_size``.
        reward_spec: defaults to ``Unbounded((1,))``.
        done_spec: defaults to bool ``done``/``terminated`` of shape ``(1,)``.
        device: device of the env.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl.modules import WorldModelWrapper
        >>> from ceeus_torchrl.models import GNNEnsemble
        >>> model = GNNEnsemble(agent_dim=4, object_dim=6, action_dim=2, hidden=16)
        >>> class AgentCost(torch.nn.Module):
        ...     def forward(self, agent):
        ...         return -agent.norm(dim=-1).mean(-1, keepdim=True)
        >>> reward = TensorDictModule(AgentCost(), [("agent", "observation")], ["reward"])
        >>> spec = Composite(
        ...     agent=Composite(observation=Unbounded((4,))),
        ...     objects=Composite(observation=Unbounded((3, 6)), shape=(3,)),
        ... )
        >>> env = ObjectCentricModelEnv(
        ...     WorldModelWrapper(model, reward), state_spec=spec,
        ...     action_spec=Bounded(-1.0, 1.0, (2,)),
        ... )
        >>> real = spec.zero()
        >>> state = env.expand_state(real.unsqueeze(0).expand(7))
        >>> env.imagine(state, torch.zeros(7, 10, 2)).shape
        torch.Size([7, 10])
    """

    def __init__(
        self,
        world_model: WorldModelWrapper,
        *,
        state_spec: Composite,
        action_spec,
        ensemble_size: int | None = None,
        reward_spec=None,
        done_spec: Composite | None = None,
        device: torch.device | str | None = "cpu",
    ) -> None:
        super().__init__(world_model, device=device, batch_size=torch.Size([]))
        self.transition_model = world_model.get_transition_model_operator()
        self.reward_model = world_model.get_reward_operator()
        if ensemble_size is None:
            ensemble_size = getattr(self.transition_model, "ensemble_size", None)
            if ensemble_size is None:
                ensemble_size = getattr(
                    self.transition_model.module, "ensemble_size", None
                )
            if ensemble_size is None:
                raise ValueError(
                    "ensemble_size not given and the transition model has no 'ensemble_size'"
                )
        self.ensemble_size = int(ensemble_size)
        self._state_shapes: dict[NestedKey, torch.Size] = {}
        obs_spec = Composite(device=self.device)
        for key in state_spec.keys(True, True):
            leaf = state_spec[key]
            self._state_shapes[key] = leaf.shape
            obs_spec[key] = Unbounded(
                (self.ensemble_size, *leaf.shape), dtype=leaf.dtype, device=self.device
            )
        if not self._state_shapes:
            raise ValueError("state_spec has no leaves")
        self._real_state_spec = state_spec.clone().to(self.device)
        self.observation_spec = obs_spec
        self.action_spec = action_spec.clone().to(self.device)
        self.reward_spec = (
            Unbounded((1,), device=self.device)
            if reward_spec is None
            else reward_spec.clone().to(self.device)
        )
        if done_spec is not None:
            self.done_spec = done_spec.clone().to(self.device)
        # Static key lists of the fast path.
        self._tr_in = list(self.transition_model.in_keys)
        self._tr_out = list(self.transition_model.out_keys)
        self._rw_in = list(self.reward_model.in_keys)
        for key in self._tr_out:
            if key not in self._state_shapes:
                raise KeyError(
                    f"transition out_key {key!r} is not a state key of the env"
                )
        self._needed = [
            k for k in dict.fromkeys(self._tr_in + self._rw_in) if k != ACTION
        ]
        for key in self._needed:
            if key not in self._state_shapes:
                raise KeyError(f"model in_key {key!r} is not a state key of the env")

    # ----------------------------------------------------------- construction
    @classmethod
    def from_env(
        cls,
        env: EnvBase,
        world_model: WorldModelWrapper,
        *,
        ensemble_size: int | None = None,
        device: torch.device | str | None = None,
    ) -> ObjectCentricModelEnv:
        """Build the model env from a real env's (un-batched) specs.

        The state keys are the real observation leaves under ``"agent"`` and
        ``"objects"`` (so ``"success"`` and other non-state entries are left
        out); the action and done specs are the real env's.

        Args:
            env: the real env (batched envs are un-batched by indexing).
            world_model: ``WorldModelWrapper(transition_model, reward_model)``.
            ensemble_size: ``E``; defaults to the transition model's.
            device: defaults to the real env's device (or CPU).
        """
        nb = len(env.batch_size)
        obs = _unbatch(env.observation_spec, nb)
        state = Composite()
        for key in obs.keys(True, True):
            root = key[0] if isinstance(key, tuple) else key
            if root in _STATE_ROOTS:
                state[key] = obs[key]
        if not list(state.keys(True, True)):
            raise ValueError(
                f"the real env has no observation leaves under {_STATE_ROOTS}: "
                f"{list(obs.keys(True, True))}"
            )
        device = device if device is not None else (env.device or "cpu")
        return cls(
            world_model,
            state_spec=state,
            action_spec=_unbatch(env.action_spec, nb),
            ensemble_size=ensemble_size,
            done_spec=_unbatch(env.full_done_spec, nb),
            device=device,
        )

    # ------------------------------------------------------------- fast path
    def _expand(
        self, key: NestedKey, value: torch.Tensor, batch_dims: int
    ) -> torch.Tensor:
        base = self._state_shapes.get(key)
        if base is None:
            return value
        if value.dim() == batch_dims + len(base):
            return value.unsqueeze(batch_dims).expand(
                *value.shape[:batch_dims], self.ensemble_size, *value.shape[batch_dims:]
            )
        if value.dim() == batch_dims + len(base) + 1:
            if value.shape[batch_dims] != self.ensemble_size:
                raise ValueError(
                    f"{key!r}: expected ensemble dim {self.ensemble_size} at position "
                    f"{batch_dims}, got shape {tuple(value.shape)}"
                )
            return value
        raise ValueError(
            f"{key!r}: shape {tuple(value.shape)} fits neither [*B, {tuple(base)}] nor "
            f"[*B, E, {tuple(base)}] with {batch_dims} batch dims"
        )

    def expand_state(self, tensordict: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        """Tensors (with the ensemble dim) of every key the models read, except the action.

        Args:
            tensordict: a real-env td of batch ``[*B]`` (no ensemble dim), or a
                model-env td (already expanded; returned as is).

        Returns:
            ``{key: tensor [*B, E, ...]}`` for the transition and reward in_keys.
        """
        nb = tensordict.batch_dims
        out: dict[NestedKey, torch.Tensor] = {}
        for key in self._needed:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"expand_state: the input td has no entry {key!r}")
            out[key] = self._expand(key, value, nb)
        return out

    def _reset_reward_context(self, state: Mapping[NestedKey, torch.Tensor]) -> None:
        for obj in (self.reward_model, getattr(self.reward_model, "module", None)):
            fn = getattr(obj, "reset_context", None)
            if fn is not None:
                fn(dict(state))
                return

    @contextmanager
    def prepared(
        self, matmul_dtype: torch.dtype | None = None
    ) -> Iterator[ObjectCentricModelEnv]:
        """Let the models precompute their inference weights for a block of calls (nestable).

        Enters the ``prepared()`` context of the transition and reward
        modules that have one (e.g. :meth:`GNNEnsembleNet.prepared`, which
        folds the GNN's weights once instead of at every model step). The
        planner enters it once per planning call; :meth:`imagine` enters it
        too (nesting is free). Results are unchanged.

        Args:
            matmul_dtype: passed to the modules whose ``prepared()`` takes it
                (reduced-precision GEMMs, e.g. ``torch.bfloat16``); a
                ``ValueError`` when none does.
        """
        kwargs = {} if matmul_dtype is None else {"matmul_dtype": matmul_dtype}
        taken = False
        with ExitStack() as stack:
            for op in (self.transition_model, self.reward_model):
                for obj in (op, getattr(op, "module", None)):
                    fn = getattr(obj, "prepared", None)
                    if callable(fn):
                        if kwargs and "matmul_dtype" in inspect.signature(fn).parameters:
                            stack.enter_context(fn(**kwargs))
                            taken = True
                        else:
                            stack.enter_context(fn())
                        break
            if kwargs and not taken:
                raise ValueError(
                    f"matmul_dtype={matmul_dtype}: neither the transition nor the reward "
                    "model supports reduced-precision inference (GNNEnsemble does)"
                )
            yield self

    def imagine_step(self, state: State, action: torch.Tensor) -> tuple[State, torch.Tensor]:
        """One imagined step on tensors: the next state and the reward.

        Calls ``transition.module`` and ``reward.module`` directly, with no
        TensorDict (the planner's hot loop; static shapes, so it compiles).

        Args:
            state: ``{key: tensor [*B, E, ...]}`` as :meth:`expand_state` returns.
            action: ``[*B, A]``, shared by all members.

        Returns:
            The next state and the reward ``[*B]`` (member mean) or ``[*B, E]``
            (where the reward module returns per-member rewards ``[*B, E, 1]``).
        """
        tensors = dict(state)
        tensors[ACTION] = action
        outs = self.transition_model.module(*[tensors[k] for k in self._tr_in])
        if not isinstance(outs, (tuple, list)):
            outs = (outs,)
        nxt = dict(state)
        for key, value in zip(self._tr_out, outs, strict=True):
            nxt[key] = value
        tensors.update(nxt)
        reward = self.reward_model.module(*[tensors[k] for k in self._rw_in])
        if isinstance(reward, (tuple, list)):
            reward = reward[0]
        return nxt, reward.squeeze(-1)

    def imagine(
        self,
        state: Mapping[NestedKey, torch.Tensor],
        actions: torch.Tensor,
        *,
        step: StepFn | None = None,
    ) -> torch.Tensor:
        """Roll every member forward under ``actions`` and return the per-step rewards.

        The reward module's per-rollout context is reset once with the initial state.

        Args:
            state: ``{key: tensor [*B, E, ...]}`` as :meth:`expand_state` returns.
            actions: ``[*B, H, A]``, shared by all members.
            step: a drop-in for :meth:`imagine_step` (e.g. its ``torch.compile``'d form).

        Returns:
            Rewards ``[*B, H]``, or ``[*B, H, E]`` where the reward module
            returns per-member rewards.
        """
        missing = [k for k in self._needed if k not in state]
        if missing:
            raise KeyError(f"imagine: state lacks {missing}")
        if actions.dim() < 2:
            raise ValueError(f"actions must be [*B, H, A], got shape {tuple(actions.shape)}")
        # Contiguous copies: the first step then sees the strides of the later
        # ones, so a compiled step compiles once.
        tensors = {key: value.contiguous() for key, value in state.items()}
        self._reset_reward_context(tensors)
        step = step or self.imagine_step
        with self.prepared():
            rewards = []
            for t in range(actions.shape[-2]):
                tensors, reward = step(tensors, actions[..., t, :])
                rewards.append(reward)
        return torch.stack(rewards, dim=actions.dim() - 2)

    # ------------------------------------------------------- TensorDict path
    def _state_td(self, tensordict: TensorDictBase) -> TensorDict:
        nb = tensordict.batch_dims
        out = TensorDict({}, batch_size=tensordict.batch_size, device=self.device)
        for key in self._state_shapes:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(
                    f"{type(self).__name__}: the input td has no state entry {key!r}"
                )
            out.set(key, self._expand(key, value, nb))
        return out

    def _done_entries(self, td: TensorDict) -> None:
        shape = (*td.batch_size, 1)
        for key in self.done_keys:
            td.set(key, torch.zeros(shape, dtype=torch.bool, device=self.device))

    def reset(
        self, tensordict: TensorDictBase | None = None, **kwargs
    ) -> TensorDictBase:
        """Reset to a real observation, expanded to the ``E`` members.

        Args:
            tensordict: a td of batch ``[*B]`` holding the state keys, with or
                without the ensemble dim; ``None`` draws a random state from the
                real state spec.

        Returns:
            A new td of batch ``[*B]`` with the expanded state and zero done flags
            (the input td itself is not modified: its ``"objects"`` sub-td is
            batched ``[*B, N]`` and cannot hold member-expanded entries).
        """
        if tensordict is not None:
            work = (
                self._state_td(tensordict)
                if self._has_state(tensordict)
                else TensorDict(
                    {}, batch_size=tensordict.batch_size, device=self.device
                )
            )
            for key in ("_reset",):
                if key in tensordict.keys():
                    work.set(key, tensordict.get(key))
            tensordict = work
        return super().reset(tensordict, **kwargs)

    def _has_state(self, tensordict: TensorDictBase) -> bool:
        keys = set(tensordict.keys(True, True))
        return any(k in keys for k in self._state_shapes)

    def _reset(
        self, tensordict: TensorDictBase | None = None, **kwargs
    ) -> TensorDictBase:
        if tensordict is None or not self._has_state(tensordict):
            batch = () if tensordict is None else tensordict.batch_size
            real = self._real_state_spec.rand()
            real = real.expand(*batch, *real.batch_size) if batch else real
            source = TensorDict({}, batch_size=batch, device=self.device)
            for key in self._state_shapes:
                value = real.get(key)
                source.set(
                    key,
                    value.expand(*batch, *value.shape[len(batch) :])
                    if batch
                    else value,
                )
            tensordict = source
        out = self._state_td(tensordict)
        self._done_entries(out)
        self._reset_reward_context({k: out.get(k) for k in self._needed})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        key, base = next(iter(self._state_shapes.items()))
        from_real = tensordict.get(key).dim() == tensordict.batch_dims + len(base)
        work = self._state_td(tensordict)
        if from_real:  # imagination starts here (e.g. env.rollout from a real state)
            self._reset_reward_context({k: work.get(k) for k in self._needed})
        work.set(ACTION, tensordict.get(ACTION))
        work = self.world_model(work)
        out = work.select(*self._state_shapes)
        reward = work.get("reward")
        if reward.dim() == work.batch_dims + 2:  # per member [*B, E, 1]
            out.set(REWARD_PER_MEMBER, reward)
            reward = reward.mean(dim=-2)
        out.set("reward", reward)
        self._done_entries(out)
        return out

    # ------------------------------------------------------- never done
    def any_done(self, tensordict: TensorDictBase) -> bool:
        """Imagination never ends: no ``done.any()`` synchronisation."""
        return False

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Imagination never ends: identity."""
        return tensordict
