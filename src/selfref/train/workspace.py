"""The one training loop behind `selfref pretrain` and `selfref finetune`.

Pretraining is reward-free on the domain's primal task (the method's intrinsic reward replaces the
task reward, snapshots at the listed frames); finetuning starts from such a snapshot (or from
scratch for `agent=ddpg`), trains on the task reward and evaluates periodically. Everything a run
writes lives in its run directory; a run started again with the same command and directory
resumes from its latest checkpoint, and a finished run is left as it is.
"""

from __future__ import annotations

import errno
import gc
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NoReturn

import dm_env
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from selfref import envs, schema
from selfref.agents import DDPG, check_agent
from selfref.agents.compiled import check_compile
from selfref.config import changed_settings, setting_defaults
from selfref.envs.wrapper import TimeStep
from selfref.errors import (
    ConfigError,
    Preempted,
    StoppedAsAsked,
    first_line,
)
from selfref.replay import Batch, ReplayBuffer
from selfref.sr import SRConfig, make_agent, self_reference
from selfref.sr.memory import archive_size
from selfref.train.checkpoint import (
    CHECKPOINT_NAME,
    load_snapshot,
    read_checkpoint,
    rng_states,
    set_rng_states,
    snapshot_path,
    write_checkpoint,
    write_snapshot,
)
from selfref.train.forgetting import OWN_RETRIEVAL_MODES, frozen_retrieval
from selfref.train.guard import Guard, learned_state
from selfref.train.hooks import Episode, ForgettingProbes, Hook, MethodSkills, SelfReferenceHook
from selfref.train.logger import Logger, start_wandb
from selfref.train.video import VIDEO_DIR, VideoRecorder, camera_for
from selfref.utils import (
    RunLock,
    StopRequest,
    atomic_write_text,
    flush_denormals,
    keep_freed_memory,
    pick_device,
    remove_stale_temp_files,
    set_seed,
)

#: OSErrors of writing that a run reports in one line (a full disk, a quota, permissions).
WRITE_ERRNOS = frozenset(
    {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM}
)


#: `schema.InitConfig`, and what configs written before it existed mean (URLB's values).
INIT_DEFAULTS = asdict(schema.InitConfig())


def run_agent(cfg: DictConfig, env: envs.Env, device: torch.device) -> DDPG:
    """The agent a run's config describes, freshly initialised: `Workspace` trains it, and
    `selfref distill` loads a finished run's checkpoint into it."""
    agent_cfg: dict[str, Any] = OmegaConf.to_container(cfg.agent)  # type: ignore[assignment]
    sr_cfg = SRConfig.from_dict(OmegaConf.to_container(cfg.sr))  # type: ignore[arg-type]
    return make_agent(
        str(cfg.agent.name),
        env.obs_dim,
        env.action_dim,
        device,
        dict(cfg.ddpg),
        {k: v for k, v in agent_cfg.items() if k != "name"},
        num_expl_steps=int(cfg.num_seed_frames) // int(cfg.action_repeat),
        sr_cfg=sr_cfg,
        # Every state a stored key id points to must stay readable while its transition can be
        # sampled (see selfref.sr.memory).
        sr_archive=archive_size(
            sr_cfg.window, int(cfg.replay.capacity), sr_cfg.D, env.max_episode_steps
        ),
        seed=int(cfg.seed),
    )


# ------------------------------------------------------------------------------------- the loop
class _EvaluationStopped(Exception):
    """A stop signal during an evaluation: the loop rolls it back and checkpoints."""


@dataclass
class Counters:
    global_step: int = 0
    global_episode: int = 0

    def frame(self, action_repeat: int) -> int:
        return self.global_step * action_repeat


class Workspace:
    def __init__(self, cfg: DictConfig, run_dir: str | Path, hooks: Sequence[Hook] = ()) -> None:
        """`hooks`: called after the built-in ones at each of the loop's points
        (`selfref.train.hooks`)."""
        self.cfg = cfg
        self.extra_hooks = list(hooks)
        self.run_dir = Path(run_dir)
        self.phase: str = cfg.phase
        if self.phase not in ("pretrain", "finetune"):
            raise ConfigError(f"unknown phase {self.phase!r}; valid choices: pretrain, finetune")
        self.pretrain = self.phase == "pretrain"
        schema.check(cfg)  # types and ranges first: seed=abc must not reach a file name
        self.agent_name: str = cfg.agent.name
        check_agent(self.agent_name, pretrain=self.pretrain)
        if self.pretrain:
            if cfg.domain not in envs.DOMAINS:
                raise ConfigError(
                    f"unknown domain {cfg.domain!r}; valid choices: {', '.join(envs.DOMAINS)}"
                )
            self.domain: str = cfg.domain
            self.task: str = envs.PRIMAL_TASK[self.domain]
        else:
            self.task = cfg.task
            self.domain = envs.domain_of(self.task)
        self.action_repeat: int = cfg.action_repeat
        #: What finetuning copies from the snapshot (`DDPG.init_from_pretrained`).
        self.init: dict[str, bool] = {}
        for key, default in INIT_DEFAULTS.items():
            self.init[key] = OmegaConf.select(cfg, f"init.{key}", default=default)
        if self.init["critic_heads"] and not self.init["critic"]:
            raise ConfigError(
                "init.critic_heads=true copies the critic's Q heads along with its trunk; it "
                "needs init.critic=true (init.critic=false copies no critic)"
            )
        self.urlb_sampling = OmegaConf.select(cfg, "replay.urlb_sampling", default=False)
        self.sr_cfg = SRConfig.from_dict(OmegaConf.to_container(cfg.sr))  # type: ignore[arg-type]
        forgetting = bool(cfg.get("forgetting", False))
        self.own_retrieval = bool(cfg.get("forgetting_own_retrieval", False))
        if self.own_retrieval and not (forgetting and self.sr_cfg.enabled):
            raise ConfigError(
                "forgetting_own_retrieval=true splits the KL of forgetting=true with SR: "
                f"set forgetting=true and sr=on (here forgetting={str(forgetting).lower()}, "
                f"sr={'on' if self.sr_cfg.enabled else 'off'})"
            )
        if self.own_retrieval and self.sr_cfg.mode not in OWN_RETRIEVAL_MODES:
            raise ConfigError(
                f"forgetting_own_retrieval=true with sr.mode={self.sr_cfg.mode}: the split needs "
                f"a searched retrieval, sr.mode={' or '.join(OWN_RETRIEVAL_MODES)} (random keys "
                "and noise vectors have no retrieval of the pretrained agent's own)"
            )
        self.compile = bool(cfg.get("compile", False))  # an older config.yaml has no key
        if self.compile:
            check_compile(self.agent_name)
        self.cpu_matmul: str = cfg.get("cpu_matmul", "blas")  # an older config.yaml has no key
        #: The name runs and snapshots are filed under: the agent, plus SR and its mode.
        self.run_name = self.agent_name + self.sr_cfg.tag
        self.snapshot: dict[str, Any] | None = None
        self.snapshot_file: Path | None = None
        self.pretrain_frames = 0
        finished = self.done_file.exists()  # run() leaves it as it is: no snapshot needed
        if not self.pretrain and self.agent_name != "ddpg" and not finished:
            self.snapshot_file = Path(
                cfg.snapshot
                if cfg.get("snapshot")
                else snapshot_path(
                    cfg.pretrain_dir,
                    self.domain,
                    self.agent_name + self.sr_cfg.snapshot_tag,
                    cfg.snapshot_seed,
                    cfg.snapshot_ts,
                )
            )
            self.snapshot = load_snapshot(
                self.snapshot_file, self.agent_name, self.domain, cfg.ddpg.hidden_dim, self.sr_cfg
            )
            self.pretrain_frames = int(self.snapshot["frames"])
        #: Evaluation videos (URLB's save_video): false, true (every evaluation) or last.
        self.save_video: bool | str = cfg.get("save_video", False)
        self.use_wandb: bool = cfg.get("use_wandb", False)
        self.forgetting = bool(cfg.get("forgetting", False))
        if self.forgetting and self.agent_name == "ddpg":
            raise ConfigError(
                "forgetting=true measures the change from a pretrained policy; "
                f"agent={self.agent_name} finetunes from scratch (choose a URL method)"
            )
        self.stop = StopRequest()  # SIGTERM/SIGUSR2/SIGINT: checkpoint after this step
        self.tag = (
            f"[{self.phase} {self.task if not self.pretrain else self.domain} "
            f"{self.run_name} s{cfg.seed}]"
        )
        self.guard = Guard(self.run_dir, self.tag, lambda: self.global_frame)

    @classmethod
    def restore(cls, run_dir: str | Path) -> Workspace:
        """A run as its checkpoint left it (agent, SR memory, replay, counters), built by the
        code that trained it from its own config.yaml: for analyses of finished runs kept with
        `keep_checkpoint=true` (`selfref maze`, `selfref distill`)."""
        run_dir = Path(run_dir)
        ckpt = run_dir / CHECKPOINT_NAME
        if not ckpt.is_file():
            raise ConfigError(
                f"{run_dir} has no {CHECKPOINT_NAME}; rerun it with keep_checkpoint=true"
            )
        cfg = OmegaConf.load(run_dir / "config.yaml")
        assert isinstance(cfg, DictConfig)
        ws = cls(cfg, run_dir)
        ws._build()
        ws.load_checkpoint(ckpt)
        return ws

    # ------------------------------------------------------------------------------- set-up
    def _build(self) -> None:
        cfg = self.cfg
        set_seed(cfg.seed)
        flush_denormals()  # threads started before keep denormals: cli.main sets it first
        keep_freed_memory()  # no page faults on re-allocated activations
        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)
        torch.set_float32_matmul_precision(cfg.matmul_precision)
        self.device = pick_device(cfg.device)
        self.video: VideoRecorder | None = None
        if self.save_video and not self.pretrain:  # pretraining does not evaluate
            backend = envs.enable_rendering()  # before dm_control loads
            self.video = VideoRecorder(self.run_dir / VIDEO_DIR, camera_for(self.domain))
        self.env = envs.make(self.task, cfg.seed, self.action_repeat)
        self.eval_env = envs.make(self.task, cfg.seed + 10_000, self.action_repeat)
        if self.video is not None:
            try:  # fail now, not at the first evaluation an hour in
                self.video.render(self.eval_env)
            except Exception as exc:  # the GL libraries' errors have no common base
                raise ConfigError(
                    f"save_video: cannot render with MUJOCO_GL={backend}: {first_line(exc)}"
                ) from None
        self.agent: DDPG = run_agent(cfg, self.env, self.device)
        self.sr = self_reference(self.agent)
        self.sr_hook = None
        if self.sr is not None:
            self.sr_hook = SelfReferenceHook(
                self.sr,
                self.pretrain,
                cfg.num_train_frames // self.action_repeat,
                cfg.sr.ppo.num_steps,
                self._probe_reward,
            )
        if self.snapshot is not None:
            try:
                self.agent.init_from_pretrained(self.snapshot["state"], **self.init)
            except RuntimeError as exc:  # e.g. another agent.* architecture switch
                raise ConfigError(
                    f"snapshot {self.snapshot_file} does not fit agent={self.agent_name} with "
                    f"these agent.* settings (pretrain and finetune with the same ones): "
                    f"{first_line(exc)}"
                ) from None
        if self.cpu_matmul == "onednn":
            self.agent.use_onednn()
        if self.compile:  # after the snapshot's weights are in: nothing is read from them
            self.agent.compile_update()
        extra_specs: dict[str, tuple[tuple[int, ...], Any]] = {}
        if self.agent.skill_dim:
            extra_specs["skill"] = ((self.agent.skill_dim,), np.float32)
        if self.sr is not None:
            extra_specs.update(self.sr.extra_specs())  # key ids (< 2^31 states), …
        self.replay = ReplayBuffer(
            self.env.obs_dim,
            self.env.action_dim,
            capacity=cfg.replay.capacity,
            nstep=cfg.replay.nstep,
            discount=cfg.replay.discount,
            extra_specs=extra_specs,
            seed=cfg.seed,
            device=self.device,
            urlb_sampling=self.urlb_sampling,
        )
        self.hooks = self._make_hooks()
        self.counters = Counters()
        self.saved_snapshots: list[int] = []
        # The libraries leave ~400k long-lived objects; without this, each full collection
        # (every few hundred updates) walks them all, ≈0.25 s at a time on a 2-core VM.
        gc.freeze()
        self.next_eval_frame = 0
        self.last_eval: dict[str, Any] | None = None
        self.resume_episode: dict[str, Any] | None = None  # a mid-episode checkpoint's episode

    def _make_hooks(self) -> list[Hook]:
        """What the loop does beyond act, step, store, update (`selfref.train.hooks`)."""
        seed_steps = self.cfg.num_seed_frames // self.action_repeat
        method = self.agent.method
        hooks: list[Hook] = []
        if method is not None:
            hooks.append(MethodSkills(method, self.replay, not self.pretrain, seed_steps))
        if self.sr_hook is not None:
            hooks.append(self.sr_hook)
        # Pretraining always tracks the mean intrinsic return its snapshots carry; finetuning
        # measures against it on request (forgetting=true).
        self.probes: ForgettingProbes | None = None
        if method is not None and (self.pretrain or self.forgetting):
            self.probes = ForgettingProbes(
                self.agent,
                self._probe_reward,
                self.pretrain,
                self.forgetting,
                int(self.cfg.get("forgetting_step", 0)),
                seed_steps,
                # The snapshot is loaded by now, and finetuning has not added to the memory.
                frozen_retrieval(self.sr) if self.own_retrieval and self.sr is not None else None,
            )
            hooks.append(self.probes)
        return hooks + self.extra_hooks

    @property
    def global_frame(self) -> int:
        return self.counters.frame(self.action_repeat)

    @property
    def done_file(self) -> Path:
        return self.run_dir / ("summary.json" if self.pretrain else "result.json")

    # ---------------------------------------------------------------------------- checkpoints
    def snapshot_dir(self) -> Path:
        return self.run_dir / "snapshots"

    def save_snapshot(self, frames: int) -> Path:
        path = self.snapshot_dir() / f"snapshot_{frames}.pt"
        self.guard.state(learned_state(self.agent, self.sr), "in the snapshot to be written")
        mean = self.probes.intrinsic.mean if self.probes is not None else None
        if mean is not None:
            self.guard.value("mean intrinsic return in the snapshot to be written", mean)
        write_snapshot(
            path,
            agent_name=self.agent_name,
            domain=self.domain,
            seed=int(self.cfg.seed),
            frames=frames,
            obs_dim=self.env.obs_dim,
            action_dim=self.env.action_dim,
            agent=self.agent,
            sr=self.sr_cfg,
            intrinsic_return=mean,
        )
        self.saved_snapshots.append(frames)
        return path

    def save_checkpoint(self, episode: dict[str, Any] | None = None) -> None:
        """Everything needed to continue as if never stopped. Written at episode boundaries
        (the env RNG reproduces the next reset), or on a stop signal mid-episode with the
        `episode` in progress: the simulator's state and the loop's (`_episode_state`)."""
        self.guard.state(learned_state(self.agent, self.sr), "in the checkpoint to be written")
        write_checkpoint(
            self.run_dir / CHECKPOINT_NAME,
            config=OmegaConf.to_container(self.cfg, resolve=True),
            agent=self.agent.state_dict(),
            replay=self.replay.state_dict(),
            counters=vars(self.counters).copy(),
            saved_snapshots=list(self.saved_snapshots),
            next_eval_frame=self.next_eval_frame,
            last_eval=self.last_eval,
            forgetting=(
                self.probes.state_dict()
                if self.probes is not None
                else {"intrinsic": None, "drift": None, "at": None}
            ),
            rng=rng_states(self.env, self.eval_env, self.sr),
            episode=episode,
        )
        self.guard.checkpoint_frame = self.global_frame

    def load_checkpoint(self, path: Path) -> None:
        # On CPU: RNG states and numpy-backed state must be CPU tensors; modules and optimisers
        # move what they load to their own device.
        ckpt = read_checkpoint(path, "delete it to rerun this run from its start")
        old: dict[str, Any] = ckpt["config"]
        new: dict[str, Any] = OmegaConf.to_container(self.cfg, resolve=True)  # type: ignore[assignment]
        old.setdefault("sr", new["sr"] if not self.sr_cfg.enabled else None)  # pre-SR checkpoints
        defaults = setting_defaults(self.phase, self.cfg.agent.name, self.sr_cfg.enabled)
        changed = changed_settings(old, new, defaults=defaults)
        if changed:
            raise ConfigError(
                f"run directory {self.run_dir} holds a checkpoint of a run with other settings "
                f"({'; '.join(changed)}); resume with its settings (its config.yaml) "
                "or start a new run in another directory (root_dir=... or hydra.run.dir=...)"
            )
        self.agent.load_state_dict(ckpt["agent"])
        self.replay.load_state_dict(ckpt["replay"])
        self.counters = Counters(**ckpt["counters"])
        self.saved_snapshots = list(ckpt["saved_snapshots"])
        self.next_eval_frame = ckpt["next_eval_frame"]
        self.last_eval = ckpt["last_eval"]
        if self.probes is not None:
            self.probes.load_state_dict(ckpt.get("forgetting") or {})
        self.resume_episode = ckpt.get("episode")
        if self.resume_episode is not None:  # before the RNGs: the env's reset draws from one
            self.env.set_state(self.resume_episode["env"])
        set_rng_states(ckpt["rng"], self.env, self.eval_env, self.sr)
        self.guard.checkpoint_frame = self.global_frame

    # --------------------------------------------------------------------------------- phases
    def evaluate(self, final: bool = False, stoppable: bool = False) -> dict[str, Any]:
        """`num_eval_episodes` episodes with the mean action; with `save_video` the first is
        rendered (`final`: this is the run's last evaluation, for `save_video=last`).
        `stoppable`: a stop signal ends it between episodes (`_EvaluationStopped`)."""
        returns, lengths = [], []
        meta = self.agent.method.init_meta() if self.agent.method is not None else {}
        video = self.video if self.save_video is True or final else None
        for episode in range(self.cfg.num_eval_episodes):
            if stoppable and self.stop.signum is not None:
                raise _EvaluationStopped
            ep = Episode(self.eval_env.reset(), meta)
            recording = video is not None and episode == 0
            if recording:
                video.start(self.eval_env)  # type: ignore[union-attr]
            total, length = 0.0, 0
            while not ep.time_step.last():
                for hook in self.hooks:
                    hook.before_eval_act(ep)
                action = self.agent.act(
                    ep.time_step.observation, meta, self.counters.global_step, True, ep.keys
                )
                ep.time_step = self.eval_env.step(self.guard.action(action))
                if recording:
                    video.record(self.eval_env)  # type: ignore[union-attr]
                total += ep.time_step.reward
                length += 1
            self.guard.value("evaluation return", total)
            if recording:
                path = video.save(self.global_frame)  # type: ignore[union-attr]
                self.logger.add_video(path, self.global_frame)
            returns.append(total)
            lengths.append(length * self.action_repeat)
        result: dict[str, Any] = {
            "episode_reward": float(np.mean(returns)),
            "episode_length": float(np.mean(lengths)),
            "episode": self.counters.global_episode,
            "step": self.counters.global_step,
            "returns": returns,
            "frame": self.global_frame,
        }
        row = self.logger.log(
            "eval",
            self.global_frame,
            {k: float(v) for k, v in result.items() if k not in ("returns", "frame")},
        )
        self.logger.console("eval", self.global_frame, row)
        self.last_eval = result
        return result

    def run(self) -> dict[str, Any] | None:
        """Train to `num_train_frames`. Returns the result (finetune) or summary (pretrain)."""
        if self.done_file.exists():
            print(f"{self.tag} already complete: {self.done_file} (delete it to rerun)", flush=True)
            return json.loads(self.done_file.read_text())
        self.run_dir.mkdir(parents=True, exist_ok=True)
        lock = RunLock(self.run_dir)
        lock.acquire()  # one writer per run directory
        try:
            with self.stop:  # from here a stop signal means: checkpoint after this step
                return self._run()
        except OSError as exc:
            if exc.errno not in WRITE_ERRNOS:
                raise
            raise self.guard.write_failed(exc) from None
        finally:
            lock.release()
            if [p.name for p in self.run_dir.iterdir()] == [RunLock.NAME]:  # refused in _build
                (self.run_dir / RunLock.NAME).unlink(missing_ok=True)

    def _run(self) -> dict[str, Any] | None:
        # Left by a kill mid-write; only this run's writer (it holds the lock) may remove them.
        for directory in (self.run_dir, self.snapshot_dir(), self.run_dir / VIDEO_DIR):
            for stale in remove_stale_temp_files(directory):
                print(f"{self.tag} removed {stale.name}, left by an interrupted write", flush=True)
        self._build()
        ckpt = self.run_dir / CHECKPOINT_NAME
        if ckpt.exists():
            self.load_checkpoint(ckpt)
            print(f"{self.tag} resuming from {ckpt} at frame {self.global_frame:,}", flush=True)
        atomic_write_text(self.run_dir / "config.yaml", OmegaConf.to_yaml(self.cfg, resolve=True))
        wandb_run = None
        if self.use_wandb:
            wandb_run = start_wandb(
                self.run_dir,
                str(self.cfg.get("wandb_project", "selfref")),
                group=self.run_name,
                name=self.tag.strip("[]").replace(" ", "_"),
                config=OmegaConf.to_container(self.cfg, resolve=True),  # type: ignore[arg-type]
            )
        self.logger = Logger(
            self.run_dir,
            self.cfg.num_train_frames,
            self.tag,
            resume_frame=self.global_frame,
            next_eval_frame=self.next_eval_frame,
            tb=self.cfg.tensorboard,
            wandb=wandb_run,
        )
        try:
            self._train()
            result = self._finish()
        finally:
            self.logger.close()
        if self.cfg.keep_checkpoint:
            self.save_checkpoint()  # the final state, replay included (e.g. for visitation plots)
        else:
            ckpt.unlink(missing_ok=True)  # the replay makes it large; the result marks completion
        return result

    def _train(self) -> None:
        """Act, step, store, update; at each episode's end log, check, snapshot, checkpoint.
        Skills, SR and the forgetting probes act at the hooks' points (`selfref.train.hooks`)."""
        cfg, agent, replay, c = self.cfg, self.agent, self.replay, self.counters
        seed_steps = cfg.num_seed_frames // self.action_repeat
        update_every, batch_size = cfg.ddpg.update_every_steps, cfg.ddpg.batch_size
        stop_at = cfg.stop_at_frame
        clock = time.perf_counter
        self._start_time = clock()
        for hook in self.hooks:
            hook.start(c.global_step)
        ep = self._resumed_episode() if self.resume_episode is not None else self._new_episode()
        while self.global_frame < cfg.num_train_frames:
            if ep.steps == 0:
                self._evaluate_if_due(ep)
            if stop_at and self.global_frame >= stop_at:
                self._stop_now(ep, asked=True)  # after the evaluation due at this frame
            t0 = clock()
            self._at("before_act", ep, c.global_step)
            obs = ep.time_step.observation
            action = self.guard.action(
                agent.act(obs, ep.meta, c.global_step, False, extra_keys=ep.keys)
            )
            t1 = clock()
            next_step = self.env.step(action)
            t2 = clock()
            if not math.isfinite(next_step.reward):
                raise self.guard.non_finite("task reward", next_step.reward)
            replay.add(obs, action, next_step.reward, next_step.discount, **ep.meta, **ep.extras)
            c.global_step += 1
            self._at("after_step", ep, action, next_step, c.global_step)
            ep.advance(next_step)
            # Where the time goes (ms per call), logged with each episode: the benchmark's floor.
            timings = {"time/act_ms": (t1 - t0) * 1e3, "time/env_step_ms": (t2 - t1) * 1e3}
            if c.global_step >= seed_steps and c.global_step % update_every == 0:
                t3 = clock()
                batch = replay.sample(batch_size)
                t4 = clock()
                metrics = agent.update(batch, c.global_step, self.pretrain)
                self.logger.add_metrics(self.guard.metrics(metrics))
                timings["time/sample_ms"] = (t4 - t3) * 1e3
                timings["time/update_ms"] = (clock() - t4) * 1e3
            self.logger.add_metrics(timings)
            if ep.time_step.last():
                self._end_episode(ep)
                ep = self._new_episode()
            if self.stop.signum is not None:
                self._stop_now(ep)

    def _at(self, point: str, *args: Any) -> None:
        """Call every hook at `point`; check and log what they measured."""
        for hook in self.hooks:
            metrics = getattr(hook, point)(*args)
            if metrics:
                self.logger.add_metrics(self.guard.metrics(metrics))

    def _new_episode(self) -> Episode:
        ep = Episode(self.env.reset())
        for hook in self.hooks:
            hook.episode_start(ep)
        return ep

    def _evaluate_if_due(self, ep: Episode) -> None:
        """Finetuning evaluates every `eval_every_frames`, between episodes."""
        if self.pretrain or self.cfg.eval_every_frames <= 0:
            return
        every = self.cfg.eval_every_frames
        if self.global_frame < self.next_eval_frame:
            return
        rng = rng_states(self.env, self.eval_env, self.sr)
        try:
            # The last evaluation: no episode starts at or past the next one's frame before the
            # end, and `_finish` will not find one overdue.
            last = self.global_frame + every > self.cfg.num_train_frames
            self.evaluate(final=last, stoppable=True)
        except _EvaluationStopped:  # redone on resume, from the same generators
            set_rng_states(rng, self.env, self.eval_env, self.sr)
            self._stop_now(ep)
        self.next_eval_frame = self.global_frame + every

    def _end_episode(self, ep: Episode) -> None:
        """Store the final state, then log the episode, check the weights, and write the
        snapshots and checkpoint that are due."""
        c = self.counters
        self._at("final_state", ep)
        self.replay.end_episode(ep.time_step.observation, **ep.meta, **ep.extras)
        self._at("episode_end", ep, c.global_step)
        c.global_episode += 1
        frame = self.global_frame
        row = self.logger.log(
            "train",
            frame,
            {
                "step": c.global_step,
                "episode": c.global_episode,
                "episode_reward": ep.reward,
                "episode_length": ep.steps * self.action_repeat,
                "buffer_size": len(self.replay),
                "fps": self.logger.fps(frame),
                "total_time": time.perf_counter() - self._start_time,
            },
        )
        self.logger.console("train", frame, row)
        learned = learned_state(self.agent, self.sr)
        self.guard.state(learned, "among the weights and optimiser moments")
        for due in sorted(self.cfg.snapshots):
            if frame >= due and due not in self.saved_snapshots:
                path = self.save_snapshot(due)
                print(f"{self.tag} saved snapshot {path}", flush=True)
        every = self.cfg.checkpoint_every_frames
        if every > 0 and frame - (self.guard.checkpoint_frame or 0) >= every:
            self.save_checkpoint()

    # ------------------------------------------------------------------- stopping on a signal
    def _stop_now(self, ep: Episode, asked: bool = False) -> NoReturn:
        """Checkpoint the episode in progress, then stop: the step that was running when the
        signal came has finished (or `stop_at_frame` was reached: `asked`), so the run resumes
        exactly where it was."""
        time_step = ep.time_step
        self.save_checkpoint(
            episode={
                "time_step": time_step._asdict() | {"step_type": int(time_step.step_type)},
                "meta": dict(ep.meta),
                "reward": ep.reward,
                "steps": ep.steps,
                "env": self.env.get_state(),
                "meters": {k: list(v) for k, v in self.logger.meters.items()},
            }
        )
        ckpt = self.run_dir / CHECKPOINT_NAME
        if asked:
            raise StoppedAsAsked(
                f"{self.tag} stopped at frame {self.global_frame:,} "
                f"(stop_at_frame={self.cfg.stop_at_frame}); checkpoint written to {ckpt}: run "
                "the same command without stop_at_frame to go on from it"
            )
        raise Preempted(
            f"{self.tag} stopped by {self.stop.name} at frame {self.global_frame:,}; "
            f"checkpoint written to {ckpt}: run the same command again to resume from it",
            int(self.stop.signum),  # type: ignore[arg-type]
        )

    def _resumed_episode(self) -> Episode:
        """The loop's state from a mid-episode checkpoint (the env's was set when loading)."""
        episode, self.resume_episode = self.resume_episode, None
        assert episode is not None
        ts = episode["time_step"]
        time_step = TimeStep(
            dm_env.StepType(ts["step_type"]),
            float(ts["reward"]),
            float(ts["discount"]),
            np.asarray(ts["observation"], np.float32),
        )
        for key, (total, count) in episode["meters"].items():
            self.logger.meters[key] = [total, count]
        return Episode(
            time_step, dict(episode["meta"]), float(episode["reward"]), int(episode["steps"])
        )

    def _probe_reward(self, batch: Batch) -> torch.Tensor:
        """The method's reward for transitions outside a replay batch (the query module's
        rollouts, the forgetting probe's episodes), by `URLMethod.compute_reward`: running
        statistics frozen, and for kNN methods measured against a replay batch of the update's
        size — the set the agent's own reward is measured in — rather than among the rollout's
        states, which are each other's temporal neighbours. That batch comes from a generator
        seeded by (seed, step): the run's streams do not move, and a resumed run draws the same."""
        method = self.agent.method
        assert method is not None
        reference = None
        if method.needs_reference and len(self.replay) >= 2:
            rng = np.random.default_rng([int(self.cfg.seed), self.counters.global_step])
            try:
                reference = self.replay.sample(int(self.cfg.ddpg.batch_size), rng)
            except RuntimeError:  # no sampleable transition yet (urlb_sampling, first episode)
                reference = None
        return method.compute_reward(batch, reference)

    def _finish(self) -> dict[str, Any]:
        frame = self.global_frame
        if self.pretrain:
            summary = {
                "agent": self.agent_name,
                "sr": self.sr_cfg.enabled,
                "sr_mode": self.sr_cfg.mode if self.sr_cfg.enabled else None,
                "domain": self.domain,
                "seed": int(self.cfg.seed),
                "pretrain_frames": frame,
                "snapshots": {
                    str(s): str(self.snapshot_dir() / f"snapshot_{s}.pt")
                    for s in self.saved_snapshots
                },
            }
            atomic_write_text(self.done_file, json.dumps(summary, indent=2) + "\n")
            print(f"{self.tag} done: snapshots in {self.snapshot_dir()}", flush=True)
            return summary
        # The final evaluation gives the score. URLB's 100,010 frames end 10 steps after the
        # evaluation at 100k, which stays the final one: evaluate again only if one is overdue.
        every = self.cfg.eval_every_frames
        if self.last_eval is None or every <= 0 or frame - self.last_eval["frame"] >= every:
            self.evaluate(final=True)
        assert self.last_eval is not None
        result = {
            "agent": self.agent_name,
            "run_name": self.run_name,  # agent + SR tag: tells ablations apart (selfref report)
            "hidden_dim": int(self.cfg.ddpg.hidden_dim),
            "sr": self.sr_cfg.enabled,
            "sr_mode": self.sr_cfg.mode if self.sr_cfg.enabled else None,
            "domain": self.domain,
            "task": self.task,
            "seed": int(self.cfg.seed),
            "pretrain_frames": self.pretrain_frames,
            "finetune_frames": frame,
            "score": self.last_eval["episode_reward"],
            "eval_returns": self.last_eval["returns"],
            "snapshot": str(self.snapshot_file) if self.snapshot_file else None,
        }
        if self.forgetting:
            assert self.probes is not None and self.snapshot is not None
            result["forgetting"] = self.probes.result(self.snapshot.get("intrinsic_return"))
        atomic_write_text(self.done_file, json.dumps(result, indent=2) + "\n")
        print(
            f"{self.tag} done: score {result['score']:.1f}, result in {self.done_file}", flush=True
        )
        return result
