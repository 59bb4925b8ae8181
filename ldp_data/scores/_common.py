"""Shared pieces of the scorers: which streams to read, streaming moments, feature transforms."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from ldp_data.errors import ConfigError, QueryError
from ldp_data.models import EpisodeRecord
from ldp_data.store import Store

PATH_CANDIDATES = ("obs/robot0_eef_pos", "obs/ee_pose", "obs/ee_pos", "obs/eef_pos",
                   "obs/robot0_joint_pos", "obs/joint_pos", "obs/joint_positions", "obs/qpos")
GRIPPER_CANDIDATES = ("obs/robot0_gripper_qpos", "obs/gripper_qpos", "obs/gripper")
DEFAULT_RATE_HZ = 20.0

Progress = Callable[[int], None]


def path_key(store: Store, key: str | None) -> str:
    """The stream whose motion smoothness / idle look at (end-effector position, else joints)."""
    specs = store.stream_specs
    if key:
        if key not in specs:
            raise ConfigError(f"{store.path}: --key '{key}': no such stream (streams: {', '.join(store.stream_names)})")
        return key
    for cand in PATH_CANDIDATES:
        if cand in specs:
            return cand
    raise ConfigError(f"{store.path}: no end-effector or joint-position stream (looked for "
                      f"{', '.join(PATH_CANDIDATES)}); name one with --key")


def path_columns(key: str) -> slice:
    """Pose streams (ee_pose: position + orientation): only the position (first 3 values) moves
    in metres; a joint stream is used whole."""
    return slice(0, 3) if "eef" in key or "ee_" in key else slice(None)


def rate_hz(store: Store, key: str) -> float:
    for name in (key, "action"):
        spec = store.stream_specs.get(name)
        if spec is not None and spec.rate_hz:
            return float(spec.rate_hz)
    return DEFAULT_RATE_HZ


def state_keys(store: Store, embedding: str, keys: Sequence[str] | None) -> list[str]:
    """The streams that make up an episode's *state*: named ones, every latent stream
    (``embedding='latent'``) or every low-dimensional ``obs/*`` stream (``'lowdim'``)."""
    specs = store.stream_specs
    if keys:
        missing = [k for k in keys if k not in specs]
        if missing:
            raise ConfigError(f"{store.path}: --state-keys: no stream {', '.join(missing)} "
                              f"(streams: {', '.join(store.stream_names)})")
        bad = [k for k in keys if specs[k].kind == "image"]
        if bad:
            raise ConfigError(f"{store.path}: --state-keys: {', '.join(bad)} are images; use their latent streams "
                              f"(ldp-data encode) or --embedding latent")
        return list(keys)
    if embedding == "latent":
        out = [n for n, s in specs.items() if s.kind == "latent"]
        if not out:
            raise ConfigError(f"{store.path}: --embedding latent: the store has no latent streams "
                              f"(encode them first, or use --embedding lowdim)")
        return out
    if embedding != "lowdim":
        raise ConfigError(f"--embedding: expected lowdim or latent, got '{embedding}'")
    out = [n for n, s in specs.items() if n.startswith("obs/") and s.kind in ("lowdim", "scalar")]
    if not out:
        raise ConfigError(f"{store.path}: no low-dimensional obs/* streams to use as the state "
                          f"(use --embedding latent or --state-keys)")
    return out


def need_actions(store: Store, recs: list[EpisodeRecord], method: str) -> list[EpisodeRecord]:
    if "action" not in store.stream_specs:
        raise QueryError(f"{store.path}: score {method} needs actions; the store has no action stream")
    with_actions = [r for r in recs if r.has_actions]
    if not with_actions:
        raise QueryError(f"{store.path}: score {method} needs actions; none of the {len(recs)} selected episodes "
                         f"has any (action-free or stripped)")
    return with_actions


def has_stream(store: Store, rec: EpisodeRecord, key: str) -> bool:
    """The episode has ``key``: listed in its streams, or a derived stream (latents cover every
    step; their missing rows are NaN and dropped as such)."""
    spec = store.stream_specs.get(key)
    return key in rec.streams or (spec is not None and spec.derived_from is not None)


def features(data: dict[str, np.ndarray], keys: Sequence[str]) -> np.ndarray:
    """Per-step state rows: the named streams flattened and concatenated, float64."""
    parts = [np.asarray(data[k], dtype=np.float64).reshape(len(data[k]), -1) for k in keys]
    return np.concatenate(parts, axis=1)


def iter_episodes(store: Store, recs: list[EpisodeRecord], streams: Sequence[str],
                  progress: Progress | None = None) -> Iterator[tuple[EpisodeRecord, dict[str, np.ndarray]]]:
    """One episode at a time: memory is one episode, whatever the store's size."""
    for rec in recs:
        data = store.read_episode(rec.id, streams=list(streams))
        yield rec, data
        if progress:
            progress(1)


class Moments:
    """Streaming mean and covariance of rows of width ``dim``."""

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.s1 = np.zeros(dim)
        self.s2 = np.zeros((dim, dim))

    def add(self, x: np.ndarray) -> None:
        if len(x):
            self.n += len(x)
            self.s1 += x.sum(axis=0)
            self.s2 += x.T @ x

    @property
    def mean(self) -> np.ndarray:
        return self.s1 / max(self.n, 1)

    def cov(self) -> np.ndarray:
        m = self.mean
        return self.s2 / max(self.n, 1) - np.outer(m, m)


@dataclass
class Transform:
    """z-score each dimension (constant ones dropped), then optionally project on the top
    ``pca`` principal components (whitened)."""

    mean: np.ndarray
    scale: np.ndarray
    keep: np.ndarray
    proj: np.ndarray | None = None

    @classmethod
    def fit(cls, m: Moments, pca: int = 0) -> Transform:
        cov = m.cov()
        std = np.sqrt(np.clip(np.diag(cov), 0, None))
        keep = std > 1e-9 * max(float(std.max(initial=0.0)), 1e-12)
        if not keep.any():
            keep = np.ones_like(std, dtype=bool)
        scale = np.where(keep, std, 1.0)
        proj = None
        if pca and pca < int(keep.sum()):
            c = cov[np.ix_(keep, keep)] / np.outer(scale[keep], scale[keep])
            w, v = np.linalg.eigh(c)
            order = np.argsort(w)[::-1][:pca]
            proj = v[:, order] / np.sqrt(np.clip(w[order], 1e-12, None))
        return cls(mean=m.mean, scale=scale, keep=keep, proj=proj)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        z = ((x - self.mean) / self.scale)[:, self.keep]
        return z @ self.proj if self.proj is not None else z

    @property
    def dims(self) -> int:
        return int(self.proj.shape[1]) if self.proj is not None else int(self.keep.sum())


def action_rows(data: dict[str, np.ndarray], horizon: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, ok)``: per step, the next ``horizon`` actions concatenated (an action chunk), and
    whether all of them are real (valid and finite)."""
    a = np.asarray(data["action"], dtype=np.float64).reshape(len(data["action"]), -1)
    valid = np.asarray(data["action_valid"], dtype=bool) & np.isfinite(a).all(axis=1)
    if horizon <= 1:
        return a, valid
    t = len(a)
    idx = np.minimum(np.arange(t)[:, None] + np.arange(horizon)[None, :], t - 1)
    ok = valid[idx].all(axis=1) & (np.arange(t) + horizon <= t)
    return a[idx].reshape(t, -1), ok
