"""Real transitions read off a replay buffer or a TensorDict into the flat tensors a world
model trains on (the collector layout: see :mod:`ceeus_torchrl.models.training`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer

from ceeus_torchrl.keys import ACTION, AGENT_OBS, OBJECTS_OBS, OBJECTS_STATIC


def transition_entry(td: TensorDictBase, key: NestedKey, what: str, expected: str) -> torch.Tensor:
    """``td[key]``, or a ``KeyError`` saying who (``what``) missed it and what was ``expected``."""
    value = td.get(key, None)
    if value is None:
        raise KeyError(f"{what}: the transitions lack {key!r}; expected {expected}")
    return value



@dataclass
class Transitions:
    """Real transitions as flat tensors (leading dim ``T``)."""

    agent: torch.Tensor
    objects: torch.Tensor
    static: torch.Tensor | None
    action: torch.Tensor
    next_agent: torch.Tensor
    next_objects: torch.Tensor

    def __len__(self) -> int:
        return self.agent.shape[0]

    def slice(self, start: int, stop: int | None = None) -> Transitions:
        """Transitions ``[start:stop]``."""
        sl = slice(start, stop)
        return Transitions(
            self.agent[sl],
            self.objects[sl],
            None if self.static is None else self.static[sl],
            self.action[sl],
            self.next_agent[sl],
            self.next_objects[sl],
        )

    def index(self, idx: torch.Tensor) -> Transitions:
        """Transitions at an index tensor of any shape (e.g. ``[E, batch]``)."""
        return Transitions(
            self.agent[idx],
            self.objects[idx],
            None if self.static is None else self.static[idx],
            self.action[idx],
            self.next_agent[idx],
            self.next_objects[idx],
        )

    def to_tensordict(self) -> TensorDict:
        """The transitions in the collector layout, batch size = the leading dims of ``agent``.

        Examples:
            >>> import torch
            >>> t = Transitions(torch.zeros(5, 8, 2), torch.zeros(5, 8, 3, 4), None,
            ...                 torch.zeros(5, 8, 2), torch.zeros(5, 8, 2), torch.zeros(5, 8, 3, 4))
            >>> td = t.to_tensordict()
            >>> td.batch_size, td["next", "objects", "observation"].shape
            (torch.Size([5, 8]), torch.Size([5, 8, 3, 4]))
        """
        entries = {
            AGENT_OBS: self.agent,
            OBJECTS_OBS: self.objects,
            ACTION: self.action,
            ("next", *AGENT_OBS): self.next_agent,
            ("next", *OBJECTS_OBS): self.next_objects,
        }
        if self.static is not None:
            entries[OBJECTS_STATIC] = self.static
        return TensorDict(entries, batch_size=self.agent.shape[:-1])


def transitions_tensordict(data: ReplayBuffer | TensorDictBase, what: str) -> TensorDictBase:
    """All transitions of a replay buffer (its storage, in order) or a TensorDict.

    Args:
        data: a TorchRL replay buffer, or a TensorDict of transitions with at
            least one batch dim.
        what: who reads them, for the error messages.

    Raises:
        ValueError: for an empty buffer or an unbatched TensorDict.
        TypeError: for anything else.
    """
    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise ValueError(f"{what}: the replay buffer is empty")
        td = data[:]
    elif isinstance(data, TensorDictBase):
        td = data
    else:
        raise TypeError(f"{what}: expected a ReplayBuffer or a TensorDict, got {type(data).__name__}")
    if td.batch_dims == 0:
        raise ValueError(f"{what}: the transitions need at least one batch dim")
    return td


def read_transitions(
    data: ReplayBuffer | TensorDictBase,
    *,
    static: bool,
    device: torch.device | str | None = None,
) -> Transitions:
    """Read all transitions of a replay buffer (or a TensorDict) in the collector layout.

    Args:
        data: a TorchRL replay buffer, or a TensorDict of transitions; any
            batch dims are flattened in storage order.
        static: whether to read ``("objects", "static")``.
        device: where to put the tensors (default: where they are).

    Returns:
        The flattened :class:`Transitions`.
    """
    td = transitions_tensordict(data, "read_transitions")

    def flat(key, trailing: int) -> torch.Tensor:
        value = transition_entry(td, key, "read_transitions", "the collector layout (root "
                                 "state keys + 'action', and ('next', state keys))")
        value = value.reshape(-1, *value.shape[value.dim() - trailing :])
        return value.to(device) if device is not None else value

    return Transitions(
        agent=flat(AGENT_OBS, 1),
        objects=flat(OBJECTS_OBS, 2),
        static=flat(OBJECTS_STATIC, 2) if static else None,
        action=flat(ACTION, 1),
        next_agent=flat(("next", *AGENT_OBS), 1),
        next_objects=flat(("next", *OBJECTS_OBS), 2),
    )
