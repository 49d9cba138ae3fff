"""SMM — State Marginal Matching (Lee et al., 2019, arXiv:1906.05274), as in URLB's code.

With a uniform target p*(s), matching state marginals maximises the state entropy of a mixture of
skill policies, H[s] = H[s|z] + H[z] − H[z|s]: a VAE on (s, z) estimates −log q(s|z) by its
reconstruction error, a discriminator d(z|s) gives H[z|s] as its cross-entropy, and p(z) is
uniform over `skill_dim` one-hot skills, one per episode. The reward on the transition's state is

    r = state_ent_coef · ‖(s, z) − dec(enc(s, z))‖² + latent_ent_coef · log|Z|
        + latent_cond_ent_coef · CE(d(s), z)

with the signs of URLB's and the SMM authors' code; the paper's eq. 3 has + log d(z|s) = −CE
(`latent_cond_ent_coef=-1`). Finetuning tries each skill for one episode that starts after the
seed steps (whose uniform random actions cannot tell skills apart) and keeps the best return;
URLB's code placed this search in pretraining, where it never fired.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from selfref.agents.base import Meta, URLMethod, settings
from selfref.agents.diayn import one_hot_skill
from selfref.replay import Batch, ReplayBuffer
from selfref.schema import SMMConfig
from selfref.utils import make_adam, mlp, weight_init


class SMM(URLMethod):
    name = "smm"

    ft_returns: Tensor
    ft_step: Tensor
    ft_episode_start: Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        cfg: SMMConfig | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        cfg = settings(SMMConfig, cfg, overrides)
        self.cfg: SMMConfig = cfg
        self.skill_dim = cfg.skill_dim
        self.vae_beta = cfg.vae_beta
        self.coefs = (cfg.state_ent_coef, cfg.latent_ent_coef, cfg.latent_cond_ent_coef)
        self.code_dim = cfg.code_dim
        # Gaussian encoder [mu, log var] and decoder on (s, z): the squared reconstruction error
        # is −log q(s|z) + const under a unit-variance Gaussian likelihood.
        self.vae = nn.ModuleDict(
            {
                "enc": mlp(obs_dim + cfg.skill_dim, cfg.vae_hidden_dim, 2 * cfg.code_dim),
                "dec": mlp(cfg.code_dim, cfg.vae_hidden_dim, obs_dim + cfg.skill_dim),
            }
        )
        self.discriminator = mlp(obs_dim, hidden_dim, cfg.skill_dim)
        self.apply(weight_init)
        # URLB's encoder ends in two layers, enc_mu and enc_logvar, each initialised orthogonal
        # on its own: the fused layer's two row blocks likewise (not one orthogonal matrix).
        with torch.no_grad():
            enc = self.vae["enc"]
            assert isinstance(enc, nn.Sequential) and isinstance(enc[-1], nn.Linear)
            head: Tensor = enc[-1].weight
            nn.init.orthogonal_(head[: cfg.code_dim])
            nn.init.orthogonal_(head[cfg.code_dim :])
        self.vae_opt = make_adam(self.vae.parameters(), cfg.vae_lr)
        self.disc_opt = make_adam(self.discriminator.parameters(), cfg.sp_lr)
        self.num_seed_steps = 0
        # Finetuning search state, in buffers so a resumed run continues the same search.
        self.register_buffer(
            "ft_returns", torch.full((cfg.skill_dim,), float("nan"))
        )  # NaN: untried
        self.register_buffer("ft_step", torch.tensor(0))  # global step, from finetune_step
        self.register_buffer("ft_episode_start", torch.tensor(0))

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"vae": self.vae_opt, "discriminator": self.disc_opt}

    # ------------------------------------------------------------------------------- reward
    def _terms(self, batch: Batch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Per-sample (h_s_z, h_z_s) and the two losses, on the state the skill acted from."""
        z = batch.extras["skill"]
        x = torch.cat([batch.obs, z], dim=1)
        mu, logvar = self.vae["enc"](x).chunk(2, dim=1)
        noise = torch.randn(x.shape[0], self.code_dim, device=x.device)
        recon = self.vae["dec"](mu + noise * (0.5 * logvar).exp())
        sq_err = (recon - x).square()
        kl = -0.5 * (1 + logvar - mu.square() - logvar.exp()).sum(dim=1).mean()
        vae_loss = self.vae_beta * kl + sq_err.mean()
        h_z_s = F.cross_entropy(self.discriminator(batch.obs), z.argmax(dim=1), reduction="none")
        return sq_err.sum(dim=1, keepdim=True), h_z_s.unsqueeze(1), vae_loss, h_z_s.mean()

    def _reward(self, h_s_z: Tensor, h_z_s: Tensor) -> Tensor:
        c_s, c_z, c_zs = self.coefs
        return c_s * h_s_z + c_z * math.log(self.skill_dim) + c_zs * h_z_s

    def update_and_reward(self, batch: Batch, step: int) -> tuple[Tensor, dict[str, float]]:
        """One forward serves both steps and the reward (pre-step terms), as in URLB."""
        h_s_z, h_z_s, vae_loss, disc_loss = self._terms(batch)
        self.vae_opt.zero_grad(set_to_none=True)
        self.disc_opt.zero_grad(set_to_none=True)
        (vae_loss + disc_loss).backward()  # disjoint parameters: two independent steps
        self.vae_opt.step()
        self.disc_opt.step()
        return self._reward(h_s_z.detach(), h_z_s.detach()), {
            "intr/smm_vae_loss": vae_loss.item(),
            "intr/smm_disc_loss": disc_loss.item(),
            "intr/smm_state_ent": h_s_z.mean().item(),
        }

    def compute_reward(self, batch: Batch, reference: Batch | None = None) -> Tensor:
        with torch.no_grad():
            h_s_z, h_z_s, _, _ = self._terms(batch)
            return self._reward(h_s_z, h_z_s)

    # ------------------------------------------------------------------------------- skills
    def skill_choice(self) -> int | None:
        """The finetuning skill, once each has had its episode: the best return (ties: lowest)."""
        return None if bool(self.ft_returns.isnan().any()) else int(self.ft_returns.argmax())

    def init_meta(self) -> Meta:
        """A random skill per episode in pretraining and in finetuning's seed phase; then each
        untried skill in turn; then the chosen one."""
        index = self.skill_choice() if self.finetuning else None
        if index is None:
            if not self.finetuning or int(self.ft_step) < self.num_seed_steps:
                return one_hot_skill(self.skill_dim)
            index = int(self.ft_returns.isnan().nonzero()[0])
        skill = np.zeros(self.skill_dim, np.float32)
        skill[index] = 1.0
        return {"skill": skill}

    def start_finetune(self, num_seed_steps: int) -> None:
        self.finetuning = True
        self.num_seed_steps = num_seed_steps

    def finetune_step(self, replay: ReplayBuffer, global_step: int) -> None:
        self.ft_step.fill_(global_step)

    def observe_episode(self, meta: Meta, episode_return: float) -> None:
        """Record the return of an untried skill's episode if it began after the seed steps."""
        if not self.finetuning:
            return
        started = int(self.ft_episode_start)
        self.ft_episode_start.copy_(self.ft_step)
        index = int(np.argmax(meta["skill"]))
        if started >= self.num_seed_steps and bool(self.ft_returns[index].isnan()):
            self.ft_returns[index] = episode_return
