"""Samplers that feed each LDP model exactly its data, straight from a store.

Every sampler is a ``torch.utils.data.IterableDataset`` that yields whole batches forever
(uniform over frames with replacement, as the original loaders). Each is picklable and opens
its own read-only store handle in the process that iterates it, so DataLoader workers are
safe; under ``torch.distributed`` each rank draws from a disjoint share of the frames and a
distinct seed.

* :class:`FrameSampler` — images for the VAE, ``(B, 3, H, W)`` float in [-1, 1]; a batch's frames
  are read with :meth:`Store.read_batch` (its chunks decoded on a small thread pool), never the
  whole dataset.
* :class:`WindowSampler` — planner windows: the current observation vector and the next
  ``H_p`` ones (end padded by repeating the last frame, with a pad mask).
* :class:`TransitionSampler` — IDM transitions ``(s_t, s_{t+1}, a_t)`` from action-labelled
  steps only, optimal and suboptimal at an exact count per batch (or per-sample Bernoulli).

Observation vectors (latent + proprio) of the selected episodes are small and are held in
memory (25 floats a step: 100 MB per million steps); images never are.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ldp_data.errors import ConfigError
from ldp_data.store import Store


def _rank_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _stream_seed(seed: int) -> np.random.Generator:
    rank, _ = _rank_world()
    info = get_worker_info()
    worker = info.id if info is not None else 0
    return np.random.default_rng([seed, rank, worker])


def _shard(items: np.ndarray) -> np.ndarray:
    """This rank's share of ``items`` (all of them outside distributed training)."""
    rank, world = _rank_world()
    if world == 1:
        return items
    share = items[rank::world]
    if len(share) == 0:
        raise ConfigError(f"rank {rank}: no data (only {len(items)} items for {world} ranks)")
    return share


@dataclass
class ObsLayout:
    """How the observation vector is built: a latent stream (flattened) then proprio keys."""

    latent_key: str | None
    proprio_keys: list[str]

    def dims(self, store: Store) -> list[tuple[str, int]]:
        out = []
        keys = ([self.latent_key] if self.latent_key else []) + list(self.proprio_keys)
        for k in keys:
            spec = store.stream_specs.get(k)
            if spec is None:
                raise ConfigError(f"{store.path}: no stream '{k}' for the observation vector")
            out.append((k, int(np.prod(spec.shape or [1]))))
        return out

    def load(self, store: Store, ep_id: int) -> np.ndarray:
        """``(T, D)`` float32 observation vectors of one episode."""
        parts = []
        data = store.read_episode(ep_id, streams=[k for k, _ in self.dims(store)])
        for k, d in self.dims(store):
            parts.append(data[k].reshape(len(data[k]), d).astype(np.float32))
        return np.concatenate(parts, axis=1)


@dataclass
class Stats:
    """Per-dimension min/max used to map data to [-1, 1] (LDP's ``minmax`` normalisation)."""

    obs_min: np.ndarray
    obs_max: np.ndarray
    action_min: np.ndarray
    action_max: np.ndarray

    def to_json(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).astype(float).tolist() for k in ("obs_min", "obs_max", "action_min", "action_max")}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Stats:
        return cls(**{k: np.asarray(v, dtype=np.float32) for k, v in d.items()})

    def norm_obs(self, x: np.ndarray) -> np.ndarray:
        return _to_unit(x, self.obs_min, self.obs_max)

    def norm_action(self, a: np.ndarray) -> np.ndarray:
        return np.clip(_to_unit(a, self.action_min, self.action_max), -1.0, 1.0)


def _to_unit(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    span = np.where(hi - lo > 1e-8, hi - lo, 1.0)
    return ((x - lo) / span * 2.0 - 1.0).astype(np.float32)


def _widen(lo: np.ndarray, hi: np.ndarray, frac: float) -> tuple[np.ndarray, np.ndarray]:
    """The original's widening: min·(1+f) if min < 0 else min·(1-f); likewise for max."""
    lo = np.where(lo < 0, lo * (1 + frac), lo * (1 - frac))
    hi = np.where(hi > 0, hi * (1 + frac), hi * (1 - frac))
    return lo, hi


def compute_stats(
    store: Store, layout: ObsLayout, obs_episodes: Sequence[int], action_episodes: Sequence[int], *,
    widen: float = 0.1, latent_bound: float | None = None, action_mode: str = "clip", latent_per_dim: bool = False,
) -> Stats:
    """Statistics from the given (training) episodes only; latent dims share one scalar bound
    (the original code), or with ``latent_per_dim`` each its own widened min/max like proprio."""
    if not obs_episodes:
        raise ConfigError("normalisation: no training episodes to compute statistics from")
    dims = layout.dims(store)
    lo = np.full(sum(d for _, d in dims), np.inf)
    hi = np.full_like(lo, -np.inf)
    for i in obs_episodes:
        x = layout.load(store, i)
        lo = np.minimum(lo, np.nanmin(x, axis=0))
        hi = np.maximum(hi, np.nanmax(x, axis=0))
    lo, hi = _widen(lo, hi, widen)
    if layout.latent_key and not latent_per_dim:
        d = dims[0][1]
        bound = latent_bound if latent_bound is not None else float(np.max(np.abs(np.r_[lo[:d], hi[:d]])))
        lo[:d], hi[:d] = -bound, bound
    a_dim = store.stream_specs["action"].shape[0]
    if action_mode == "clip":
        a_lo, a_hi = -np.ones(a_dim), np.ones(a_dim)
    else:
        a_lo, a_hi = np.full(a_dim, np.inf), np.full(a_dim, -np.inf)
        for i in action_episodes:
            d = store.read_episode(i, streams=["action"])
            a = d["action"][d["action_valid"]]
            if len(a):
                a_lo, a_hi = np.minimum(a_lo, a.min(0)), np.maximum(a_hi, a.max(0))
        if not np.isfinite(a_lo).all():
            raise ConfigError("normalisation: no valid actions in the training episodes")
    return Stats(lo.astype(np.float32), hi.astype(np.float32), a_lo.astype(np.float32), a_hi.astype(np.float32))


class _StoreSampler(IterableDataset):  # type: ignore[type-arg]
    """Holds a store path; opens a handle lazily in whichever process iterates."""

    def __init__(self, store_path: str, batch_size: int, seed: int) -> None:
        super().__init__()
        if batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
        self.store_path = str(store_path)
        self.batch_size = batch_size
        self.seed = seed
        self._store: Store | None = None
        self._pid: int | None = None

    @property
    def store(self) -> Store:
        if self._store is None or self._pid != os.getpid():
            self._store = Store.open(self.store_path)
            self._pid = os.getpid()
        return self._store

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_store"] = None
        return state


class FrameSampler(_StoreSampler):
    """Single frames of ``image_key`` from ``episodes``, for the VAE."""

    def __init__(self, store_path: str, episodes: Sequence[int], image_key: str, batch_size: int, seed: int = 0) -> None:
        super().__init__(store_path, batch_size, seed)
        self.image_key = image_key
        st = self.store
        steps = [np.arange(st.episode(i).start, st.episode(i).stop) for i in episodes]
        if not steps:
            raise ConfigError("FrameSampler: no episodes selected")
        self.steps = np.concatenate(steps)

    def __len__(self) -> int:
        return len(self.steps)

    def sample(self, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        steps = _shard(self.steps)
        pick = steps[rng.integers(0, len(steps), size=self.batch_size)]
        frames = self.store.read_batch(pick, [self.image_key])[self.image_key]  # chunks decoded on a pool
        x = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)
        return {"image": x}

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        rng = _stream_seed(self.seed)
        while True:
            yield self.sample(rng)


class _VectorEpisodes:
    """Observation vectors (and optionally actions) of a set of episodes, concatenated."""

    def __init__(self, store: Store, layout: ObsLayout, episodes: Sequence[int], stats: Stats,
                 with_actions: bool) -> None:
        obs, acts, valid, starts, lengths = [], [], [], [], []
        pos = 0
        for i in episodes:
            x = stats.norm_obs(layout.load(store, i))
            obs.append(x)
            if with_actions:
                d = store.read_episode(i, streams=["action"])
                a = np.nan_to_num(d["action"], nan=0.0)
                acts.append(stats.norm_action(a))
                valid.append(d["action_valid"])
            starts.append(pos)
            lengths.append(len(x))
            pos += len(x)
        self.obs = np.concatenate(obs) if obs else np.zeros((0, 0), np.float32)
        self.actions = np.concatenate(acts) if acts else None
        self.valid = np.concatenate(valid) if valid else None
        self.starts = np.asarray(starts, dtype=np.int64)
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.episode_ids = np.asarray(list(episodes), dtype=np.int64)


class WindowSampler(_StoreSampler):
    """Planner windows: ``obs`` (B, D) at t and ``future`` (B, H_p, D) at t+1..t+H_p, end padded by
    repeating the episode's last frame; ``pad`` (B, H_p) marks the repeated steps."""

    def __init__(self, store_path: str, episodes: Sequence[int], layout: ObsLayout, stats: Stats,
                 horizon: int, batch_size: int, seed: int = 0) -> None:
        super().__init__(store_path, batch_size, seed)
        if horizon < 2:
            raise ConfigError(f"horizon must be >= 2 (current + future), got {horizon}")
        self.horizon = horizon
        self.data = _VectorEpisodes(self.store, layout, episodes, stats, with_actions=False)
        # every frame may start a window (as the original); remember each frame's episode end
        ep_of = np.repeat(np.arange(len(self.data.starts)), self.data.lengths)
        self.frames = np.arange(len(ep_of))
        self.ends = (self.data.starts + self.data.lengths)[ep_of]
        self.frame_episode = self.data.episode_ids[ep_of]

    def sample(self, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        frames = _shard(self.frames)
        t = frames[rng.integers(0, len(frames), size=self.batch_size)]
        offs = np.arange(1, self.horizon)
        idx = t[:, None] + offs[None, :]
        last = self.ends[t][:, None] - 1
        pad = idx > last
        idx = np.minimum(idx, last)
        return {
            "obs": torch.from_numpy(self.data.obs[t]),
            "future": torch.from_numpy(self.data.obs[idx]),
            "pad_mask": torch.from_numpy(pad),
            "episode": torch.from_numpy(self.frame_episode[t]),
        }

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        rng = _stream_seed(self.seed)
        while True:
            yield self.sample(rng)


class TransitionSampler(_StoreSampler):
    """IDM transitions ``s`` (B, D), ``s_next`` (B, D), ``action`` (B, A), ``optimal`` (B,).

    Only steps whose action is valid (never an action-free or stripped episode, never a final
    observation) and whose next observation lies in the same episode are drawn. With
    ``mix='exact'`` every batch holds exactly ``round(B * optimal_fraction)`` optimal
    transitions; ``'bernoulli'`` draws each sample's pool independently (the original code).
    """

    def __init__(self, store_path: str, optimal_episodes: Sequence[int], suboptimal_episodes: Sequence[int],
                 layout: ObsLayout, stats: Stats, batch_size: int, optimal_fraction: float = 0.5,
                 mix: str = "exact", seed: int = 0) -> None:
        super().__init__(store_path, batch_size, seed)
        if mix not in ("exact", "bernoulli"):
            raise ConfigError(f"mix must be exact or bernoulli, got '{mix}'")
        if not 0 <= optimal_fraction <= 1:
            raise ConfigError(f"optimal_fraction must be in [0, 1], got {optimal_fraction}")
        self.fraction = optimal_fraction
        self.mix = mix
        self.pools = []
        for eps, name in ((optimal_episodes, "optimal"), (suboptimal_episodes, "suboptimal")):
            data = _VectorEpisodes(self.store, layout, eps, stats, with_actions=True)
            ok = np.zeros(len(data.obs), dtype=bool)
            for s, n in zip(data.starts, data.lengths, strict=True):
                ok[s : s + n - 1] = data.valid[s : s + n - 1] if data.valid is not None else False
            self.pools.append((name, data, np.flatnonzero(ok)))
        need = [(self.fraction > 0, 0), (self.fraction < 1, 1)]
        for needed, k in need:
            if needed and len(self.pools[k][2]) == 0:
                raise ConfigError(f"TransitionSampler: the {self.pools[k][0]} pool has no action-labelled transitions")

    def counts(self) -> dict[str, int]:
        return {name: len(idx) for name, _, idx in self.pools}

    def sample(self, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        b = self.batch_size
        if self.mix == "exact":
            n_opt = int(round(b * self.fraction))
        else:
            n_opt = int(rng.binomial(b, self.fraction))
        parts = []
        for (name, data, idx), n in zip(self.pools, (n_opt, b - n_opt), strict=True):
            if n == 0:
                continue
            mine = _shard(idx)
            t = mine[rng.integers(0, len(mine), size=n)]
            assert data.actions is not None
            parts.append((data.obs[t], data.obs[t + 1], data.actions[t], np.full(n, name == "optimal")))
        s, s_next, a, opt = (np.concatenate(x) for x in zip(*parts, strict=True))
        return {"s": torch.from_numpy(s), "s_next": torch.from_numpy(s_next), "action": torch.from_numpy(a),
                "optimal": torch.from_numpy(opt)}

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        rng = _stream_seed(self.seed)
        while True:
            yield self.sample(rng)


class ChunkSampler(_StoreSampler):
    """Diffusion Policy batches: ``image`` (B, 3, H, W) in [-1, 1] (absent when ``image_key`` is
    None: a state-space DP) and ``proprio`` (B, P) at t,
    ``action`` (B, horizon, A) for t..t+horizon-1, end padded by repeating the last valid action
    (``pad_mask`` marks it). Only steps with a valid action start a chunk."""

    def __init__(self, store_path: str, episodes: Sequence[int], image_key: str | None, proprio: ObsLayout,
                 stats: Stats, horizon: int, batch_size: int, seed: int = 0) -> None:
        super().__init__(store_path, batch_size, seed)
        if proprio.latent_key is not None:
            raise ConfigError("ChunkSampler: the proprio layout must not include a latent stream")
        self.image_key = image_key
        self.horizon = horizon
        self.data = _VectorEpisodes(self.store, proprio, episodes, stats, with_actions=True)
        assert self.data.valid is not None
        ep_of = np.repeat(np.arange(len(self.data.starts)), self.data.lengths)
        self.global_start = np.repeat(np.asarray([self.store.episode(int(i)).start for i in self.data.episode_ids]),
                                      self.data.lengths) + (np.arange(len(ep_of)) - self.data.starts[ep_of])
        # last valid action of each frame's episode bounds the chunk
        last_valid = np.zeros(len(self.data.starts), dtype=np.int64)
        for k, (s, n) in enumerate(zip(self.data.starts, self.data.lengths, strict=True)):
            v = np.flatnonzero(self.data.valid[s : s + n])
            last_valid[k] = s + (v[-1] if len(v) else -1)
        self.last = last_valid[ep_of]
        self.frames = np.flatnonzero(self.data.valid)
        if len(self.frames) == 0:
            raise ConfigError("ChunkSampler: the selected episodes have no valid actions")

    def sample(self, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        frames = _shard(self.frames)
        t = frames[rng.integers(0, len(frames), size=self.batch_size)]
        idx = t[:, None] + np.arange(self.horizon)[None, :]
        last = self.last[t][:, None]
        pad = idx > last
        idx = np.minimum(idx, last)
        assert self.data.actions is not None
        out = {
            "proprio": torch.from_numpy(self.data.obs[t]),
            "action": torch.from_numpy(self.data.actions[idx]),
            "pad_mask": torch.from_numpy(pad),
        }
        if self.image_key is not None:  # None: a state-space DP (the low-dim vector alone)
            images = self.store.read_batch(self.global_start[t], [self.image_key])[self.image_key]
            out["image"] = torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)
        return out

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        rng = _stream_seed(self.seed)
        while True:
            yield self.sample(rng)
