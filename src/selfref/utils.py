"""Small shared helpers: device choice, seeding, schedules, target updates, atomic files."""

from __future__ import annotations

import ctypes
import hashlib
import io
import itertools
import math
import os
import random
import re
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any, cast

import numpy as np
import torch
from torch import nn

from selfref.errors import ConfigError, first_line


def pick_device(name: str = "auto") -> torch.device:
    """`auto` means CUDA when present, else CPU: nothing in selfref assumes a GPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={name!r} but CUDA is not available; valid choices: auto, cpu")
    return torch.device(name)


def set_seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def flush_denormals() -> None:
    """Treat denormal floats as zero (FTZ/DAZ). Attention weights of far-off retrieved states,
    Adam moments of tiny gradients and the like underflow into denormals, which x86 cores
    handle 10–100× slower (measured: a batched attention matmul 15× slower at 8% denormal
    weights); nothing in RL needs numbers below 1e-38. Call it before torch's first parallel
    op: its worker threads inherit the setting from the thread that creates them."""
    torch.set_flush_denormal(True)


#: glibc's mallopt parameters (malloc.h) and the values `keep_freed_memory` sets.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD = 32 << 20  # glibc's largest: buffers above it are still mapped and unmapped
_TRIM_THRESHOLD = 1 << 30


def keep_freed_memory() -> bool:
    """Keep the memory of freed tensors in the process (glibc malloc) instead of returning it to
    the kernel. PyTorch's CPU allocator is plain malloc: a batch-512 update frees and re-allocates
    ~100 activation buffers of 0.5–1 MB, which glibc maps and unmaps (or trims) each time, so
    every first write to them page-faults (measured: ~800 minor faults and ~8% of an RND update
    on walker). A user's own MALLOC_MMAP_THRESHOLD_ / MALLOC_TRIM_THRESHOLD_ win. Returns
    whether it was applied."""
    own = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
    if sys.platform != "linux" or any(k in os.environ for k in own):
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(
        mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD) and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
    )


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging, fused over all parameters (one kernel instead of one per tensor)."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


_LINEAR = re.compile(r"^linear\(([^,]+),([^,]+),([^,]+)\)$")


def schedule(spec: float | str, step: int) -> float:
    """Schedules are data, as in DrQ-v2: a number, or 'linear(init,final,duration)'."""
    if isinstance(spec, int | float):
        return float(spec)
    match = _LINEAR.match(str(spec).replace(" ", ""))
    if match is None:
        try:
            return float(spec)
        except ValueError:
            raise ConfigError(
                f"bad schedule {spec!r}; valid forms: a number or 'linear(init,final,duration)'"
            ) from None
    init, final, duration = (float(g) for g in match.groups())
    mix = np.clip(step / duration, 0.0, 1.0)
    return float((1.0 - mix) * init + mix * final)


def file_mode() -> int:
    """The mode a plain `open()` would give a new file under the current umask (mkstemp's temp
    files are 0600, which would leave a run's outputs unreadable to the user's group)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


#: `atomic_torch_save` stores the SHA-256 of the archive torch.save wrote in its zip comment
#: (which torch.load and zipfile ignore: the file stays a plain torch file), so that a damaged
#: checkpoint or snapshot is never loaded silently.
CHECKSUM_TAG = b"selfref-sha256:"
_EOCD = b"PK\x05\x06"  # the zip end-of-central-directory record: 22 bytes + the comment
_COMMENT_LEN = len(CHECKSUM_TAG) + 64


class CorruptFileError(ConfigError):
    """A checkpoint or snapshot that fails its checksum or cannot be read."""


class _WholeWrites:
    """A raw file whose `write` writes all it is given or raises: torch.save ignores the
    count a raw write returns, which is short when a signal interrupts a large write."""

    def __init__(self, raw: Any) -> None:
        self.raw = raw

    def write(self, data: Any) -> int:
        view = memoryview(data).cast("B")
        done = 0
        while done < len(view):
            done += self.raw.write(view[done:])
        return done

    def flush(self) -> None:
        pass


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> None:
    """torch.save with its checksum in the zip comment, to a temp file in the same directory,
    fsync, then rename: a killed run never leaves a truncated file under the final name, and a
    file damaged later fails `verified_torch_load`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # Unbuffered: a failed write (a full disk) reaches torch.save as the OSError it is,
        # which it passes on, rather than as a zip writer's position mismatch.
        with os.fdopen(fd, "w+b", buffering=0) as f:
            torch.save(obj, cast(IO[bytes], _WholeWrites(f)))
            size = f.seek(0, os.SEEK_END)
            f.seek(size - 22)
            if f.read(4) != _EOCD:  # torch.save writes no comment: its record ends the file
                raise RuntimeError(f"unexpected torch.save layout writing {path}")
            f.seek(0)
            digest = hashlib.sha256()
            left = size - 2  # everything but the comment length
            while left:
                chunk = f.read(min(left, 1 << 24))
                digest.update(chunk)
                left -= len(chunk)
            comment = CHECKSUM_TAG + digest.hexdigest().encode()
            f.seek(size - 2)
            f.write(len(comment).to_bytes(2, "little") + comment)
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except OSError as exc:  # named after the file it was writing, not the temp file
        Path(tmp).unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def verified_torch_load(path: str | os.PathLike[str], fix: str, weights_only: bool) -> Any:
    """torch.load of what `atomic_torch_save` wrote, after checking its checksum (files written
    without one load unchecked). A damaged or unreadable file is one CorruptFileError naming
    it, the reason, and `fix` (what to do about it)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CorruptFileError(f"cannot read {path}: {exc.strerror or exc}; {fix}") from None
    eocd = len(data) - 22 - _COMMENT_LEN
    tagged = data.endswith(CHECKSUM_TAG, 0, len(data) - 64) or CHECKSUM_TAG in data[-200:]
    if tagged:
        stored = data[-64:]
        intact = eocd >= 0 and data[eocd : eocd + 4] == _EOCD
        intact = intact and data[eocd + 20 : eocd + 22] == _COMMENT_LEN.to_bytes(2, "little")
        actual = hashlib.sha256(memoryview(data)[: eocd + 20]).hexdigest().encode()
        if not intact or actual != stored:
            raise CorruptFileError(f"{path} is damaged (its checksum does not match); {fix}")
    if not data.startswith(b"PK\x03\x04"):  # torch.save's zip archive
        reason = "the file is empty" if not data else "not a torch.save file"
        raise CorruptFileError(f"cannot read {path} ({reason}); {fix}")
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=weights_only)
    except Exception as exc:  # truncated or foreign: torch's errors share no base class
        raise CorruptFileError(f"cannot read {path} ({first_line(exc, 100)}); {fix}") from None


class RunLock:
    """One writer per run directory: an exclusive `flock` on `<run_dir>/.lock`, held while the
    run trains. The kernel drops it when the process ends, however it ends, so a crashed run
    never leaves it stuck. The file names the holder for the refusal message."""

    NAME = ".lock"

    def __init__(self, run_dir: str | os.PathLike[str]) -> None:
        self.path = Path(run_dir) / self.NAME
        self.fd: int | None = None

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, file_mode())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise ConfigError(
                f"run directory {self.path.parent} is in use by {holder}; wait for that run to "
                "end or stop it (two processes would interleave its logs and checkpoints)"
            ) from None
        os.ftruncate(fd, 0)
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} since {stamp}\n".encode())
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock
            self.fd = None


def remove_stale_temp_files(directory: str | os.PathLike[str]) -> list[Path]:
    """Delete the temp files an interrupted atomic write left (`.<name>.<random>.tmp`). Only
    the run directory's own writer may call this (it holds the run's lock)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = [p for pattern in (".*.tmp", ".*.tmp.mp4") for p in directory.glob(pattern)]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def weight_init(module: nn.Module) -> None:
    """Orthogonal init with zero bias, as in DrQ-v2/URLB."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight.data)
        if module.bias is not None:
            module.bias.data.fill_(0.0)


def mlp(in_dim: int, hidden_dim: int, out_dim: int, depth: int = 2) -> nn.Sequential:
    """`depth` hidden ReLU layers, then a linear output."""
    layers: list[nn.Module] = []
    dims = [in_dim] + [hidden_dim] * depth
    for a, b in itertools.pairwise(dims):
        layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*layers)


def make_adam(params: Iterable[nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel where the device supports it (one kernel for all tensors)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


def first_non_finite(tree: Any, prefix: str = "") -> str | None:
    """The dotted name of the first floating-point tensor or array in a nested state dict that
    holds a NaN or an infinity, or None: checked before anything is saved, so that no
    checkpoint or snapshot ever holds one (the guard in `Workspace`)."""
    if isinstance(tree, torch.Tensor):
        if not tree.is_floating_point() or tree.numel() == 0:
            return None
        # One NaN-propagating reduction: ~10x faster than isfinite(t).all() on CPU.
        low, high = torch.aminmax(tree.detach())
        bad = not (math.isfinite(float(low)) and math.isfinite(float(high)))
        return prefix.rstrip(".") if bad else None
    if isinstance(tree, np.ndarray):
        bad = np.issubdtype(tree.dtype, np.floating) and not np.isfinite(tree).all()
        return prefix.rstrip(".") if bad else None
    if isinstance(tree, float):
        return None if math.isfinite(tree) else prefix.rstrip(".")
    items: Any = ()
    if isinstance(tree, dict):
        items = tree.items()
    elif isinstance(tree, list | tuple):
        items = enumerate(tree)
    for key, value in items:
        found = first_non_finite(value, f"{prefix}{key}.")
        if found is not None:
            return found
    return None


class StopRequest:
    """SIGTERM, SIGUSR2 (what Slurm and submitit send before a preemption or time limit) and
    SIGINT ask the run to stop after its current step, so that it can checkpoint first: the
    handler only records the signal. Repeats are ignored while the run winds down (Slurm sends
    SIGTERM after SIGUSR2), except a second SIGINT, which stops at once (Ctrl-C twice).
    Handlers can only be installed from the main thread; elsewhere signals keep their
    defaults."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self.signum = signum
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for name in ("SIGTERM", "SIGUSR2", "SIGINT"):
                sig = getattr(signal, name, None)  # no SIGUSR2 on Windows
                if sig is not None:
                    self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
