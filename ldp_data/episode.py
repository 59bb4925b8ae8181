"""The in-memory form of one episode: what every source yields and the store appends.

An :class:`Episode` is a set of per-step arrays of one common length ``T`` plus the facts the
episode table records about it. Stream names are the store's names:

* ``obs/<camera>_image`` — uint8 ``(T, H, W, 3)`` images, upright (row 0 is the top);
* ``obs/<key>`` — low-dimensional float observations ``(T, D)``;
* ``action`` — float32 ``(T, A)``; rows without an action are NaN and ``action_valid`` is False;
* ``reward`` float32 ``(T,)``, ``done`` bool ``(T,)``, ``state`` float64 ``(T, S)`` (simulator
  state), ``success`` bool ``(T,)`` (per-step task success, when known); any other
  ``name -> (T, ...)`` array is kept as-is.

The per-step ``action_valid`` mask is derived, never supplied by hand: it is True exactly where
the action row is finite. An episode without actions has no ``action`` stream at all (the store
fills NaN rows and a False mask for it).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ldp_data.errors import StoreFormatError

Tristate = Literal[True, False, None]
"""``True`` / ``False`` / ``None`` (unknown): the type of ``optimal`` and ``success``."""


@dataclass
class StreamInfo:
    """What a source knows about one stream beyond its dtype and shape."""

    names: list[str] | None = None  # element names, e.g. joint names, one per last-axis entry
    units: str | None = None  # e.g. "rad", "m", "normalized"
    rate_hz: float | None = None  # nominal sampling rate of the episode grid
    source: str | None = None  # where it came from: an HDF5 path, a topic, "render:agentview"
    resize: str | None = None  # resize filter applied, e.g. "area 84x84->64x64"
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Episode:
    """One episode ready to append: streams of equal length plus episode-table facts."""

    streams: dict[str, np.ndarray]
    source_kind: str  # "robomimic", "robosuite-render", "rollout", "aloha", "mcap", ...
    source_uri: str  # the file (or directory) the episode came from
    source_key: str  # where inside it, e.g. "data/demo_7"
    task: str = ""
    optimal: Tristate = None
    success: Tristate = None
    quality: str | None = None  # e.g. robomimic MH "better" / "okay" / "worse"
    tags: list[str] = field(default_factory=list)
    attrs: dict[str, Any] = field(default_factory=dict)  # source metadata kept verbatim (JSON-able)
    stream_info: dict[str, StreamInfo] = field(default_factory=dict)
    terminal_obs: bool = False  # last row is a final observation with no action after it
    report: dict[str, Any] | None = None  # e.g. a sync report; stored with the episode
    actions_hidden: bool = False  # keep the actions but flag the episode action-free (reversible)

    @property
    def length(self) -> int:
        if not self.streams:
            return 0
        return int(next(iter(self.streams.values())).shape[0])

    @property
    def has_actions(self) -> bool:
        a = self.streams.get("action")
        return a is not None and bool(np.isfinite(a).all(axis=tuple(range(1, a.ndim))).any())

    def without_empty_streams(self) -> Episode:
        """This episode less its zero-width streams (e.g. the gripper joints of a robot without
        a gripper, shape ``(T, 0)``): they hold no values, so dropping them loses nothing."""
        empty = [k for k, v in self.streams.items()
                 if isinstance(v, np.ndarray) and v.ndim > 1 and v.shape[0] > 0 and v.size == 0]
        if not empty:
            return self
        return dataclasses.replace(self, streams={k: v for k, v in self.streams.items() if k not in empty},
                                   stream_info={k: v for k, v in self.stream_info.items() if k not in empty})

    def validate(self) -> None:
        """Check lengths, dtypes and finiteness; raise a one-line error naming the field."""
        where = f"{self.source_uri}: {self.source_key}"
        if not self.streams:
            raise StoreFormatError(f"{where}: episode has no streams")
        n = self.length
        if n == 0:
            raise StoreFormatError(f"{where}: episode has zero steps")
        for name, arr in self.streams.items():
            if not isinstance(arr, np.ndarray):
                raise StoreFormatError(f"{where}: {name}: expected a numpy array, got {type(arr).__name__}")
            if arr.shape[0] != n:
                raise StoreFormatError(
                    f"{where}: {name}: has {arr.shape[0]} steps but the episode has {n}"
                )
            if name.endswith("_image"):
                if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] not in (1, 3, 4):
                    raise StoreFormatError(
                        f"{where}: {name}: images must be uint8 (T, H, W, C), got {arr.dtype} {arr.shape}"
                    )
        action = self.streams.get("action")
        if action is not None:
            if action.ndim != 2 or not np.issubdtype(action.dtype, np.floating):
                raise StoreFormatError(f"{where}: action: expected float (T, A), got {action.dtype} {action.shape}")
            rows = np.isfinite(action)
            partial = rows.any(axis=1) & ~rows.all(axis=1)
            if partial.any():
                t = int(np.flatnonzero(partial)[0])
                raise StoreFormatError(f"{where}: action: step {t} is partly NaN/inf")
            if self.terminal_obs:
                body = rows[:-1].all(axis=1)
            else:
                body = rows.all(axis=1)
            if body.any() and not body.all():
                t = int(np.flatnonzero(~body)[0])
                # Mixed rows are allowed (teleop dropouts) but must be NaN, not inf.
                if np.isinf(action[t]).any():
                    raise StoreFormatError(f"{where}: action: step {t} is infinite")

    def content_hash(self, salt: str = "") -> str:
        """A digest of every stream's bytes (names, dtypes, shapes, values) plus ``salt``."""
        h = hashlib.blake2b(digest_size=16)
        h.update(salt.encode())
        for name in sorted(self.streams):
            arr = np.ascontiguousarray(self.streams[name])
            h.update(json.dumps([name, str(arr.dtype), list(arr.shape)]).encode())
            if arr.size:
                h.update(memoryview(arr).cast("B"))
        return h.hexdigest()
