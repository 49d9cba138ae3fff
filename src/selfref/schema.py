"""Every run setting shared by the methods, and Self-Reference's, declared once: its type, its
default and its valid values, as dataclasses in Hydra's ConfigStore.

`pretrain.yaml` and `finetune.yaml` start from `PretrainConfig` / `FinetuneConfig` and only
select the config groups (`agent`, `sr`) and Hydra's settings; `sr/on.yaml` and `sr/off.yaml`
start from `SRConfig` and set `enabled`. OmegaConf checks each value's type as it is merged (an
override included); `check` and `SRConfig.validate` check the ranges and choices the field
metadata declares. Both report one line naming the value and what is valid (`config.compose`
turns OmegaConf's errors into that line). Each method's own settings are a `MethodConfig` in
the `agent` group (`agent=rnd` selects `RNDConfig`); its constructor takes that config.

This module imports no torch: a bad value costs a second, not the training stack's import.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from typing import Any, ClassVar, Optional, cast

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from selfref.errors import ConfigError, check_range, interval_text


# ------------------------------------------------------------------------- declaring a value
def _setting(default: Any, factory: Any = None, **rule: Any) -> Any:
    if factory is not None:
        return field(default_factory=factory, metadata=rule)
    return field(default=default, metadata=rule)


def at_least(low: int, default: Any) -> Any:
    """An integer >= `low`."""
    return _setting(default, low=low)


def interval(default: float, low: float, high: float, low_in: bool, high_in: bool) -> Any:
    """A real number in the interval (`low_in`/`high_in`: whether the ends belong to it)."""
    return _setting(default, interval=(low, high, low_in, high_in))


def one_of(default: Any, *choices: Any) -> Any:
    return _setting(default, choices=choices)


def checked_by(default: Any, check: Any, valid: str) -> Any:
    """A value with a check of its own (`check(value)` raises ConfigError); `valid` says what
    it accepts."""
    return _setting(default, check=check, valid=valid)


def check_device(name: object) -> None:
    """`device=` is auto, cpu, cuda, cuda:<index> or mps."""
    if not isinstance(name, str) or not re.fullmatch(r"auto|cpu|mps|cuda(:\d+)?", name):
        raise ConfigError(
            f"device={name!r} is invalid; valid choices: auto, cpu, cuda, cuda:<index>, mps"
        )


#: What `save_video` accepts: off, every evaluation (URLB), or only the final one (the demo).
VIDEO_CHOICES: tuple[bool | str, ...] = (False, True, "last")


def check_save_video(value: Any) -> bool | str:
    if value not in VIDEO_CHOICES or (value != "last" and not isinstance(value, bool)):
        raise ConfigError(f"save_video={value!r} is invalid; valid values: false, true, last")
    return value  # type: ignore[no-any-return]


SNAPSHOTS = "valid values: a list of frame counts >= 1, e.g. [100000,500000]"


def _check_snapshots(value: Any) -> None:
    shown = OmegaConf.to_container(value) if OmegaConf.is_config(value) else value
    if not isinstance(shown, list) or not all(
        isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in shown
    ):
        raise ConfigError(f"snapshots={shown!r} is invalid; {SNAPSHOTS}")


# ------------------------------------------------------------------------------ the settings
@dataclass
class ReplayConfig:
    capacity: int = at_least(1, 1_000_000)
    nstep: int = at_least(1, 3)
    discount: float = interval(0.99, 0.0, 1.0, False, True)
    #: true: URLB's sampling (finished episodes only, whole n-step horizons only); false: every
    #: transition, the current episode's included, horizons truncated at the episode's end.
    urlb_sampling: bool = False


@dataclass
class DDPGConfig:
    hidden_dim: int = at_least(1, 256)
    batch_size: int = at_least(1, 512)
    lr: float = interval(1.0e-4, 0.0, math.inf, False, False)
    critic_target_tau: float = interval(0.01, 0.0, 1.0, False, True)
    update_every_steps: int = at_least(1, 2)
    #: A number or 'linear(init,final,duration)'.
    stddev_schedule: Any = 0.2
    stddev_clip: float = interval(0.3, 0.0, math.inf, True, False)


@dataclass
class InitConfig:
    """What finetuning takes from the snapshot (URLB's `init_from`; docs/fidelity.md)."""

    critic: bool = True  # the critic's trunk (ProtoRL: the whole critic), URLB's init_critic
    # With `critic`, the Q heads too: the paper's Algorithm 1 read literally (φ ← φ_PT)
    critic_heads: bool = False
    critic_target: bool = False  # false (URLB): the target critic keeps its fresh weights
    method: bool = True  # the method's own networks (URLB: ProtoRL's only; APS needs them)


@dataclass
class CommonConfig:
    """Settings of pretraining and finetuning alike."""

    seed: int = at_least(0, 0)
    device: str = checked_by(
        "auto", check_device, "valid choices: auto, cpu, cuda, cuda:<index>, mps"
    )  # auto = cuda when available, else cpu
    action_repeat: int = at_least(1, 1)
    num_seed_frames: int = at_least(0, 4000)  # uniform random actions before the first update
    root_dir: str = "runs"  # every run directory lives under it
    tensorboard: bool = True
    #: Also log to Weights & Biases (pip install -e '.[wandb]'; WANDB_MODE=offline works).
    use_wandb: bool = False
    wandb_project: str = "selfref"
    #: Evaluation videos, <run_dir>/eval_video/<frame>.mp4 (pip install -e '.[video]'): false,
    #: true (the first episode of every evaluation, URLB's save_video) or last (the final one).
    save_video: Any = checked_by(False, check_save_video, "valid values: false, true, last")  # noqa: RUF009 (a field)
    torch_threads: int = at_least(0, 0)  # intra-op threads; 0 = PyTorch's default
    #: 'highest' = exact fp32 matmuls. 'medium' lets oneDNN (AMX/AVX512-BF16 CPUs) or CUDA use
    #: bf16 inputs with fp32 accumulation: ~1.4x faster updates, ~1e-2 relative matmul error.
    matmul_precision: str = one_of("highest", "highest", "high", "medium")
    #: The update as one compiled graph (`selfref.agents.compiled`; agent=ddpg or rnd, SR or
    #: not): the same step up to float rounding, faster on CPU, seconds to a minute of compiling.
    compile: bool = False
    #: Where the networks' fp32 products run on a CPU: blas (PyTorch's own: MKL) or onednn
    #: (`selfref.agents.onednn`: AVX-512 kernels on AMD CPUs, where MKL runs generic ones; the
    #: same products up to float rounding). CUDA tensors are left to cuBLAS either way.
    cpu_matmul: str = one_of("blas", "blas", "onednn")
    #: A resumable checkpoint (at an episode boundary) every so many frames; 0 = never.
    checkpoint_every_frames: int = at_least(0, 100_000)
    keep_checkpoint: bool = False  # false: delete it once the run has finished
    #: Stop at this frame (after its evaluation, if one is due) as a stop signal would:
    #: checkpoint, then exit with status 0, every schedule still planned for num_train_frames.
    #: So the run's first frames, exactly: a rerun checked against a committed run in minutes
    #: (`scripts/rerun.py --frames`). The same command without it goes on. 0 = never.
    stop_at_frame: int = at_least(0, 0)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    #: The config groups (`agent=<method>`, `sr=on|off`), checked by their owners.
    agent: Any = None
    sr: Any = None


@dataclass
class PretrainConfig(CommonConfig):
    """Reward-free pretraining on the domain's primal task; snapshots at the listed frames."""

    phase: str = "pretrain"
    domain: str = "walker"
    num_train_frames: int = at_least(1, 2_000_010)
    snapshots: list[int] = _setting(  # noqa: RUF009 (a field)
        None,
        lambda: [100_000, 500_000, 1_000_000, 2_000_000],
        check=_check_snapshots,
        valid=SNAPSHOTS,
    )
    run_dir: str = "${root_dir}/pretrain/${domain}/${run_name:${agent.name},${sr}}/seed${seed}"


@dataclass
class FinetuneConfig(CommonConfig):
    """Finetuning on the task reward from a pretraining snapshot (agent=ddpg: from scratch)."""

    phase: str = "finetune"
    task: str = "walker_stand"
    snapshot_ts: int = at_least(0, 100_000)  # pretraining frames of the snapshot to start from
    snapshot: Optional[str] = None  # noqa: UP045 (OmegaConf reads typing.Optional)  # or a file
    snapshot_seed: int = "${seed}"  # type: ignore[assignment]  # which pretraining seed's
    pretrain_dir: str = "${root_dir}/pretrain"
    num_train_frames: int = at_least(1, 100_010)
    eval_every_frames: int = at_least(0, 10_000)
    #: The score is their mean: none would make it NaN.
    num_eval_episodes: int = at_least(1, 10)
    snapshots: list[int] = _setting(None, list, check=_check_snapshots, valid=SNAPSHOTS)  # noqa: RUF009
    init: InitConfig = field(default_factory=InitConfig)
    #: Forgetting measures (the paper's policy-change table): KL of the finetuning policy from
    #: the frozen pretrained one, and the intrinsic return at forgetting_step steps over the
    #: pretraining mean.
    forgetting: bool = False
    forgetting_step: int = at_least(0, 10_000)
    #: A diagnostic of the KL with SR (needs forgetting=true, sr=on): also the KL from the
    #: pretrained agent with its own retrieval (the snapshot's query policy and memory) and the
    #: frozen actor's change from the references alone (`forget/kl_own`, `forget/kl_refs`).
    #: Measured on forked generators: the run is the same with it.
    forgetting_own_retrieval: bool = False
    run_dir: str = (
        "${root_dir}/finetune/${task}/${run_name:${agent.name},${sr}}"
        "/pt${pt_frames:${agent.name},${snapshot_ts}}/seed${seed}"
    )


# ------------------------------------------------------------------- Self-Reference (sr=on)
SR_MODES = ("query", "nn", "random", "noise")
SR_ENCODERS = ("linear", "mlp")
SR_BACKENDS = ("auto", "faiss", "torch")


@dataclass
class PPOConfig:
    """The query module's PPO: CleanRL's ppo_continuous_action defaults."""

    lr: float = interval(3e-4, 0.0, math.inf, False, False)
    num_steps: int = at_least(1, 2048)
    gamma: float = interval(0.99, 0.0, 1.0, True, True)
    gae_lambda: float = interval(0.95, 0.0, 1.0, True, True)
    num_minibatches: int = at_least(1, 32)
    update_epochs: int = at_least(1, 10)
    norm_adv: bool = True
    clip_coef: float = interval(0.2, 0.0, math.inf, False, False)
    clip_vloss: bool = True
    ent_coef: float = interval(0.0, 0.0, math.inf, True, False)
    vf_coef: float = interval(0.5, 0.0, math.inf, True, False)
    max_grad_norm: float = interval(0.5, 0.0, math.inf, False, True)  # inf: no clipping
    anneal_lr: bool = True
    norm_reward: bool = True
    identity_coef: float = interval(1.0, 0.0, math.inf, True, False)  # λ of ||E[q] - s||
    hidden_dim: int = at_least(1, 64)


@dataclass
class SRConfig:
    """Self-Reference (paper, Table of SR hyperparameters; docs/sr.md): `sr=on` turns it on,
    and every key can be overridden, e.g. sr.mode=nn sr.k=5."""

    enabled: bool = False
    #: query (learned) | nn (query = current state) | random (uniform keys) | noise (u ~ N(0,1)).
    mode: str = one_of("query", *SR_MODES)
    k: int = at_least(1, 10)  # neighbours (keys) per query
    D: int = at_least(1, 5)  # states per retrieved trajectory
    #: Retrievable states: the latest `window` states of finished episodes (>= k * D).
    window: int = at_least(1, 100_000)
    ref_dim: int = at_least(1, 256)  # U, the reference vector's (and the attention's) width
    heads: int = at_least(1, 4)  # attention heads (U must divide by it)
    encoder: str = one_of("linear", *SR_ENCODERS)  # K/V encoders (linear: the fast path)
    out_proj: bool = True  # the attention's output projection
    #: kNN: auto (faiss on GPU, torch matmul+topk on CPU) | faiss | torch.
    backend: str = one_of("auto", *SR_BACKENDS)
    requery: bool = False  # re-run query + search on each minibatch instead of stored key ids
    freeze_critic_aggregator: bool = True  # in finetuning from a snapshot (paper, appendix)
    #: The actor update takes the critic's (action-free) reference term from the critic update
    #: of the same step instead of recomputing it after the critic's optimiser step: a speed
    #: shortcut that changes the update (the actor sees the pre-step critic term), so opt-in.
    reuse_critic_reference: bool = False
    ppo: PPOConfig = field(default_factory=PPOConfig)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SRConfig:
        d = dict(d)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown sr keys: {', '.join(unknown)}; valid: {', '.join(known)}")
        ppo = dict(d.pop("ppo", {}) or {})
        ppo_known = {f.name for f in fields(PPOConfig)}
        bad = sorted(set(ppo) - ppo_known)
        if bad:
            raise ConfigError(
                f"unknown sr.ppo keys: {', '.join(bad)}; valid: {', '.join(sorted(ppo_known))}"
            )
        cfg = cls(**d, ppo=PPOConfig(**ppo))
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """The declared ranges and choices, and the two that relate settings."""
        for key, rule in _rules(SRConfig).items():
            obj, _, name = key.rpartition(".")
            _check_value(f"sr.{key}", getattr(self.ppo if obj else self, name), rule)
        if self.window < self.k * self.D:
            raise ConfigError(
                f"sr.window={self.window!r} is invalid; valid values: integers >= "
                f"sr.k * sr.D = {self.k * self.D}"
            )
        if self.ref_dim % self.heads:
            raise ConfigError(
                f"sr.ref_dim={self.ref_dim} is not divisible by sr.heads={self.heads}; "
                "choose heads that divide ref_dim"
            )

    #: Settings that change finetuning only (or a finetuning run's update): they name finetuning
    #: runs but not the snapshot a finetuning run starts from (`snapshot_tag`).
    FINETUNE_ONLY: ClassVar[tuple[str, ...]] = (
        "freeze_critic_aggregator",
        "requery",
        "reuse_critic_reference",
    )

    @property
    def snapshot_tag(self) -> str:
        """The tag of the pretraining run whose snapshot finetuning looks for: `tag` with the
        finetune-only settings at their defaults (a snapshot pretrained with one of them set is
        passed as `snapshot=<file>`)."""
        defaults: dict[str, Any] = {
            f.name: f.default for f in fields(self) if f.name in self.FINETUNE_ONLY
        }
        return replace(self, **defaults).tag

    @property
    def tag(self) -> str:
        """Suffix of run directory names: '' (off), '_sr', '_sr-nn', '_sr-nn-k5-D3', …: the mode
        and every setting that changes results and differs from the default, so that runs of
        different ablations never share a directory (the backend only changes speed)."""
        if not self.enabled:
            return ""
        default = SRConfig(enabled=True)
        parts = [] if self.mode == "query" else [self.mode]
        for f in fields(self):
            if f.name in ("enabled", "mode", "backend", "ppo"):
                continue
            value = getattr(self, f.name)
            if value != getattr(default, f.name):
                parts.append(f"{f.name}{value}")
        for f in fields(self.ppo):
            value = getattr(self.ppo, f.name)
            if value != getattr(default.ppo, f.name):
                parts.append(f"ppo.{f.name}{value}")
        return "_sr" + "".join(f"-{p}" for p in parts)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -------------------------------------------------------------- the methods (agent=<name>)
def real(default: float) -> Any:
    """Any finite real number (a scale or a coefficient)."""
    return interval(default, -math.inf, math.inf, False, False)


def positive(default: float) -> Any:
    return interval(default, 0.0, math.inf, False, False)


REPRESENTATIONS = ("icm", "state")
TASK_SOLVERS = ("normal", "lstsq")
#: APS finetuning's task vector: fitted once (least squares) | URLB's refits.
TASK_FITS = ("once", "urlb")
#: APS's critic: successor features ψ with Q = w·ψ (URLB's CriticSF) | a scalar Q with w as input.
APS_CRITICS = ("sf", "task_input")
KNN_STATS = ("var", "std", "mean")
CPC_LOSSES = ("infonce", "cic")
KNN_SOURCES = ("obs", "next_obs")
#: Finetuning skill choices: the first is a fixed skill, the others search over candidates.
CIC_SEARCHES = ("none", "grid")
MOSS_SEARCHES = ("constant", "grid", "random")
SKILL_MODES = ("sign", "half")


@dataclass
class MethodConfig:
    """A URL method's own hyperparameters (`agent=<name>`; the DDPG ones are `DDPGConfig`).
    A method's constructor takes its config, or keyword overrides of its defaults."""

    name: str = "ddpg"

    def validate(self) -> None:
        """The declared ranges and choices, as `agent.<key>`."""
        for key, rule in _rules(type(self)).items():
            _check_value(f"agent.{key}", getattr(self, key), rule)

    def with_settings(self, settings: Mapping[str, Any]) -> MethodConfig:
        """This config with `settings` replaced, checked: an unknown key or a value out of
        range is one line (the CLI's and a method constructor's alike)."""
        known = {f.name for f in fields(self)} - {"name"}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ConfigError(
                f"unknown setting agent.{unknown[0]} for agent={self.name}; valid keys: "
                + ", ".join(sorted(known))
            )
        cfg = replace(self, **settings) if settings else self
        cfg.validate()
        return cfg


@dataclass
class ICMConfig(MethodConfig):
    """ICM (Pathak et al., 2017); its models share the backbone's hidden size."""

    name: str = "icm"
    lr: float = positive(1.0e-4)
    icm_scale: float = real(1.0)
    #: true: URLB's second pass (the reward by the just-updated networks).
    reward_after_update: bool = False


@dataclass
class DisagreementConfig(MethodConfig):
    """Disagreement (Pathak et al., 2019): an ensemble of forward models."""

    name: str = "disagreement"
    lr: float = positive(1.0e-4)
    num_models: int = at_least(2, 5)
    reward_after_update: bool = False  # true: URLB's second pass


@dataclass
class RNDConfig(MethodConfig):
    """RND (Burda et al., 2018)."""

    name: str = "rnd"
    rep_dim: int = at_least(1, 512)
    lr: float = positive(1.0e-4)
    scale: float = real(1.0)
    clip_val: float = positive(5.0)  # the standardised states are clipped at ±clip_val
    #: true: URLB's second forward pass (the reward from the just-updated predictor).
    reward_after_update: bool = False


@dataclass
class APTConfig(MethodConfig):
    """APT (Liu & Abbeel, 2021), as URLB's icm_apt (or ind_apt: representation=state)."""

    name: str = "apt"
    #: icm: a learned φ (URLB's icm_apt); state: the raw state (URLB's ind_apt).
    representation: str = one_of("icm", *REPRESENTATIONS)
    rep_dim: int = at_least(1, 512)
    lr: float = positive(1.0e-4)
    knn_k: int = at_least(1, 12)
    knn_avg: bool = True
    knn_clip: float = interval(0.0, 0.0, math.inf, True, False)
    knn_rms: bool = False  # URLB's icm_apt: no running-mean division


@dataclass
class ProtoConfig(MethodConfig):
    """ProtoRL (Yarats et al., 2021); URLB's key names (no encoder for states, so no
    encoder_target_tau). Its networks are sized by pred_dim and proj_dim only."""

    name: str = "proto"
    pred_dim: int = at_least(1, 128)
    proj_dim: int = at_least(1, 512)
    num_protos: int = at_least(1, 512)
    tau: float = positive(0.1)
    topk: int = at_least(1, 3)
    queue_size: int = at_least(1, 2048)
    predictor_target_tau: float = interval(0.05, 0.0, 1.0, False, True)
    sinkhorn_iters: int = at_least(1, 3)
    lr: float = positive(1.0e-4)

    def validate(self) -> None:
        super().validate()
        if not self.topk <= self.num_protos <= self.queue_size:
            raise ConfigError(
                f"proto needs topk <= num_protos <= queue_size, got {self.topk}, "
                f"{self.num_protos}, {self.queue_size}"
            )


@dataclass
class DIAYNConfig(MethodConfig):
    """DIAYN (Eysenbach et al., 2018)."""

    name: str = "diayn"
    skill_dim: int = at_least(1, 16)  # one-hot skills, uniform prior
    #: A new skill every so many steps (also in finetuning, as URLB).
    update_skill_every_step: int = at_least(1, 50)
    diayn_scale: float = real(1.0)
    lr: float = positive(1.0e-4)  # the discriminator's (URLB uses the backbone's lr)
    reward_after_update: bool = False  # true: URLB's second pass


@dataclass
class SMMConfig(MethodConfig):
    """SMM (Lee et al., 2019)."""

    name: str = "smm"
    skill_dim: int = at_least(1, 4)  # one-hot skills, one per episode
    sp_lr: float = positive(1.0e-3)  # the skill discriminator d(z|s)
    vae_lr: float = positive(1.0e-2)  # the density model q(s|z)
    vae_beta: float = interval(0.5, 0.0, math.inf, True, False)  # the VAE's KL weight
    vae_hidden_dim: int = at_least(1, 150)
    code_dim: int = at_least(1, 128)
    state_ent_coef: float = real(1.0)  # · reconstruction error (≈ −log q(s|z))
    latent_ent_coef: float = real(1.0)  # · log|Z|
    #: · the discriminator's cross-entropy (URLB's sign; the paper's is −1).
    latent_cond_ent_coef: float = real(1.0)


@dataclass
class APSConfig(MethodConfig):
    """APS (Liu & Abbeel, 2021), URLB's aps.yaml."""

    name: str = "aps"
    sf_dim: int = at_least(1, 10)  # successor-feature / task dimension (= skill_dim)
    update_task_every_step: int = at_least(1, 5)  # pretraining: a new random unit w
    lr: float = positive(1.0e-4)
    knn_k: int = at_least(1, 12)
    knn_avg: bool = True
    knn_rms: bool = True  # kNN distances / their running mean (URLB's PBE)
    knn_clip: float = real(1.0e-4)  # < 0: no clip, as URLB's PBE (equal to 0: distances >= 0)
    #: The reward on φ re-encoded after this step's update, as URLB (false: the loss's pass).
    reward_after_update: bool = True
    #: Finetuning: `task_fit=once` fits w on the first `num_init_steps` transitions after the
    #: seed frames; `urlb` refits it every `update_task_every_step` steps once the finetuning
    #: step counter passes `num_init_steps` (seed frames included), as URLB's finetune.py.
    num_init_steps: int = at_least(1, 4096)
    task_fit: str = one_of("once", *TASK_FITS)
    #: `task_fit=urlb`: replay rows per refit (URLB's lstsq_batch_size).
    lstsq_batch_size: int = at_least(1, 4096)
    #: `task_fit=once`'s solver: normal equations in float64 (repeatable) | lstsq (float32
    #: lstsq, which MKL rounds differently per process).
    task_solver: str = one_of("normal", *TASK_SOLVERS)
    #: The critic: `sf`, URLB's CriticSF (each Q head outputs sf_dim successor features ψ,
    #: Q = w·ψ) | `task_input` (a scalar Q head; w only an input, as every other method's skill).
    critic: str = one_of("sf", *APS_CRITICS)


@dataclass
class CICConfig(MethodConfig):
    """CIC (Laskin et al., 2022): its cic.yaml and APTArgs."""

    name: str = "cic"
    skill_dim: int = at_least(1, 64)
    update_skill_every_step: int = at_least(1, 50)
    temperature: float = positive(0.5)
    lr: float = positive(1.0e-4)
    project_skill: bool = True
    knn_k: int = at_least(1, 16)
    knn_avg: bool = True
    knn_rms: bool = True
    knn_clip: float = interval(5.0e-4, 0.0, math.inf, True, False)
    #: kNN distances / the running variance, as CIC's RMS (its `moving_std`) | std | mean
    #: (URLB's PBE).
    knn_rms_stat: str = one_of("var", *KNN_STATS)
    #: The reward on φ re-encoded after this step's update, as CIC's code (false: the loss's).
    reward_after_update: bool = True
    #: cic (CIC's code: −log(pos / (Σ exp − e^{1/T}))) | infonce (the standard cross-entropy).
    cpc_loss: str = one_of("cic", *CPC_LOSSES)
    #: Finetuning: none (a fixed skill 0.5, CIC's code) | grid (one episode per candidate).
    skill_search: str = one_of("none", *CIC_SEARCHES)
    search_size: int = at_least(1, 4)  # grid candidates (4 × 1000 steps = the seed frames)


@dataclass
class MOSSConfig(CICConfig):
    """MOSS (Zhao et al., 2022): CIC's settings, MOSS's defaults, and the mode logic."""

    name: str = "moss"
    skill_dim: int = at_least(1, 64)  # MOSS's README runs (its conf default: 32)
    knn_rms_stat: str = one_of("var", *KNN_STATS)  # by the running variance (MOSS's `std`)
    minus_mean: bool = True  # (d − running mean) / statistic, as MOSS's `minus_mean`
    #: The kNN from φ(s) to the batch's φ(s′), as MOSS's code | next_obs (CIC: φ(s′) to φ(s′)).
    knn_source: str = one_of("obs", *KNN_SOURCES)
    #: The reward with the pre-update state net, as MOSS's code | true (CIC's code).
    reward_after_update: bool = False
    #: Finetuning: constant (0.5·1, MOSS's README runs) | grid | random (one episode each).
    skill_search: str = one_of("constant", *MOSS_SEARCHES)
    #: How the mode is encoded: sign (control = −skill, the README runs) | half.
    skill_mode: str = one_of("sign", *SKILL_MODES)
    #: The episode is cut into parts alternating explore / control.
    partitions: float = positive(2.0)


#: `agent=<name>`: each method's settings (`ddpg`: none, it has no URL method).
METHOD_CONFIGS: dict[str, type[MethodConfig]] = {
    cls().name: cls
    for cls in (
        MethodConfig,
        ICMConfig,
        DisagreementConfig,
        RNDConfig,
        APTConfig,
        ProtoConfig,
        DIAYNConfig,
        SMMConfig,
        APSConfig,
        CICConfig,
        MOSSConfig,
    )
}


#: The schema each primary config starts from (its defaults list's first entry).
SCHEMAS = {"pretrain": PretrainConfig, "finetune": FinetuneConfig}


#: The config groups whose options are (or start from) dataclasses here.
GROUPS = ("agent", "sr")


def register() -> None:
    """Put the schemas in Hydra's ConfigStore: `<phase>_schema`, `sr/schema` (which
    sr/on.yaml and sr/off.yaml start from) and each method's settings as `agent/<name>`."""
    store = ConfigStore.instance()
    for phase, node in SCHEMAS.items():
        store.store(name=f"{phase}_schema", node=node)
    store.store(group="sr", name="schema", node=SRConfig)
    for name, method in METHOD_CONFIGS.items():
        store.store(group="agent", name=name, node=method)


register()


# ---------------------------------------------------------------------------------- checking
def _rules(cls: type = CommonConfig, prefix: str = "") -> dict[str, dict[str, Any]]:
    """{dotted key: its field's metadata, plus its type} for every declared setting."""
    out: dict[str, dict[str, Any]] = {}
    for f in fields(cls):
        default = f.default_factory() if f.default_factory is not MISSING else f.default
        if is_dataclass(default):
            out.update(_rules(type(default), f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = {**f.metadata, "type": f.type}
    return out


RULES: dict[str, dict[str, Any]] = {}
for _cls in SCHEMAS.values():
    RULES.update(_rules(_cls))
RULES.update(_rules(SRConfig, "sr."))


def valid_values(key: str, agent: str | None = None) -> str:
    """What `key` accepts, as the one-line errors say it (an `agent.<key>`: of that method)."""
    if agent in METHOD_CONFIGS and key.startswith("agent."):
        return _valid_text(_rules(METHOD_CONFIGS[agent]).get(key.removeprefix("agent."), {}))
    return _valid_text(RULES.get(key, {}))


def _valid_text(rule: dict[str, Any]) -> str:
    if "valid" in rule:
        return str(rule["valid"])
    if "low" in rule:
        return f"valid values: integers >= {rule['low']}"
    if "interval" in rule:
        return f"valid range: {interval_text(*rule['interval'])}"
    if "choices" in rule:
        return f"valid choices: {', '.join(map(str, rule['choices']))}"
    kind = str(rule.get("type", ""))
    if kind == "bool":
        return "valid values: true, false"
    if kind == "int":
        return "valid values: integers"
    if kind == "float":
        return "valid values: real numbers"
    return "see selfref/schema.py"


def _check_value(key: str, value: Any, rule: dict[str, Any]) -> None:
    if "check" in rule:
        rule["check"](value)
        return
    kind = str(rule["type"])
    if "low" in rule or kind == "int":
        low = rule.get("low", -math.inf)
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise ConfigError(f"{key}={value!r} is invalid; {_valid_text(rule)}")
    elif "interval" in rule:
        check_range(key, value, *rule["interval"])
    elif "choices" in rule:
        if value not in rule["choices"]:
            raise ConfigError(f"unknown {key} {value!r}; {_valid_text(rule)}")
    elif kind == "bool" and not isinstance(value, bool):
        raise ConfigError(f"{key}={value!r} is invalid; {_valid_text(rule)}")


def check(cfg: DictConfig) -> None:
    """The declared ranges and choices of a composed config (types were checked on merge; a
    config loaded from a run's config.yaml gets its types checked here too). The sr group is
    checked by `SRConfig.validate` where it is built, the agent group by its method's config."""
    for key, rule in RULES.items():
        if key.startswith("sr."):
            continue
        if OmegaConf.select(cfg, key, default=MISSING) is MISSING:
            continue  # the other phase's setting, or one an old config.yaml lacks
        _check_value(key, OmegaConf.select(cfg, key), rule)
    method_config(cfg.agent)


def method_config(agent: Any) -> MethodConfig:
    """The agent group as its method's config, checked: unknown keys (an old config.yaml's,
    or a typo) and values out of range are one line."""
    settings = cast(
        dict[str, Any], OmegaConf.to_container(agent) if OmegaConf.is_config(agent) else dict(agent)
    )
    name = settings.pop("name", None)
    if name not in METHOD_CONFIGS:
        valid = ", ".join(METHOD_CONFIGS)
        raise ConfigError(f"unknown agent {name!r}; valid choices: {valid}")
    return METHOD_CONFIGS[name]().with_settings(settings)  # type: ignore[arg-type]
