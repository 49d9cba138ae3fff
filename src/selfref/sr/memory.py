"""The reference memory: past states the agent may retrieve, and the archive that outlives them.

Every state of every finished episode gets a global id (0, 1, 2, … in the order stored). Two
windows over those ids matter:

* the **retrievable window**: the latest `window` states. Only they are searched (cosine kNN over
  L2-normalised states), and only finished episodes are ever in it, because episodes are appended
  when they end: the current episode can never be retrieved.
* the **archive**: the latest `archive` ≥ `window` states, kept so that the key ids stored with a
  replay transition stay readable for as long as that transition can be sampled (see
  `archive_size`).

A key id expands to a trajectory of D ids: the key and the D − 1 states after it in its episode,
or, when the key is closer than D steps to its episode's end, that episode's last D states (an
episode shorter than D repeats its last state). Id −1 means "no key" (fewer than k states stored
yet) and reads as an all-zero state.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from selfref.errors import ConfigError
from selfref.schema import SR_BACKENDS

BACKENDS = SR_BACKENDS


def archive_size(window: int, replay_capacity: int, traj_len: int, max_episode_steps: int) -> int:
    """States to keep addressable so that no stored key id goes stale while its transition can
    be sampled. A replay row written when the memory held M states points at trajectories
    starting at ids ≥ M − window − (D − 1); it can be sampled until `replay_capacity` − 1 more
    rows are written, during which the memory gains at most those rows plus the states of the
    row's own episode written before it (episodes are appended when they end): ≤ capacity +
    episode length. Hence window + capacity + D + episode + 1 states (tested with both rings
    wrapping)."""
    return window + replay_capacity + traj_len + max_episode_steps + 1


def normalise(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm (zero rows stay zero), so inner product = cosine."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(norm, 1e-12)


class SearchBackend(Protocol):
    """Exact inner-product top-k over the window's normalised keys, kept oldest first."""

    def append(self, keys: np.ndarray, evict: int) -> None: ...

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]: ...

    def reset(self) -> None: ...


class FaissBackend:
    """`faiss.IndexFlatIP` (or `GpuIndexFlatIP` when CUDA and faiss-gpu are present). Eviction
    removes the oldest rows in place, so an index position maps to `oldest id + position`."""

    def __init__(self, dim: int, use_gpu: bool) -> None:
        import faiss

        self.faiss = faiss
        self.dim = dim
        self.gpu = use_gpu and hasattr(faiss, "StandardGpuResources")
        self._keys = np.zeros((0, dim), np.float32)  # a host copy: GPU indexes cannot remove
        self.reset()

    index: Any

    def reset(self) -> None:
        if self.gpu:
            self._res = self.faiss.StandardGpuResources()
            self.index = self.faiss.GpuIndexFlatIP(self._res, self.dim)
        else:
            self.index = self.faiss.IndexFlatIP(self.dim)
        self._keys = np.zeros((0, self.dim), np.float32)

    def append(self, keys: np.ndarray, evict: int) -> None:
        if self.gpu:  # rebuild from the host copy: cheap next to an episode of env steps
            self._keys = np.concatenate([self._keys[evict:], keys])
            self.index.reset()
            self.index.add(self._keys)
            return
        if evict:
            self.index.remove_ids(self.faiss.IDSelectorRange(0, evict))
        self.index.add(keys)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.index.search(np.ascontiguousarray(queries, np.float32), k)


class TorchBackend:
    """Matmul + `torch.topk` on `device`; on this project's 2-core CPU it answers one query over
    100k keys 1.2× (24-d walker states) to 1.85× (78-d quadruped) faster than Faiss's flat scan
    (BLAS on both cores vs one thread; see docs/sr.md). The keys
    are kept transposed, (dim, n): one query is then a row times a contiguous matrix, which
    BLAS runs ~1.8× faster here than against the transpose of row-major keys."""

    def __init__(self, dim: int, device: torch.device) -> None:
        self.dim, self.device = dim, device
        self.reset()

    def reset(self) -> None:
        self.keys_t = torch.zeros((self.dim, 0), device=self.device)

    def append(self, keys: np.ndarray, evict: int) -> None:
        new = torch.as_tensor(keys, device=self.device).T
        self.keys_t = torch.cat([self.keys_t[:, evict:], new], dim=1)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = torch.as_tensor(np.ascontiguousarray(queries, np.float32), device=self.device)
        n = self.keys_t.shape[1]
        if n == 0:
            return np.full((len(q), k), -np.inf, np.float32), np.full((len(q), k), -1, np.int64)
        scores, pos = top_k(q @ self.keys_t, min(k, n))
        if k > n:  # pad like Faiss: label −1
            pad = k - n
            scores = torch.cat([scores, scores.new_full((len(q), pad), -torch.inf)], dim=1)
            pos = torch.cat([pos, pos.new_full((len(q), pad), -1)], dim=1)
        return scores.cpu().numpy(), pos.cpu().numpy()


def top_k(scores: Tensor, k: int, chunks: int = 256) -> tuple[Tensor, Tensor]:
    """`torch.topk(scores, k, dim=1)`, exact, for one long row (one query against the window)
    without a selection over the whole row: the k-th largest of the row's chunk maxima, t, has
    at least k elements at or above it (k chunks' maxima), so the row's k best are all ≥ t and
    only those candidates are ranked. One `amax` pass and one `>=` pass, both vectorised,
    replace topk's per-element selection (measured 5–8% faster on 100k scores just after the
    scan than topk over two halves, one per core)."""
    nq, n = scores.shape
    if nq > 1 or n < 4 * chunks or k > chunks:
        return torch.topk(scores, k, dim=1)
    row = scores[0]
    size = n // chunks
    maxima = row[: size * chunks].view(chunks, size).amax(dim=1)
    if n % chunks:  # the tail is one more chunk
        maxima = torch.cat([maxima, row[size * chunks :].amax().view(1)])
    threshold = torch.topk(maxima, k).values[-1]
    # NaNs rank above everything in topk (a chunk holding one has a NaN maximum): keep them too.
    candidates = ((row >= threshold) | row.isnan()).nonzero().squeeze(1)
    best, j = torch.topk(row[candidates], k)
    return best.view(1, k), candidates[j].view(1, k)


def make_backend(name: str, dim: int, device: torch.device) -> SearchBackend:
    if name not in BACKENDS:
        raise ConfigError(f"unknown sr.backend {name!r}; valid choices: {', '.join(BACKENDS)}")
    if name == "auto":
        # Faiss on GPUs (its GpuIndexFlatIP), torch's BLAS matmul on CPUs (measured faster for
        # the one query per env step SR makes; both are exact).
        gpu_faiss = False
        if device.type == "cuda":
            try:
                import faiss

                gpu_faiss = hasattr(faiss, "StandardGpuResources")
            except ImportError:
                pass
        name = "faiss" if gpu_faiss else "torch"
    if name == "faiss":
        try:
            return FaissBackend(dim, use_gpu=device.type == "cuda")
        except ImportError:
            raise ConfigError(
                "sr.backend=faiss needs the faiss-cpu (or faiss-gpu) package; "
                "install it or use sr.backend=torch"
            ) from None
    return TorchBackend(dim, device)


class ReferenceMemory:
    """States of finished episodes: searchable window + id-addressable archive (see module doc)."""

    def __init__(
        self,
        obs_dim: int,
        window: int = 100_000,
        archive: int | None = None,
        traj_len: int = 5,
        backend: str = "auto",
        device: torch.device | str = "cpu",
    ) -> None:
        archive = window if archive is None else archive
        if archive < window:
            raise ValueError(f"archive {archive} is smaller than the window {window}")
        self.obs_dim, self.window, self.capacity, self.traj_len = obs_dim, window, archive, traj_len
        self.device = torch.device(device)
        self.backend_name = backend
        self.backend = make_backend(backend, obs_dim, self.device)
        # Rows [0, archive) are the ring; rows [archive, archive + D − 1) repeat its first D − 1
        # rows, so that every trajectory is D consecutive rows (gathered as one block); the last
        # D rows are zeros: the trajectory that id −1 reads.
        rows = archive + 2 * traj_len - 1
        self.sentinel = archive + traj_len - 1
        self.states = np.zeros((rows, obs_dim), np.float32)
        self.traj_start = np.full(rows, -1, np.int64)  # per key: its trajectory's first id
        self.episode_last = np.full(rows, -1, np.int64)  # per state: its episode's last id
        self.total = 0  # states ever stored = the next global id
        self.searchable = 0  # states in the search index (= min(total, window))
        self._sync_device()

    def _sync_device(self) -> None:
        """Torch views of the archive for gathering inside updates (shared memory on CPU)."""
        if self.device.type == "cpu":
            self.states_t = torch.from_numpy(self.states)
        else:
            self.states_t = torch.as_tensor(self.states, device=self.device)
        # Row r of `windows` is the D consecutive states starting at archive row r.
        self.windows_t = self.states_t.as_strided(
            (self.sentinel + 1, self.traj_len * self.obs_dim), (self.obs_dim, 1)
        )

    def _refresh_mirror(self) -> None:
        m = self.traj_len - 1
        if m:
            self.states[self.capacity : self.capacity + m] = self.states[:m]

    def __len__(self) -> int:
        return self.searchable

    @property
    def oldest_searchable(self) -> int:
        return self.total - self.searchable

    # -------------------------------------------------------------------------------- writing
    def add_episode(self, states: np.ndarray) -> None:
        """Append a finished episode (all its states, final one included)."""
        states = np.asarray(states, np.float32)
        n = len(states)
        if n == 0:
            return
        if n > self.capacity:
            raise ValueError(f"an episode of {n} states does not fit an archive of {self.capacity}")
        ids = np.arange(self.total, self.total + n)
        rows = ids % self.capacity
        first, last = self.total, self.total + n - 1
        self.states[rows] = states
        self.episode_last[rows] = last
        self.traj_start[rows] = np.maximum(first, np.minimum(ids, last - self.traj_len + 1))
        self._refresh_mirror()
        if self.device.type != "cpu":
            touched = np.concatenate([rows, np.arange(self.capacity, self.sentinel)])
            index = torch.as_tensor(touched, device=self.device)
            self.states_t[index] = torch.as_tensor(self.states[touched], device=self.device)
        self.total += n
        new = states[-self.window :]
        evict = max(0, self.searchable + len(new) - self.window)
        self.backend.append(normalise(new), evict)
        self.searchable = min(self.window, self.searchable + len(new))

    # ------------------------------------------------------------------------------- reading
    def search(
        self, queries: np.ndarray, k: int, exclude: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ids of the k most cosine-similar window states to each query (−1 where fewer than k
        are stored) and their similarities. queries: (n, obs_dim). `exclude` (n, 2): per query
        an id range [first, last] that must not be returned (`sr.requery`: the transition's own
        episode); searched exactly, as the best k + (widest range) and then filtered."""
        if exclude is None:
            scores, pos = self.backend.search(normalise(np.atleast_2d(queries)), k)
            ids = np.where(pos >= 0, pos + self.oldest_searchable, -1)
            return ids.astype(np.int64), scores
        lo, hi = self._within_window(exclude)  # only these can take a place among the best
        wide = int(np.clip(hi - lo + 1, 0, None).max(initial=0))
        ids, scores = self.search(queries, min(k + wide, max(self.searchable, k)))
        keep = (ids >= 0) & ~((ids >= lo) & (ids <= hi))
        order = np.argsort(~keep, axis=1, kind="stable")[:, :k]  # kept ones first, by score
        ids, scores, keep = (np.take_along_axis(a, order, 1) for a in (ids, scores, keep))
        return np.where(keep, ids, -1), np.where(keep, scores, -np.inf).astype(np.float32)

    def random_ids(
        self, n: int, k: int, rng: np.random.Generator, exclude: np.ndarray | None = None
    ) -> np.ndarray:
        """k uniformly drawn window ids per row (the `random` ablation), none in the row's
        `exclude` range [first, last] (redrawn), −1 where the window has no other state."""
        if self.searchable == 0:
            return np.full((n, k), -1, np.int64)
        ids = rng.integers(self.oldest_searchable, self.total, size=(n, k))
        if exclude is None:
            return ids
        lo, hi = self._within_window(exclude)
        empty = (hi - lo + 1 >= self.searchable)[:, 0]  # the range covers the whole window
        ids[empty] = -1
        while (bad := (ids >= lo) & (ids <= hi)).any():
            ids[bad] = rng.integers(self.oldest_searchable, self.total, size=int(bad.sum()))
        return ids

    def _within_window(self, exclude: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 2) excluded id ranges clipped to the window: columns lo, hi (empty if hi < lo)."""
        lo = np.maximum(exclude[:, :1], self.oldest_searchable)
        return lo, np.minimum(exclude[:, 1:], self.total - 1)

    def episode_range(self, first: np.ndarray) -> np.ndarray:
        """(n,) ids at which episodes begin (the memory's `total` when they started) → (n, 2)
        [first, last] id ranges of those episodes once appended; an empty range (last < first)
        for an episode not appended yet (it is the current one) or no longer archived."""
        first = np.asarray(first, np.int64)
        held = (first < self.total) & (first >= self.total - self.capacity)
        last = np.where(held, self.episode_last[first % self.capacity], first - 1)
        return np.stack([first, last], axis=1)

    def _rows(self, ids: np.ndarray) -> np.ndarray:
        return np.where(ids >= 0, ids % self.capacity, self.sentinel)

    def readable(self, ids: np.ndarray) -> bool:
        """Whether every key id is −1 or still in the archive, with its whole trajectory."""
        ids = np.asarray(ids)
        live = ids[ids >= 0]
        oldest = self.total - self.capacity
        if not np.all((live < self.total) & (live >= oldest)):
            return False
        return bool(np.all(self.traj_start[live % self.capacity] >= oldest))

    def trajectory_ids(self, ids: np.ndarray) -> np.ndarray:
        """(…, k) key ids → (…, k, D) ids of their trajectories (−1 stays −1)."""
        rows = self._rows(ids)
        start, last = self.traj_start[rows], self.episode_last[rows]
        traj = np.minimum(start[..., None] + np.arange(self.traj_len), last[..., None])
        return np.where(ids[..., None] >= 0, traj, -1)

    def trajectories(self, ids: np.ndarray) -> np.ndarray:
        """(…, k) key ids → (…, k·D, obs_dim) states, each key's D states in time order."""
        traj = self.trajectory_ids(ids)
        out = self.states[self._rows(traj)]
        return out.reshape(*ids.shape[:-1], -1, self.obs_dim)

    def trajectories_t(self, ids: Tensor) -> Tensor:
        """Batched `trajectories`, what the aggregators attend to: (B, k) key ids → (B, k·D,
        obs_dim) on device. A trajectory is D consecutive archive rows, gathered as one block
        (unless it lies in an episode shorter than D, whose repeated last state needs the
        row-by-row path)."""
        keys = ids.cpu().numpy()
        if not self.readable(keys):
            raise RuntimeError(
                "a stored SR key id points to a state the archive no longer holds; "
                "the archive is smaller than archive_size(...) requires"
            )
        rows = self._rows(keys)
        start, last = self.traj_start[rows], self.episode_last[rows]
        if np.any((last - start < self.traj_len - 1) & (keys >= 0)):
            traj = torch.as_tensor(self._rows(self.trajectory_ids(keys)))
            states = self.states_t.index_select(0, traj.reshape(-1).to(self.device))
        else:
            first = torch.as_tensor(np.where(keys >= 0, start % self.capacity, self.sentinel))
            states = self.windows_t.index_select(0, first.reshape(-1).to(self.device))
        return states.view(ids.shape[0], -1, self.obs_dim)

    # ---------------------------------------------------------------------------- checkpoints
    def state_dict(self, last: int | None = None) -> dict[str, Any]:
        """The latest `last` states (all archived ones by default) with their episode layout;
        a snapshot passes `last=window + D − 1`: what finetuning may retrieve, with the
        trajectories of the window's oldest keys."""
        n = min(self.total, self.capacity if last is None else last)
        ids = np.arange(self.total - n, self.total)
        rows = ids % self.capacity
        return {
            "states": torch.from_numpy(self.states[rows].copy()),
            "ids": torch.from_numpy(ids),
            "episode_last": torch.from_numpy(self.episode_last[rows].copy()),
            "traj_start": torch.from_numpy(self.traj_start[rows].copy()),
            "total": self.total,
            "window": self.window,
            "traj_len": self.traj_len,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore stored states under their original ids; the newest `window` become the
        searchable window (this memory's window, which may differ from the saved one)."""
        if state["traj_len"] != self.traj_len:
            raise ConfigError(
                f"the saved reference memory has sr.D={state['traj_len']}, not sr.D={self.traj_len}"
            )
        ids = state["ids"].numpy()
        if len(ids) > self.capacity:
            ids = ids[-self.capacity :]
        n = len(ids)
        rows = ids % self.capacity
        self.states[rows] = state["states"].numpy()[-n:]
        self.episode_last[rows] = state["episode_last"].numpy()[-n:]
        self.traj_start[rows] = state["traj_start"].numpy()[-n:]
        self.total = int(state["total"])
        self._refresh_mirror()
        self._sync_device()
        self.backend.reset()
        # A partial history (a snapshot's window) starts D − 1 states before its oldest key
        # whose trajectory it holds; with a larger window than the saved one, stay within it.
        complete = n == 0 or ids[0] == 0
        self.searchable = min(self.window, n if complete else max(n - (self.traj_len - 1), 0))
        if self.searchable:
            self.backend.append(normalise(self.states[rows[-self.searchable :]]), 0)
