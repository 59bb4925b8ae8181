"""Streaming statistics over a store's episodes, for the coverage report.

Two passes over the selected episodes, each reading at most ``block_steps`` steps at a time
(one episode piece), so memory is bounded by the block plus a few numbers per episode:

1. ranges, moments and covariances (for PCA), step sizes, per-episode outlier evidence
   (largest jump, runs of identical frames, NaNs, out-of-range actions), image brightness;
2. with the bin edges fixed from pass 1 (shared with a ``--compare`` side): densities of the
   end-effector position, coverage cells, PCA projections, action histograms, steps at limits.

Everything ends up as plain numbers (:meth:`SideScan.numbers`) that the figures and the JSON use.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ldp_data.inspect import role
from ldp_data.models import EpisodeRecord
from ldp_data.recipes import IdmSelection, PlannerSelection, Recipe
from ldp_data.report.config import ReportConfig
from ldp_data.store import Store
from ldp_data.store.query import as_query

ROLES = ["expert", "action-free", "suboptimal", "play", "unknown-with-actions", "unknown-no-actions"]
ROLE_COLORS = {"expert": "#1f77b4", "action-free": "#2ca02c", "suboptimal": "#d62728", "play": "#9467bd",
               "unknown-with-actions": "#ff7f0e", "unknown-no-actions": "#7f7f7f"}
LOG_EDGES = np.logspace(-9, 3, 241)  # step-size histogram (for a robust percentile)

Progress = Callable[[str, int, int], None]  # (stage, steps done, steps total)


def _flag(v: bool | None) -> str:
    return "unknown" if v is None else ("true" if v else "false")


def _span_edges(lo: float, hi: float, bins: int) -> np.ndarray:
    if not np.isfinite(lo) or not np.isfinite(hi):
        lo, hi = 0.0, 1.0
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.02 * (hi - lo)
    return np.linspace(lo - pad, hi + pad, bins + 1)


class Moments:
    """Per-dimension min / max / mean / std per role, streamed."""

    def __init__(self, dim: int) -> None:
        r = len(ROLES)
        self.dim = dim
        self.lo = np.full((r, dim), np.inf)
        self.hi = np.full((r, dim), -np.inf)
        self.s1 = np.zeros((r, dim))
        self.s2 = np.zeros((r, dim))
        self.n = np.zeros(r, dtype=np.int64)

    def add(self, ri: int, x: np.ndarray) -> None:
        if len(x) == 0:
            return
        x = x.astype(np.float64)
        self.lo[ri] = np.minimum(self.lo[ri], x.min(axis=0))
        self.hi[ri] = np.maximum(self.hi[ri], x.max(axis=0))
        self.s1[ri] += x.sum(axis=0)
        self.s2[ri] += (x * x).sum(axis=0)
        self.n[ri] += len(x)

    def overall(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lo.min(axis=0), self.hi.max(axis=0)

    def by_role(self) -> dict[str, dict[str, Any]]:
        out = {}
        for ri, name in enumerate(ROLES):
            n = int(self.n[ri])
            if n == 0:
                continue
            mean = self.s1[ri] / n
            std = np.sqrt(np.maximum(self.s2[ri] / n - mean**2, 0.0))
            out[name] = {"steps": n, "min": self.lo[ri].tolist(), "max": self.hi[ri].tolist(),
                         "mean": mean.tolist(), "std": std.tolist()}
        return out


class Covariance:
    """Sum and outer-product sum of all rows: enough for an exact PCA after one pass."""

    def __init__(self, dim: int) -> None:
        self.s1 = np.zeros(dim)
        self.s2 = np.zeros((dim, dim))
        self.n = 0

    def add(self, x: np.ndarray) -> None:
        if len(x):
            x = x.astype(np.float64)
            self.s1 += x.sum(axis=0)
            self.s2 += x.T @ x
            self.n += len(x)

    def merge(self, other: Covariance) -> None:
        self.s1 += other.s1
        self.s2 += other.s2
        self.n += other.n

    def components(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(mean, 2×D components, explained variance ratio of each)`` or None (too little data)."""
        if self.n < 2:
            return None
        mean = self.s1 / self.n
        cov = self.s2 / self.n - np.outer(mean, mean)
        vals, vecs = np.linalg.eigh((cov + cov.T) / 2)
        order = np.argsort(vals)[::-1]
        vals = np.maximum(vals[order], 0.0)
        comps = vecs[:, order[:2]].T
        if comps.shape[0] < 2:
            comps = np.vstack([comps, np.zeros_like(comps)])
        # a fixed sign per component, so the picture does not flip between runs
        for i in range(comps.shape[0]):
            j = int(np.argmax(np.abs(comps[i])))
            if comps[i, j] < 0:
                comps[i] = -comps[i]
        total = vals.sum()
        ratio = (vals[:2] / total) if total > 0 else np.zeros(2)
        return mean, comps, np.pad(ratio, (0, 2 - len(ratio)))


def _equal_runs(same: np.ndarray, min_frames: int) -> list[tuple[int, int]]:
    """``(first frame, frames)`` of every run of >= ``min_frames`` identical consecutive frames,
    from ``same[i]`` = frame ``i + 1`` equals frame ``i``."""
    if not len(same):
        return []
    padded = np.concatenate([[False], same, [False]]).astype(np.int8)
    d = np.diff(padded)
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return [(int(a), int(b - a + 1)) for a, b in zip(starts, stops, strict=True) if b - a + 1 >= min_frames]


@dataclass
class EpisodeEvidence:
    max_jump: float = 0.0
    jump_step: int = -1
    frozen_runs: list[tuple[str, int, int]] = field(default_factory=list)  # (camera, first frame, frames)
    frozen: list[dict[str, Any]] = field(default_factory=list)  # runs confirmed in check_frozen
    nan_steps: dict[str, int] = field(default_factory=dict)
    out_of_range: int = 0
    out_of_range_max: float = 0.0


class SideScan:
    """Statistics of one side of the report: a store and a selection of its episodes."""

    def __init__(self, store: Store, recs: list[EpisodeRecord], cfg: ReportConfig, label: str, query: str) -> None:
        self.store, self.recs, self.cfg, self.label, self.query = store, recs, cfg, label, query
        specs = store.stream_specs
        self.notes: list[str] = []
        self.eef, note = cfg.resolve_key("eef", specs)
        if note:
            self.notes.append(note)
        self.obj, note = cfg.resolve_key("object", specs)
        if note:
            self.notes.append(note)
        self.joint, note = cfg.resolve_key("joint", specs)
        if note:
            self.notes.append(note)
        for key, what in ((self.eef, "eef"), (self.obj, "object")):
            if key is not None and int(np.prod(specs[key].shape or [1])) < 3:
                self.notes.append(f"{what} stream '{key}' has fewer than 3 values per step; not used")
                setattr(self, "eef" if what == "eef" else "obj", None)
        self.cameras = self._pick(cfg.image_keys, "image", cfg.max_cameras)
        self.latents = self._pick(cfg.latent_keys, "latent", cfg.max_latents)
        self.has_action = "action" in specs
        self.action_dim = int(specs["action"].shape[0]) if self.has_action else 0
        self.action_names = (specs["action"].names if self.has_action else None) or [str(i) for i in range(self.action_dim)]
        self.joint_dim = int(np.prod(specs[self.joint].shape)) if self.joint else 0
        self.joint_names = (specs[self.joint].names if self.joint else None) or [str(i) for i in range(self.joint_dim)]
        # float observation streams checked for NaN (the episode must have them)
        self.nan_streams = [n for n, s in specs.items() if (n.startswith("obs/") or n.startswith("latent/"))
                            and s.kind in ("lowdim", "scalar", "latent") and np.issubdtype(np.dtype(s.dtype), np.floating)]
        self.role_index = {r.id: ROLES.index(role(r)) for r in recs}
        # pass-1 accumulators
        self.eef_m = Moments(3)
        self.joint_m = Moments(self.joint_dim) if self.joint else None
        self.joint_cov = Covariance(self.joint_dim) if self.joint else None
        self.act_m = Moments(self.action_dim) if self.has_action else None
        self.action_free_steps = np.zeros(len(ROLES), dtype=np.int64)
        self.latent_dims = {k: int(np.prod(specs[k].shape or [1])) for k in self.latents}
        self.latent_cov = {k: Covariance(d) for k, d in self.latent_dims.items() if d <= cfg.max_pca_dims}
        for k, d in self.latent_dims.items():
            if d > cfg.max_pca_dims:
                self.notes.append(f"latent stream '{k}' has {d} values per step (> {cfg.max_pca_dims}); no projection")
        self.step_hist = np.zeros(len(LOG_EDGES) - 1, dtype=np.int64)
        self.evidence: dict[int, EpisodeEvidence] = {}
        self.obj_init: list[tuple[int, int, list[float]]] = []  # (id, role index, xyz)
        self.bright = {c: {"hist": np.zeros((len(ROLES), 64), dtype=np.int64), "s1": np.zeros(len(ROLES)),
                           "s2": np.zeros(len(ROLES)), "n": np.zeros(len(ROLES), dtype=np.int64),
                           "lo": np.full(len(ROLES), np.inf), "hi": np.full(len(ROLES), -np.inf)}
                       for c in self.cameras}
        self.frames_scanned = 0

    def _pick(self, keys: list[str] | None, kind: str, cap: int) -> list[str]:
        specs = self.store.stream_specs
        if keys is None:
            if kind == "latent":
                found = [n for n, s in specs.items() if n.startswith("latent/") or s.kind == "latent"]
            else:
                found = [n for n, s in specs.items() if s.kind == "image"]
            if len(found) > cap:
                self.notes.append(f"{len(found)} {kind} streams; showing the first {cap}")
            return found[:cap]
        out = []
        for k in keys:
            if k in specs:
                out.append(k)
            else:
                self.notes.append(f"{kind} stream '{k}' is not in the store")
        return out

    @property
    def total_steps(self) -> int:
        return sum(r.length for r in self.recs)

    # -- reading -------------------------------------------------------------------------
    def _pieces(self, streams: list[str], stage: str, progress: Progress | None, done0: int, total: int):
        """Yield ``(rec, role index, offset, data)`` for every block of every selected episode."""
        streams = [s for s in dict.fromkeys(streams) if s in self.store.stream_specs]
        done = done0
        b = self.cfg.block_steps
        for rec in self.recs:
            ri = self.role_index[rec.id]
            for a in range(0, rec.length, b):
                stop = min(rec.length, a + b)
                data = self.store.read_steps(rec.id, a, stop, streams=streams) if streams else {}
                yield rec, ri, a, data
                done += stop - a
                if progress:
                    progress(stage, done, total)

    def pass1(self, progress: Progress | None = None, done0: int = 0, total: int = 0) -> None:
        cfg = self.cfg
        pos_key = self.eef or self.joint
        streams = ([self.eef] if self.eef else []) + ([self.joint] if self.joint else []) + list(self.latents)
        streams += self.nan_streams + list(self.cameras)
        if self.has_action:
            streams.append("action")
        prev_pos: np.ndarray | None = None
        prev_frame: dict[str, np.ndarray | None] = {}
        same: dict[str, list[np.ndarray]] = {}
        limit = cfg.action_limit
        for rec, ri, a, d in self._pieces(streams, f"{self.label}: statistics", progress, done0, total):
            ev = self.evidence.setdefault(rec.id, EpisodeEvidence())
            have = set(rec.streams)
            if a == 0:
                prev_pos = None
                prev_frame = {c: None for c in self.cameras}
                same = {c: [] for c in self.cameras}
                if self.obj and self.obj in have:
                    first = self.store.read_steps(rec.id, 0, 1, streams=[self.obj])[self.obj].reshape(-1)[:3]
                    if np.all(np.isfinite(first)):
                        self.obj_init.append((rec.id, ri, first.astype(float).tolist()))
            for name in self.nan_streams:
                if name in have and name in d:
                    arr = d[name].reshape(len(d[name]), -1)
                    bad = int((~np.isfinite(arr)).any(axis=1).sum())
                    if bad:
                        ev.nan_steps[name] = ev.nan_steps.get(name, 0) + bad
            if self.eef and self.eef in have:
                x = d[self.eef].reshape(len(d[self.eef]), -1)[:, :3]
                self.eef_m.add(ri, x[np.all(np.isfinite(x), axis=1)])
            if self.joint and self.joint in have:
                x = d[self.joint].reshape(len(d[self.joint]), -1)
                x = x[np.all(np.isfinite(x), axis=1)]
                self.joint_m.add(ri, x)
                self.joint_cov.add(x)
            for k, cov in self.latent_cov.items():
                if k in have or self.store.stream_specs[k].kind == "latent":
                    x = d[k].reshape(len(d[k]), -1)
                    cov.add(x[np.all(np.isfinite(x), axis=1)])
            if pos_key and pos_key in have:
                x = d[pos_key].reshape(len(d[pos_key]), -1)[:, : 3 if pos_key == self.eef else None].astype(np.float64)
                full = x if prev_pos is None else np.concatenate([prev_pos[None], x])
                if len(full) > 1:
                    step = np.linalg.norm(np.diff(full, axis=0), axis=1)
                    ok = np.isfinite(step)
                    self.step_hist += np.histogram(np.clip(step[ok], LOG_EDGES[0], LOG_EDGES[-1]), LOG_EDGES)[0]
                    if ok.any():
                        j = int(np.argmax(np.where(ok, step, -1)))
                        if step[j] > ev.max_jump:
                            ev.max_jump = float(step[j])
                            ev.jump_step = a + j + (0 if prev_pos is not None else 1)
                prev_pos = x[-1]
            if self.has_action:
                act, valid = d["action"], d["action_valid"]
                self.action_free_steps[ri] += int((~valid).sum())
                rows = act[valid]
                self.act_m.add(ri, rows)
                if limit is not None and len(rows):
                    over = np.abs(rows) > limit + 1e-6
                    n_over = int(over.any(axis=1).sum())
                    if n_over:
                        ev.out_of_range += n_over
                        ev.out_of_range_max = max(ev.out_of_range_max, float(np.abs(rows).max()))
            for cam in self.cameras:
                if cam not in have:
                    continue
                frames = d[cam]
                flat = frames.reshape(len(frames), -1)
                if prev_frame[cam] is not None:
                    same[cam].append(np.array([np.array_equal(prev_frame[cam], flat[0])]))
                same[cam].append(np.all(flat[1:] == flat[:-1], axis=1))
                prev_frame[cam] = flat[-1].copy()
                if a + len(frames) >= rec.length:  # the episode's last piece
                    for first, n in _equal_runs(np.concatenate(same[cam]), cfg.frozen_steps):
                        ev.frozen_runs.append((cam, first, n))
                sub = frames[:: cfg.image_every].astype(np.float32)
                if sub.shape[-1] >= 3:
                    lum = (0.299 * sub[..., 0] + 0.587 * sub[..., 1] + 0.114 * sub[..., 2]).mean(axis=(1, 2))
                else:
                    lum = sub.mean(axis=(1, 2, 3))
                b = self.bright[cam]
                b["hist"][ri] += np.histogram(lum, bins=64, range=(0, 256))[0]
                b["s1"][ri] += lum.sum()
                b["s2"][ri] += (lum.astype(np.float64) ** 2).sum()
                b["n"][ri] += len(lum)
                b["lo"][ri] = min(b["lo"][ri], float(lum.min()))
                b["hi"][ri] = max(b["hi"][ri], float(lum.max()))
                self.frames_scanned += len(lum)

    def check_frozen(self) -> None:
        """Keep the runs of identical frames during which the robot moved (a stalled camera),
        not those where the scene was still (a robot at rest renders the same picture): the
        position stream must move by more than ``frozen_motion`` of its span over the *episode*
        during the run (the store-wide span measures how far apart episodes start, not how far a
        robot moves in one). Without a position stream every long run counts."""
        pos_key = self.eef or self.joint
        for rec in self.recs:
            ev = self.evidence.get(rec.id)
            if ev is None:
                continue
            ev.frozen = []
            if not ev.frozen_runs:
                continue
            if pos_key is None or pos_key not in rec.streams:
                for cam, first, n in ev.frozen_runs:
                    ev.frozen.append({"stream": cam, "first": first, "frames": n, "moved": None})
                continue
            x = self.store.read_episode(rec.id, streams=[pos_key])[pos_key].reshape(rec.length, -1)
            x = (x[:, :3] if pos_key == self.eef else x).astype(np.float64)
            span = float(np.linalg.norm(np.nanmax(x, axis=0) - np.nanmin(x, axis=0))) if np.isfinite(x).any() else 0.0
            for cam, first, n in ev.frozen_runs:
                run = x[first : first + n]
                moved = float(np.nanmax(np.linalg.norm(run - run[0], axis=1))) if np.isfinite(run).any() else 0.0
                if span > 0 and moved > self.cfg.frozen_motion * span:
                    ev.frozen.append({"stream": cam, "first": first, "frames": n, "moved": moved})

    # -- pass 2 --------------------------------------------------------------------------
    def pass2(self, edges: dict[str, Any], progress: Progress | None = None, done0: int = 0, total: int = 0) -> None:
        cfg = self.cfg
        r = len(ROLES)
        bins = cfg.bins
        self.edges = edges
        self.eef_xy = np.zeros((r, bins, bins), dtype=np.int64)
        self.eef_xz = np.zeros((r, bins, bins), dtype=np.int64)
        self.cells = np.zeros((r, cfg.cells, cfg.cells, cfg.cells), dtype=np.int64)
        self.joint_pca = np.zeros((r, bins, bins), dtype=np.int64)
        self.latent_pca = {k: np.zeros((r, bins, bins), dtype=np.int64) for k in edges.get("latent_pca", {})}
        self.act_hist = np.zeros((r, self.action_dim, bins), dtype=np.int64) if self.has_action else None
        self.at_limit = np.zeros((r, self.action_dim), dtype=np.int64) if self.has_action else None
        streams = ([self.eef] if self.eef and "eef" in edges else []) + ([self.joint] if "joint_pca" in edges else [])
        streams += list(self.latent_pca)
        if self.has_action and "action" in edges:
            streams.append("action")
        if not streams:
            return
        ex, ey, ez = (edges["eef"] if "eef" in edges else (None, None, None))
        for rec, ri, _a, d in self._pieces(streams, f"{self.label}: densities", progress, done0, total):
            have = set(rec.streams)
            if ex is not None and self.eef in have:
                x = d[self.eef].reshape(len(d[self.eef]), -1)[:, :3].astype(np.float64)
                x = x[np.all(np.isfinite(x), axis=1)]
                self.eef_xy[ri] += np.histogram2d(x[:, 0], x[:, 1], bins=(ex, ey))[0].astype(np.int64)
                self.eef_xz[ri] += np.histogram2d(x[:, 0], x[:, 2], bins=(ex, ez))[0].astype(np.int64)
                ce = edges["cells"]
                idx = [np.clip(np.searchsorted(ce[i], x[:, i], side="right") - 1, 0, cfg.cells - 1) for i in range(3)]
                np.add.at(self.cells[ri], tuple(idx), 1)
            if "joint_pca" in edges and self.joint in have:
                self._project(d[self.joint], edges["joint_pca"], self.joint_pca[ri])
            for k in self.latent_pca:
                self._project(d[k], edges["latent_pca"][k], self.latent_pca[k][ri])
            if self.has_action and "action" in edges:
                rows = d["action"][d["action_valid"]].astype(np.float64)
                if len(rows):
                    for j in range(self.action_dim):
                        self.act_hist[ri, j] += np.histogram(rows[:, j], edges["action"][j])[0]
                    lo, hi = edges["action_limits"]
                    lo, hi = np.asarray(lo), np.asarray(hi)
                    tol = 1e-4 * np.maximum(hi - lo, 1e-9)
                    self.at_limit[ri] += ((rows <= lo + tol) | (rows >= hi - tol)).sum(axis=0)

    @staticmethod
    def _project(x: np.ndarray, e: dict[str, Any], out: np.ndarray) -> None:
        x = x.reshape(len(x), -1).astype(np.float64)
        x = x[np.all(np.isfinite(x), axis=1)]
        if not len(x):
            return
        p = (x - e["mean"]) @ e["components"].T
        out += np.histogram2d(p[:, 0], p[:, 1], bins=(e["x"], e["y"]))[0].astype(np.int64)

    # -- numbers -------------------------------------------------------------------------
    def step_percentile(self, q: float) -> float:
        total = self.step_hist.sum()
        if total == 0:
            return 0.0
        c = np.cumsum(self.step_hist)
        i = int(np.searchsorted(c, q * total))
        return float(LOG_EDGES[min(i + 1, len(LOG_EDGES) - 1)])

    def outliers(self) -> list[dict[str, Any]]:
        cfg = self.cfg
        out: list[dict[str, Any]] = []
        lengths = np.array([r.length for r in self.recs], dtype=np.float64)
        med = float(np.median(lengths)) if len(lengths) else 0.0
        mad = float(np.median(np.abs(lengths - med))) if len(lengths) else 0.0
        p99 = self.step_percentile(0.99)
        jump_thr = cfg.jump_factor * p99
        pos_key = self.eef or self.joint
        for rec in self.recs:
            ev = self.evidence.get(rec.id, EpisodeEvidence())
            rl = role(rec)
            base = {"id": rec.id, "role": rl, "source": rec.source_kind, "key": rec.source_key}
            if rec.length < 2:
                out.append({**base, "kind": "length", "reason": f"only {rec.length} step(s)"})
            elif mad > 0 and abs(rec.length - med) > cfg.length_z * 1.4826 * mad:
                out.append({**base, "kind": "length",
                            "reason": f"length {rec.length} vs median {med:g} (MAD {mad:g})"})
            elif mad == 0 and len(lengths) >= 3 and abs(rec.length - med) > 0.5 * med:
                out.append({**base, "kind": "length", "reason": f"length {rec.length}; every other is about {med:g}"})
            if jump_thr > 0 and ev.max_jump > jump_thr:
                out.append({**base, "kind": "jump",
                            "reason": f"{pos_key} moves {ev.max_jump:.4g} in one step at step {ev.jump_step} "
                                      f"(> {cfg.jump_factor:g} × the 99th-percentile step {p99:.3g})"})
            for fz in ev.frozen:
                why = (f" while {pos_key} moved {fz['moved']:.3g}" if fz["moved"] is not None
                       else " (no position stream to tell a still scene from a stalled camera)")
                out.append({**base, "kind": "frozen",
                            "reason": f"{fz['stream']}: {fz['frames']} identical frames from step {fz['first']}{why}"})
            for name, n in sorted(ev.nan_steps.items()):
                out.append({**base, "kind": "nan", "reason": f"{name}: {n} step(s) with NaN/inf"})
            if ev.out_of_range:
                out.append({**base, "kind": "action-range",
                            "reason": f"{ev.out_of_range} action row(s) outside [-{cfg.action_limit:g}, "
                                      f"{cfg.action_limit:g}] (max |a| {ev.out_of_range_max:.4g})"})
        return out

    def composition(self) -> dict[str, Any]:
        groups: dict[tuple, list[int]] = defaultdict(lambda: [0, 0])
        by_role: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        by_split: dict[tuple, list[int]] = defaultdict(lambda: [0, 0])
        by_tag: dict[tuple, list[int]] = defaultdict(lambda: [0, 0])
        for r in self.recs:
            rl = role(r)
            for d, k in ((groups, (r.source_kind, _flag(r.optimal), _flag(r.has_actions), rl)), (by_role, rl)):
                d[k][0] += 1
                d[k][1] += r.length
            for name, part in sorted(r.splits.items()):
                by_split[(name, part, rl)][0] += 1
                by_split[(name, part, rl)][1] += r.length
            for t in r.tags:
                by_tag[(t, rl)][0] += 1
                by_tag[(t, rl)][1] += r.length
        return {
            "episodes": len(self.recs), "frames": self.total_steps,
            "by_role": {k: {"episodes": v[0], "frames": v[1]} for k, v in sorted(by_role.items(), key=lambda kv: ROLES.index(kv[0]))},
            "by_source_flags": [{"source": k[0], "optimal": k[1], "has_actions": k[2], "role": k[3],
                                 "episodes": v[0], "frames": v[1]} for k, v in sorted(groups.items())],
            "by_split": [{"split": k[0], "part": k[1], "role": k[2], "episodes": v[0], "frames": v[1]}
                         for k, v in sorted(by_split.items())],
            "by_tag": [{"tag": k[0], "role": k[1], "episodes": v[0], "frames": v[1]} for k, v in sorted(by_tag.items())],
            "recipe_roles": self.recipe_roles(),
        }

    def recipe_roles(self) -> dict[str, dict[str, dict[str, int]]]:
        """What the default recipe's VAE / planner / IDM would receive, per split (and unsplit)."""
        val_parts = Recipe.model_fields["val_parts"].default_factory()  # type: ignore[misc]
        planner_q = as_query(PlannerSelection().where)
        idm_q = as_query(IdmSelection().where)
        split_names = sorted({n for r in self.recs for n in r.splits})
        out: dict[str, dict[str, dict[str, int]]] = {}
        for name in [None, *split_names]:
            if name is None:
                pool, val = self.recs, []
            else:
                pool = [r for r in self.recs if name in r.splits and r.splits[name] not in val_parts]
                val = [r for r in self.recs if r.splits.get(name) in val_parts]
            planner = planner_q.filter(pool)
            idm = [r for r in idm_q.filter(pool) if r.has_actions]
            parts = {"vae": pool, "planner": planner, "idm_optimal": [r for r in idm if r.optimal is True],
                     "idm_suboptimal": [r for r in idm if r.optimal is not True], "val": val}
            out["(no split)" if name is None else name] = {
                k: {"episodes": len(v), "frames": sum(r.length for r in v)} for k, v in parts.items()}
        return out

    def episodes_numbers(self) -> dict[str, Any]:
        lengths: dict[str, list[int]] = defaultdict(list)
        for r in self.recs:
            lengths[role(r)].append(r.length)
        success: dict[str, Counter[str]] = defaultdict(Counter)
        for r in self.recs:
            success[r.source_kind][_flag(r.success)] += 1
        by_source = {}
        for src, c in sorted(success.items()):
            known = c["true"] + c["false"]
            by_source[src] = {"true": c["true"], "false": c["false"], "unknown": c["unknown"],
                              "rate": (c["true"] / known) if known else None}
        return {
            "lengths_by_role": {k: {"episodes": len(v), "min": int(min(v)), "median": float(np.median(v)),
                                    "mean": float(np.mean(v)), "max": int(max(v)), "values": sorted(v)}
                                for k, v in sorted(lengths.items(), key=lambda kv: ROLES.index(kv[0]))},
            "success_by_source": by_source,
            "step_p99": self.step_percentile(0.99),
        }

    def coverage_cells(self) -> dict[str, Any] | None:
        if not hasattr(self, "cells") or "cells" not in self.edges:
            return None
        ce = self.edges["cells"]
        rows = []
        counts = {"occupied": 0, "only_suboptimal": 0, "only_action_free": 0, "without_expert": 0}
        per_role_cells = Counter()
        n = self.cfg.cells
        for i in range(n):
            for j in range(n):
                for k in range(n):
                    steps = {ROLES[ri]: int(self.cells[ri, i, j, k]) for ri in range(len(ROLES)) if self.cells[ri, i, j, k]}
                    if not steps:
                        continue
                    roles = [x for x in ROLES if x in steps]
                    per_role_cells.update(roles)
                    flag = ""
                    if roles == ["suboptimal"]:
                        flag = "only suboptimal"
                        counts["only_suboptimal"] += 1
                    elif roles == ["action-free"]:
                        flag = "only action-free"
                        counts["only_action_free"] += 1
                    if "expert" not in roles:
                        counts["without_expert"] += 1
                        flag = flag or "no expert"
                    counts["occupied"] += 1
                    rows.append({"cell": [i, j, k],
                                 "x": [float(ce[0][i]), float(ce[0][i + 1])],
                                 "y": [float(ce[1][j]), float(ce[1][j + 1])],
                                 "z": [float(ce[2][k]), float(ce[2][k + 1])],
                                 "steps": steps, "roles": roles, "flag": flag})
        return {"key": self.eef, "cells_per_axis": n, "total_cells": n**3, **counts,
                "edges": [np.asarray(e).tolist() for e in ce],
                "cells_by_role": dict(sorted(per_role_cells.items(), key=lambda kv: ROLES.index(kv[0]))),
                "cells": rows}

    def numbers(self) -> dict[str, Any]:
        nums: dict[str, Any] = {"label": self.label, "store": self.store.path, "query": self.query,
                                "composition": self.composition(), "notes": list(self.notes)}
        cov: dict[str, Any] = {"eef_key": self.eef, "object_key": self.obj, "joint_key": self.joint}
        if self.eef:
            cov["eef_by_role"] = self.eef_m.by_role()
            cov["cells"] = self.coverage_cells()
        if self.obj:
            cov["object_init"] = [{"id": i, "role": ROLES[ri], "xyz": xyz} for i, ri, xyz in self.obj_init]
        if self.joint:
            cov["joint_names"] = self.joint_names
            cov["joint_by_role"] = self.joint_m.by_role()
            e = self.edges.get("joint_pca") if hasattr(self, "edges") else None
            if e:
                cov["joint_pca_explained"] = e["explained"].tolist()
        nums["coverage"] = cov
        if self.has_action:
            act = {"names": self.action_names, "by_role": self.act_m.by_role(),
                   "action_free_steps": {ROLES[i]: int(n) for i, n in enumerate(self.action_free_steps) if n},
                   "valid_steps": int(self.act_m.n.sum())}
            if hasattr(self, "at_limit") and self.at_limit is not None and "action_limits" in self.edges:
                lo, hi = self.edges["action_limits"]
                act["limits"] = {"min": list(lo), "max": list(hi), "from": self.edges["action_limits_from"]}
                act["at_limit_fraction"] = {ROLES[ri]: (self.at_limit[ri] / self.act_m.n[ri]).tolist()
                                            for ri in range(len(ROLES)) if self.act_m.n[ri]}
            nums["actions"] = act
        else:
            nums["actions"] = None
        nums["episodes"] = self.episodes_numbers()
        nums["outliers"] = self.outliers()
        images = {}
        for cam, b in self.bright.items():
            per = {}
            for ri, name in enumerate(ROLES):
                n = int(b["n"][ri])
                if n:
                    mean = b["s1"][ri] / n
                    per[name] = {"frames": n, "mean": float(mean),
                                 "std": float(np.sqrt(max(b["s2"][ri] / n - mean**2, 0.0))),
                                 "min": float(b["lo"][ri]), "max": float(b["hi"][ri])}
            images[cam] = {"brightness_by_role": per}
        nums["images"] = images
        nums["latents"] = {k: {"dim": self.latent_dims[k],
                               "explained": self.edges["latent_pca"][k]["explained"].tolist()
                               if hasattr(self, "edges") and k in self.edges.get("latent_pca", {}) else None}
                           for k in self.latents}
        return nums


def shared_edges(sides: list[SideScan]) -> dict[str, Any]:
    """Bin edges from pass 1, common to every side (so compared figures share their axes)."""
    cfg = sides[0].cfg
    bins = cfg.bins
    edges: dict[str, Any] = {}
    eef_sides = [s for s in sides if s.eef and s.eef_m.n.sum()]
    if eef_sides:
        lo = np.min([s.eef_m.overall()[0] for s in eef_sides], axis=0)
        hi = np.max([s.eef_m.overall()[1] for s in eef_sides], axis=0)
        edges["eef"] = tuple(_span_edges(lo[i], hi[i], bins) for i in range(3))
        edges["cells"] = tuple(_span_edges(lo[i], hi[i], cfg.cells) for i in range(3))
    joint_sides = [s for s in sides if s.joint_cov is not None and s.joint_cov.n > 1]
    if joint_sides and len({s.joint_dim for s in joint_sides}) == 1:
        cov = Covariance(joint_sides[0].joint_dim)
        for s in joint_sides:
            cov.merge(s.joint_cov)
        e = _pca_edges(cov, bins)
        if e:
            edges["joint_pca"] = e
    edges["latent_pca"] = {}
    for k in sides[0].latent_cov:
        have = [s for s in sides if k in s.latent_cov and s.latent_cov[k].n > 1]
        if have and len({s.latent_dims[k] for s in have}) == 1:
            cov = Covariance(have[0].latent_dims[k])
            for s in have:
                cov.merge(s.latent_cov[k])
            e = _pca_edges(cov, bins)
            if e:
                edges["latent_pca"][k] = e
    act_sides = [s for s in sides if s.has_action and s.act_m.n.sum()]
    if act_sides and len({s.action_dim for s in act_sides}) == 1:
        lo = np.min([s.act_m.overall()[0] for s in act_sides], axis=0)
        hi = np.max([s.act_m.overall()[1] for s in act_sides], axis=0)
        if cfg.action_limit is not None:
            lim = cfg.action_limit
            lo_e, hi_e = np.minimum(lo, -lim), np.maximum(hi, lim)
            edges["action_limits"] = ([-lim] * len(lo), [lim] * len(lo))
            edges["action_limits_from"] = "configured"
        else:
            lo_e, hi_e = lo, hi
            edges["action_limits"] = (lo.tolist(), hi.tolist())
            edges["action_limits_from"] = "observed range"
        edges["action"] = [np.linspace(lo_e[j], hi_e[j] + (1e-9 if hi_e[j] == lo_e[j] else 0), bins + 1)
                           for j in range(len(lo))]
    return edges


def _pca_edges(cov: Covariance, bins: int) -> dict[str, Any] | None:
    comp = cov.components()
    if comp is None:
        return None
    mean, comps, ratio = comp
    # the projected range is bounded by the data's spread: ±4 std along each component
    c = cov.s2 / cov.n - np.outer(mean, mean)
    sd = [float(np.sqrt(max(comps[i] @ c @ comps[i], 1e-12))) for i in range(2)]
    return {"mean": mean, "components": comps, "explained": ratio,
            "x": np.linspace(-4 * sd[0], 4 * sd[0], bins + 1), "y": np.linspace(-4 * sd[1], 4 * sd[1], bins + 1)}
