"""Small shared helpers: device choice, seeding, schedules, target updates, atomic files."""

from __future__ import annotations

import ctypes
import itertools
import os
import random
import re
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from selfref.errors import ConfigError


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


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> None:
    """Write to a temp file in the same directory, fsync, then rename: a killed run never leaves
    a truncated file under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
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
