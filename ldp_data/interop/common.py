"""What every export shares: episode selection (query + split), the action policy, the feature
check, and writing into a temporary folder that replaces the output only when complete."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ldp_data.errors import ConfigError, QueryError, StoreFormatError
from ldp_data.models import EpisodeRecord, StreamSpec
from ldp_data.store import Store
from ldp_data.store.query import Query

FORMAT_VERSION = 1
"""Version of the ldp-data metadata written beside each export (sidecars, attributes)."""

TRISTATE_CODE = {True: 1, False: 0, None: -1}
CODE_TRISTATE = {1: True, 0: False, -1: None}

OPTIONAL_STREAMS = ("action",)
"""Streams an episode may lack without making the selection's features mismatch: an
action-free episode has no ``action`` stream (the store reads NaN rows and a false mask)."""


@dataclass
class ExportSelection:
    """The episodes an export writes and the streams they all share."""

    records: list[EpisodeRecord]
    streams: list[str]  # every exported stream (store names), sorted; "action" included if any
    specs: dict[str, StreamSpec]
    dropped_action_free: list[int] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return sum(r.length for r in self.records)


@dataclass
class ExportResult:
    """What an export wrote (the CLI prints it; ``--json`` gives :meth:`as_dict`)."""

    format: str
    out: str
    episodes: int
    frames: int
    streams: list[str]
    dropped_action_free: int = 0
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = {
            "format": self.format, "out": self.out, "episodes": self.episodes, "frames": self.frames,
            "streams": self.streams, "dropped_action_free": self.dropped_action_free,
            "seconds": round(self.seconds, 3),
            "frames_per_s": round(self.frames / self.seconds, 1) if self.seconds > 0 else None,
        }
        d.update(self.extra)
        return d


def parse_split(text: str | None) -> str | None:
    """``'NAME=PART'`` → the query clause ``split:NAME=PART`` (``None`` → no clause)."""
    if text is None or text == "":
        return None
    name, eq, part = text.partition("=")
    name, part = name.strip(), part.strip()
    if not eq or not name or not part or any(c in name + part for c in " :,"):
        raise ConfigError(f"--split: expected NAME=PART (e.g. default=train), got '{text}'")
    return f"split:{name}={part}"


def select_for_export(
    store: Store,
    where: str | None = None,
    split: str | None = None,
    *,
    fmt: str,
    requires_actions: bool,
    drop_action_free: bool = False,
    skip_streams: tuple[str, ...] = (),
) -> ExportSelection:
    """Pick the episodes ``where`` and ``split`` select, apply the action policy of the format,
    and check that they all have the same streams."""
    clauses = [c for c in ((where or "").strip(), parse_split(split)) if c]
    query = Query.parse(" and ".join(clauses))
    records = store.episodes(query)
    text = query.text or "(all)"
    if not records:
        raise QueryError(f"{store.path}: the selection '{text}' matches no episodes (store has {store.n_episodes})")
    dropped: list[int] = []
    action_free = [r for r in records if not r.has_actions]
    if action_free and requires_actions:
        if not drop_action_free:
            ids = ", ".join(str(r.id) for r in action_free[:5]) + (", ..." if len(action_free) > 5 else "")
            raise ConfigError(
                f"{store.path}: {len(action_free)} of {len(records)} selected episodes have no actions "
                f"(ids {ids}); {fmt} needs actions in every episode — add --drop-action-free or "
                f"--where has_actions=true"
            )
        dropped = [r.id for r in action_free]
        records = [r for r in records if r.has_actions]
        if not records:
            raise QueryError(f"{store.path}: every one of the {len(action_free)} selected episodes is action-free; "
                             f"nothing left to export to {fmt}")
    skip = set(skip_streams) | {"action_valid"}
    first = records[0]
    base = {s for s in first.streams if s not in skip and s not in OPTIONAL_STREAMS}
    for rec in records[1:]:
        have = {s for s in rec.streams if s not in skip and s not in OPTIONAL_STREAMS}
        if have != base:
            missing = sorted(base - have)
            extra = sorted(have - base)
            parts = ([f"lacks {', '.join(missing)}"] if missing else []) + ([f"has extra {', '.join(extra)}"] if extra else [])
            raise StoreFormatError(
                f"{store.path}: episode {rec.id}: streams differ from episode {first.id}: {'; '.join(parts)} — "
                f"{fmt} needs the same features in every episode; narrow the selection with --where"
            )
    streams = sorted(base)
    if "action" in store.stream_specs and any("action" in r.streams for r in records):
        streams = sorted(base | {"action"})
    specs = store.stream_specs
    return ExportSelection(records=records, streams=streams, specs={s: specs[s] for s in streams},
                           dropped_action_free=dropped)


@contextlib.contextmanager
def output_dir(out: str | Path, *, overwrite: bool, store_path: str | Path | None = None) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``out``; on success it replaces ``out``.

    ``out`` that exists is refused unless ``overwrite``; on error the temporary folder is
    removed and ``out`` is untouched.
    """
    out = Path(out)
    if store_path is not None and "://" not in str(store_path):
        sp = Path(store_path).resolve()
        o = out.resolve()
        if o == sp or sp in o.parents or o in sp.parents:
            raise ConfigError(f"{out}: the output folder must not be the store, inside it, or contain it ({store_path})")
    if out.exists() and not overwrite:
        raise ConfigError(f"{out}: exists; choose another output folder or pass --overwrite")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder; refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(out)


def episode_meta(store: Store, rec: EpisodeRecord) -> dict[str, Any]:
    """Everything about one episode that its streams do not carry: what an import needs to
    rebuild the same :class:`~ldp_data.episode.Episode` (JSON-able)."""
    return {
        "id": rec.id,
        "length": rec.length,
        "source_kind": rec.source_kind,
        "source_uri": rec.source_uri,
        "source_key": rec.source_key,
        "content_hash": rec.content_hash,
        "task": rec.task,
        "optimal": rec.optimal,
        "success": rec.success,
        "has_actions": rec.has_actions,
        "actions_stripped": rec.actions_stripped,
        "terminal_obs": rec.terminal_obs,
        "quality": rec.quality,
        "tags": list(rec.tags),
        "splits": dict(rec.splits),
        "streams": list(rec.streams),
        "attrs": store.episode_attrs(rec.id),
        "report": store.episode_report(rec.id),
    }


def read_export_steps(store: Store, rec: EpisodeRecord, streams: list[str]) -> dict[str, np.ndarray]:
    """One episode's exported streams; ``action`` (NaN rows where invalid) with ``action_valid``.

    Stripped actions are not exported: what leaves the store is what a reader sees."""
    data = store.read_episode(rec.id, streams=streams)
    if "action" not in streams:
        data.pop("action_valid", None)
    return data


@dataclass
class TrainRows:
    """One episode's rows as a trainer format gets them (see :func:`train_rows`)."""

    kept: int  # rows that go into the trainer's frame table
    action: np.ndarray  # (kept, A) float32, finite everywhere
    valid: np.ndarray  # (kept,) bool: the action row is real (False: held from a neighbour)

    @property
    def held(self) -> int:
        return int((~self.valid).sum())


def train_rows(rec: EpisodeRecord, data: dict[str, np.ndarray], *, where: str = "") -> TrainRows:
    """The rows of one episode that a trainer may sample, with an action that is never NaN.

    * A final observation (``terminal_obs`` and no action on the last row) is **left out**: a
      trainer samples every row it has as a (observation, action) pair, and that row has no
      action. Windows that reach past the end are the trainer's own padding (LeRobot clamps and
      sets ``action_is_pad``; Diffusion Policy's sampler repeats the edge row; robomimic pads
      with the edge row).
    * Any other row without an action (a teleop dropout) is kept and **holds** the nearest
      earlier valid action (the first valid one before any), with ``valid`` False.
    """
    n = rec.length
    a = data["action"]
    valid = data.get("action_valid")
    if valid is None:
        valid = np.isfinite(a.reshape(n, -1)).all(axis=1)
    kept = n - 1 if (rec.terminal_obs and n > 0 and not bool(valid[-1])) else n
    v = np.asarray(valid[:kept], dtype=bool)
    if not v.any():
        raise StoreFormatError(f"{where or 'store'}: episode {rec.id}: no step with an action to export")
    idx = np.where(v, np.arange(kept), -1)
    np.maximum.accumulate(idx, out=idx)  # last valid row at or before each row
    idx[idx < 0] = int(np.flatnonzero(v)[0])
    act = np.ascontiguousarray(a[:kept][idx], dtype=np.float32)
    return TrainRows(kept=kept, action=act, valid=v.copy())


def dumps(obj: Any) -> str:
    return json.dumps(obj, default=str, sort_keys=True)


def tri(code: Any) -> bool | None:
    """Decode a tristate from ``1/0/-1``, a bool, ``None`` or ``'true'/'false'/'unknown'``."""
    if code is None:
        return None
    if isinstance(code, (bool, np.bool_)):
        return bool(code)
    if isinstance(code, str):
        return {"true": True, "false": False}.get(code.lower())
    return CODE_TRISTATE.get(int(code))


def ingest_with_splits(
    store: Store,
    factories: list[Any],
    splits_of: dict[int, dict[str, str]],
    *,
    command: str,
    args: dict[str, Any],
    on_total: Any = None,
    on_episode: Any = None,
) -> dict[str, Any]:
    """Run :func:`~ldp_data.sources.base.ingest_sources`, then give every added episode the
    splits its source recorded (``splits_of`` maps ``id(episode)`` → splits, filled by the
    source as it yields). One provenance record covers both; any error rolls the store back."""
    from ldp_data.sources.base import ingest_sources

    assignments: dict[int, dict[str, str]] = {}
    state = {"n": store.n_episodes}

    def seen(ep: Any) -> None:
        if store.n_episodes > state["n"]:  # added (not a duplicate): it is the newest row
            state["n"] = store.n_episodes
            sp = splits_of.pop(id(ep), None)
            if sp:
                assignments[store.n_episodes - 1] = sp
        else:
            splits_of.pop(id(ep), None)
        if on_episode:
            on_episode(ep)

    for make in factories:  # bad input: refused before the command is even logged
        with make() as src:
            src.validate()
    before = store.snapshot()
    with store.operation(command, args) as op:
        summary = ingest_sources(store, factories, command=command, args=args, on_total=on_total, on_episode=seen)
        if assignments:
            try:
                ids = np.asarray(sorted(assignments), dtype=np.int64)
                store.update_episodes({"splits": (ids, [assignments[int(i)] for i in ids])})
            except BaseException:
                store.rollback(before)
                raise
        op.summary["splits_set"] = len(assignments)
    d = summary.as_dict()
    d["splits_set"] = len(assignments)
    return d
