"""Send episodes to the Rerun viewer (``rerun-sdk``): cameras, the end-effector path in 3-D,
joints and actions over time.

Entities, per episode ``N`` (the ``step`` timeline counts that episode's steps from 0)::

    episode/N/camera/<stream>   Image, one per step
    episode/N/eef/path          LineStrips3D, static: the whole path
    episode/N/eef/position      Points3D, one per step
    episode/N/joints            Scalars (one series per joint), one row per step
    episode/N/action            Scalars, one row per step (absent when the episode has no actions)
    episode/N/info              TextDocument, static: flags, tags, quality, splits, source

Episodes are read one at a time, images in blocks: memory stays bounded by one episode's
low-dim data and one block of frames.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ldp_data.errors import require
from ldp_data.report.config import ReportConfig
from ldp_data.store import Store

IMAGE_BLOCK = 64


@dataclass
class RerunSummary:
    episodes: int
    matched: int
    skipped: list[int] = field(default_factory=list)  # matched but past --limit
    entities: dict[str, int] = field(default_factory=dict)  # entity path -> rows logged
    eef_key: str | None = None
    joint_key: str | None = None
    saved_to: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "matched": self.matched, "skipped": len(self.skipped),
                "eef_key": self.eef_key, "joint_key": self.joint_key, "saved_to": self.saved_to,
                "entities": len(self.entities), "rows": sum(self.entities.values())}


def send_to_rerun(store: Store, where: str | None = None, *, save: str | Path | None = None, spawn: bool = True,
                  limit: int = 50, eef_key: str = "auto", joint_key: str = "auto",
                  on_episode: Callable[[int], None] | None = None) -> RerunSummary:
    """Log the episodes ``where`` selects (the first ``limit``) to a new recording: saved to
    ``save`` (an .rrd file) when given, else to a spawned viewer."""
    rr: Any = require("rerun", "rerun")
    recs = store.episodes(where)
    chosen, rest = recs[:limit], recs[limit:]
    cfg = ReportConfig(eef_key=eef_key, joint_key=joint_key)
    specs = store.stream_specs
    eef, _ = cfg.resolve_key("eef", specs)
    joint, _ = cfg.resolve_key("joint", specs)
    summary = RerunSummary(episodes=len(chosen), matched=len(recs), skipped=[r.id for r in rest],
                           eef_key=eef, joint_key=joint, saved_to=str(save) if save else None)
    rec_stream = rr.RecordingStream("ldp-data", recording_id=f"ldp-data:{Path(store.path).name}")
    if save is not None:
        rec_stream.save(str(save))
    elif spawn:
        rec_stream.spawn()

    def count(path: str, n: int) -> None:
        summary.entities[path] = summary.entities.get(path, 0) + n

    for rec in chosen:
        base = f"episode/{rec.id}"
        steps = np.arange(rec.length)
        info = {"id": rec.id, "source": f"{rec.source_kind} {rec.source_uri} {rec.source_key}", "task": rec.task,
                "length": rec.length, "optimal": rec.optimal, "success": rec.success,
                "has_actions": rec.has_actions, "actions_stripped": rec.actions_stripped,
                "quality": rec.quality, "tags": rec.tags, "splits": rec.splits}
        rec_stream.log(f"{base}/info", rr.TextDocument(json.dumps(info, indent=1), media_type="text/markdown"),
                       static=True)
        count(f"{base}/info", 1)
        cams = [s for s in rec.streams if s in specs and specs[s].kind == "image"]
        for cam in cams:
            path = f"{base}/camera/{cam}"
            for lo in range(0, rec.length, IMAGE_BLOCK):
                hi = min(rec.length, lo + IMAGE_BLOCK)
                frames = store.read_steps(rec.id, lo, hi, [cam])[cam]
                for i, frame in enumerate(frames):
                    rec_stream.set_time("step", sequence=lo + i)
                    rec_stream.log(path, rr.Image(np.ascontiguousarray(frame)))
                count(path, hi - lo)
        want = [k for k in (eef, joint) if k and k in rec.streams]
        has_act = rec.has_actions
        data = store.read_episode(rec.id, want + (["action"] if has_act and "action" in specs else []))
        idx = [rr.TimeColumn("step", sequence=steps)]
        if eef and eef in data:
            pos = np.asarray(data[eef], dtype=np.float64).reshape(rec.length, -1)[:, :3]
            ok = np.isfinite(pos).all(axis=1)
            rec_stream.log(f"{base}/eef/path", rr.LineStrips3D([pos[ok]]), static=True)
            count(f"{base}/eef/path", 1)
            rec_stream.send_columns(f"{base}/eef/position", indexes=idx,
                                    columns=rr.Points3D.columns(positions=pos))
            count(f"{base}/eef/position", rec.length)
        for key, path in ((joint, f"{base}/joints"), ("action", f"{base}/action")):
            if key and key in data:
                vals = np.asarray(data[key], dtype=np.float64).reshape(rec.length, -1)
                rec_stream.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=vals))
                names = specs[key].names
                if names and len(names) == vals.shape[1]:
                    rec_stream.log(path, rr.SeriesLines(names=names), static=True)
                count(path, rec.length)
        if on_episode:
            on_episode(rec.id)
    rec_stream.flush()
    if save is not None:
        rec_stream.disconnect()
    return summary


def read_rrd_counts(path: str | Path) -> tuple[dict[str, int], dict[str, int]]:
    """``(temporal, static)`` rows per entity in an .rrd file, read with Rerun's own reader."""
    rr_chunk: Any = require("rerun.chunk", "rerun")
    temporal: dict[str, int] = {}
    static: dict[str, int] = {}
    for chunk in rr_chunk.RrdReader(str(path)).stream():
        if chunk.entity_path.startswith("/__"):
            continue
        d = static if chunk.is_static else temporal
        d[chunk.entity_path] = d.get(chunk.entity_path, 0) + chunk.num_rows
    return temporal, static
