"""How an add-on conditions the backbone's networks on an extra input (Self-Reference does).

The actor's and the critics' first layer after the trunk reads [feature, u] with u ∈ R^dim. Its
u columns are a weight of their own (`ref_weight`, (dim, out)), so an add-on contributes a term
u @ W. A per-network `ExtraModule` computes that term from the network's input x and the row's
add-on inputs (without forming u where folding is cheaper); with no module the inputs are u
itself. The backbone knows only this interface; `selfref.sr` implements it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar, Protocol

import numpy as np
from torch import Tensor, nn

from selfref.replay import Batch


class ExtraModule(nn.Module):
    """A network's own part of an add-on (it trains with the network, and is saved with it)."""

    def project(self, x: Tensor, inputs: Tensor, weight: Tensor) -> Tensor:
        """u @ weight for x (B, in_dim) and the rows' inputs, weight (dim, out) → (B, out)."""
        raise NotImplementedError


class ExtraInput(Protocol):
    """What DDPG asks of an add-on that feeds its networks an extra input."""

    #: Key of the add-on's state in the agent's checkpoints and snapshots, and its name in
    #: messages.
    state_key: ClassVar[str]
    display_name: ClassVar[str]

    @property
    def dim(self) -> int:
        """The width of u."""
        ...

    @property
    def reuse_critic_term(self) -> bool:
        """Whether the actor update reuses the critic update's u-term (before its step)."""
        ...

    @property
    def freeze_pretrained_critic(self) -> bool:
        """Whether finetuning from a snapshot freezes the critic's module."""
        ...

    def module(self, in_dim: int) -> ExtraModule | None:
        """A fresh module for a network whose input is in_dim wide; None: the inputs are u."""
        ...

    def act_inputs(self, keys: np.ndarray | None, evaluating: bool) -> Tensor:
        """One acting row's inputs, from what the loop stored for the step (`keys`)."""
        ...

    def batch_inputs(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """The inputs of a minibatch's states and of its n-step next states."""
        ...

    def project_many(
        self, x: Tensor, inputs: Tensor, consumers: Sequence[tuple[ExtraModule, Tensor]]
    ) -> list[Tensor]:
        """`module.project(x, inputs, weight)` for several (module, weight) pairs at once (the
        actor's and the target critic's on the next state)."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def snapshot_state_dict(self) -> dict[str, Any]: ...

    def load_snapshot(self, state: dict[str, Any]) -> None: ...
