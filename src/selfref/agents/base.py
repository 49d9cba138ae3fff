"""The interface a URL method implements to plug into the DDPG backbone.

A method says only what is new about it: its networks, its intrinsic reward, its own update, and
(for competence-based methods) its skill logic. The backbone calls, in pretraining,
`update_and_reward(batch, step)` once per DDPG update, and the skill hooks from the training loop.
Methods without skills inherit no-op hooks.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

if TYPE_CHECKING:
    from selfref.envs import TimeStep
from selfref.replay import Batch, ReplayBuffer
from selfref.schema import MethodConfig

Meta = dict[str, np.ndarray]
C = TypeVar("C", bound=MethodConfig)


def settings(kind: type[C], cfg: C | None, overrides: dict[str, Any]) -> C:
    """A method's settings: its config (the defaults when None) with keyword overrides, checked
    (`MethodConfig.validate`). Each value is declared once, in `selfref.schema`."""
    return (kind() if cfg is None else cfg).with_settings(overrides)  # type: ignore[return-value]


class URLMethod(nn.Module):
    """Base class of the ten URL methods. Subclasses set `name` and implement two hooks:
    `update_and_reward` (the backbone's one call per update: the method's own step and the
    batch's intrinsic reward, sharing a forward pass where the reference code does) and the
    pure `compute_reward` (for transitions that are not a replay batch)."""

    name: ClassVar[str] = ""
    #: Dimension of the skill vector fed to actor and critic (0: no skills).
    skill_dim: int = 0

    #: Finetuning copies the whole pretrained critic, not only its trunk (URLB's ProtoRL).
    init_whole_critic: ClassVar[bool] = False
    #: > 0: each Q head outputs this many successor features ψ and Q = skill·ψ (APS, URLB's
    #: CriticSF; the skill is then the task vector w); 0: a scalar Q.
    critic_features: int = 0
    #: kNN methods measure a reward against a set of states: outside a replay batch they take a
    #: replay batch as that set (`compute_reward`'s `reference`).
    needs_reference: ClassVar[bool] = False

    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        """Intrinsic reward, (B, 1), without gradient, of transitions that are not a replay batch
        (the query module's rollouts, the forgetting probe's episodes). Pure: running
        statistics are read, never updated, and normalisers use them rather than the batch's
        own (a motionless episode must not score like a diverse one). kNN methods measure each
        row against `reference`'s states (a replay batch) when given, else among `batch`."""
        raise NotImplementedError

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """One step of the method's own networks on a replay batch, and that batch's intrinsic
        reward (B, 1) without gradient, computed as the reference code does (before or after
        the step, from the loss's forward pass or a second one). Running statistics and queues
        are updated here, never in `compute_reward`. Returns (reward, metrics namespaced
        `intr/...`)."""
        raise NotImplementedError

    def update(self, batch: Batch, step: int) -> dict[str, float]:
        """The method's step alone (its metrics), for analyses and tests."""
        return self.update_and_reward(batch, step)[1]

    # ------------------------------------------------------------------------------ skill hooks
    def init_meta(self) -> Meta:
        """The skill (or empty dict) an episode starts with."""
        return {}

    def update_meta(self, meta: Meta, global_step: int, time_step: TimeStep) -> Meta:
        """Called before each action: resample the skill on the method's schedule."""
        return meta

    # --------------------------------------------------------------- finetuning skill choice
    #: Set by `start_finetune`: skill methods switch to their finetuning logic (a fixed skill, a
    #: search over the seed frames, a regression of the task reward).
    finetuning: bool = False

    def start_finetune(self, num_seed_steps: int) -> None:
        """Called at the start (and on every resume) of finetuning; must not reset state that a
        checkpoint restored, so keep search state in buffers created in `__init__`."""
        self.finetuning = True

    @property
    def searching(self) -> bool:
        """True while a finetuning skill search by episode return is running. The backbone then
        acts with the policy even during the seed frames: scoring skills by the returns of
        uniform-random actions would compare noise."""
        return False

    def observe_episode(self, meta: Meta, episode_return: float) -> None:
        """After each training episode, with the skill it ran: for skill search by return."""

    def finetune_step(self, replay: ReplayBuffer, global_step: int) -> None:
        """Once per finetuning step, after the transition is stored (e.g. APS's regression)."""

    # -------------------------------------------------------------------------------- snapshots
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """The method's optimisers by name, so that checkpoints can restore them."""
        return {}

    def full_state_dict(self) -> dict[str, Any]:
        return {
            "modules": self.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers().items()},
        }

    def load_full_state_dict(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state["modules"])
        for key, opt in self.optimizers().items():
            if key in state["optimizers"]:
                opt.load_state_dict(state["optimizers"][key])


class RunningMeanStd(nn.Module):
    """Running mean/variance over batches (Chan et al.'s parallel update), kept as buffers so it
    travels with the method's state dict. As URLB's `utils.RMS`: the mean starts at 0, the
    variance at 1 with a prior count `epsilon`, and a batch's variance is the unbiased one."""

    mean: Tensor
    var: Tensor
    count: Tensor

    def __init__(
        self, shape: tuple[int, ...] = (1,), epsilon: float = 1e-4, unbiased: bool = True
    ) -> None:
        super().__init__()
        self.unbiased = unbiased
        self.register_buffer("mean", torch.zeros(shape))
        self.register_buffer("var", torch.ones(shape))
        self.register_buffer("count", torch.tensor(epsilon))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        batch_mean = x.mean(dim=0)
        batch_var = x.var(dim=0, unbiased=self.unbiased)
        n = x.shape[0]
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * n / total
        self.var.copy_(
            (self.var * self.count + batch_var * n + delta.square() * self.count * n / total)
            / total
        )
        self.count.copy_(total)
