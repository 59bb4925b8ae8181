"""robomimic HDF5 (``data/demo_*`` with ``obs/``, ``next_obs/``, actions, ``mask/``).

Facts this reader relies on (``shared/reference/formats.md`` §1): demos are named ``demo_<k>``,
0-based in released files, 1-based in raw robosuite collections, possibly with gaps — they are
read in numeric order and the original key is kept. ``mask/<key>`` lists demo names as byte
strings; every key becomes a tag, and the multi-human ``better`` / ``okay`` / ``worse`` keys set
the quality label (``*_operator_<k>`` keys set the operator). ``next_obs[-1]`` is the observation
after the last action: it is appended as a final row with no action (``terminal_obs``).
"""

from __future__ import annotations

import json
import os
import re
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import ConfigError, SourceError, SourceFieldError
from ldp_data.sources.base import (
    EpisodeSource,
    open_hdf5,
    resize_filter_name,
    resize_images,
    stored_fraction_problem,
)
from ldp_data.store._pool import decode_pool, read_threads

Optimality = Literal["optimal", "suboptimal", "unknown", "from-success"]
QUALITY_KEYS = ("better", "okay", "worse")
_DEMO_RE = re.compile(r"^demo_(\d+)$")
_OPERATOR_RE = re.compile(r"^(better|okay|worse)_operator_(\d+)$")
MAX_STEPS = 100_000_000  # more steps than any real demo: a larger declared length is a corrupt header


def child(g: h5py.Group, name: str) -> Any:
    """``g[name]`` without most of h5py's per-lookup cost (~40 of ~90 us: link-access lists,
    the object-type query), which a 150-step demo pays ~30 times to check and again to read."""
    try:
        oid = h5py.h5o.open(g.id, name.encode("utf-8"))
    except (KeyError, ValueError):
        return g[name]  # h5py's own error
    if isinstance(oid, h5py.h5d.DatasetID):
        return h5py.Dataset(oid)
    if isinstance(oid, h5py.h5g.GroupID):
        return h5py.Group(oid)
    return g[name]


def has(g: h5py.Group, name: str) -> bool:
    """``name in g``, as h5py's ``Group.__contains__`` asks it of the group's id."""
    return name.encode("utf-8") in g.id


def read_whole(ds: h5py.Dataset, shape: tuple[int, ...] | None = None) -> Any:
    """``ds[()]``; a numeric array as one low-level read into a new array of the file's dtype,
    without h5py's selection machinery (~50 of the ~110 us a small dataset's ``ds[()]`` takes;
    a demo has ~9 of them). ``shape``: ``ds.shape`` where the caller has it."""
    dtype = ds.dtype
    shape = ds.id.shape if shape is None else shape
    if dtype.kind not in "biuf" or not shape or 0 in shape:
        return ds[()]
    out = np.empty(shape, dtype)
    ds.id.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
    return out


class _Opened:
    """One demo's group and the members the check and the read ask for, each opened once
    (:func:`child`) by its path below the demo, however often they are asked for: opening is
    most of what the check costs (a demo's ~18 datasets, ~50 us each) and the read asked for
    several twice (the observation keys' walk, then each key)."""

    __slots__ = ("group", "_items", "_shapes")

    def __init__(self, group: Any) -> None:
        self.group = group
        self._items: dict[str, Any] = {}
        self._shapes: dict[str, tuple[int, ...]] = {}

    def get(self, path: str) -> Any:
        """``group[path]``."""
        item = self._items.get(path)
        if item is None:
            item = self._items[path] = child(self.group, path)
        return item

    def has(self, path: str) -> bool:
        """``path in group``. (Not from each parent group's names, listed once: ~0.3 ms a demo
        faster, but HDF5 kept memory for every group iterated after it was closed — a writer's
        peak RSS over 540 demos went from 136 to 214 MB.)"""
        return path in self._items or has(self.group, path)

    def shape(self, path: str) -> tuple[int, ...]:
        """``group[path].shape`` (a dataset's), asked of HDF5 once."""
        shape = self._shapes.get(path)
        if shape is None:
            shape = self._shapes[path] = self.get(path).id.shape
        return shape

    def flat(self, path: str) -> list[tuple[str, h5py.Dataset]]:
        """Every dataset below the group at ``path`` as ``(relative/path, dataset)``, nested
        groups flattened, in the group's order; its members opened here (and kept)."""
        out: list[tuple[str, h5py.Dataset]] = []
        for name in self.get(path):  # names only: iterating a group opens nothing
            try:
                item = self.get(f"{path}/{name}")
            except KeyError:  # a dangling link: skipped, as h5py's items() gives it as None
                continue
            if isinstance(item, h5py.Group):
                out.extend((f"{name}/{rel}", ds) for rel, ds in self.flat(f"{path}/{name}"))
            elif isinstance(item, h5py.Dataset):
                out.append((name, item))
        return out


@dataclass
class RobomimicOptions:
    obs_keys: Sequence[str] | None = None  # None: every key under obs/
    image_size: tuple[int, int] | None = None  # (H, W); None keeps the stored size
    flip_images: bool = False  # flip vertically (for files whose renders are upside down)
    optimality: Optimality = "optimal"
    success_from: Literal["auto", "attr", "rewards", "dones", "none"] = "auto"
    no_actions: bool = False  # keep actions but flag the episodes action-free (reversible)
    final_obs: bool = True  # append next_obs[-1] as a terminal row
    task: str | None = None  # default: env_args.env_name
    source_kind: str = "robomimic"
    extra_tags: Sequence[str] = field(default_factory=tuple)
    state_only: bool = False  # accept a file with no obs/ (states and actions only)

    def __post_init__(self) -> None:
        if self.optimality not in ("optimal", "suboptimal", "unknown", "from-success"):
            raise ConfigError(
                f"optimality must be optimal, suboptimal, unknown or from-success, got '{self.optimality}'"
            )
        if self.success_from not in ("auto", "attr", "rewards", "dones", "none"):
            raise ConfigError(f"success_from must be auto, attr, rewards, dones or none, got '{self.success_from}'")
        if self.state_only and (self.image_size or self.obs_keys):
            raise ConfigError("--state-only stores states and actions only: --image-size / --obs-keys do not apply")


def demo_keys_sorted(names: Sequence[str]) -> list[str]:
    """``demo_*`` names in numeric order (``demo_2`` before ``demo_10``)."""
    demos = [(int(m.group(1)), n) for n in names if (m := _DEMO_RE.match(n))]
    return [n for _, n in sorted(demos)]


def _attr_json(value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return value
    return value


class RobomimicSource(EpisodeSource):
    kind = "robomimic"

    def __init__(self, path: str | Path, options: RobomimicOptions | None = None) -> None:
        self.path = str(path)
        self.opts = options or RobomimicOptions()
        self._keys: dict[str, list[str]] = {}  # demo -> its observation keys (validate and read ask)
        self._f = open_hdf5(self.path, "a robomimic HDF5")
        try:
            if "data" not in self._f or not isinstance(self._f["data"], h5py.Group):
                raise SourceError(self.path, "no 'data' group: not a robomimic file")
            self._data = self._f["data"]
            self._demos = demo_keys_sorted(list(self._data.keys()))
            self._env_args = _attr_json(self._data.attrs.get("env_args")) if "env_args" in self._data.attrs else None
            if self._env_args is not None and not isinstance(self._env_args, dict):
                text = str(self._env_args)
                text = text if len(text) <= 60 else text[:57] + "..."
                if not self.opts.task:
                    raise SourceFieldError(self.path, "data", "env_args",
                                           f"is not a JSON object ({text!r}); pass --task to name the task")
                self.warn(f"{self.path}: data: env_args: is not a JSON object ({text!r}); kept as text, "
                          f"task '{self.opts.task}' from --task")
            self._file_attrs = {k: _attr_json(v) for k, v in self._data.attrs.items()}
            self._masks = self._read_masks()
            present = set(self._demos)
            for key, members in self._masks.items():
                missing = [m for m in members if m not in present]
                if missing:
                    more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
                    self.warn(f"{self.path}: mask/{key}: names {missing[0]}{more}, which the file does not "
                              "have; the tag is set on the demos that exist")
        except SourceError:
            self._f.close()
            raise
        except (OSError, KeyError, RuntimeError) as exc:
            self._f.close()
            raise SourceError(self.path, f"HDF5 structure cannot be read (truncated or corrupt?): {exc}") from None

    def close(self) -> None:
        f = getattr(self, "_f", None)
        if f is not None and f.id.valid:
            f.close()

    # -- metadata ----------------------------------------------------------------------
    def _read_masks(self) -> dict[str, list[str]]:
        masks: dict[str, list[str]] = {}
        if "mask" not in self._f:
            return masks
        derived = _ldp_export_attrs(self._data.attrs).get("derived_masks") or []
        for key, ds in self._f["mask"].items():
            if not isinstance(ds, h5py.Dataset) or key in derived:  # an ldp-data export's split/flag masks
                continue
            try:
                masks[key] = [v.decode("utf-8") if isinstance(v, bytes) else str(v) for v in ds[()]]
            except (OSError, ValueError) as exc:
                raise SourceFieldError(self.path, "mask", f"mask/{key}", f"cannot be read: {exc}") from None
        return masks

    def episode_keys(self) -> list[str]:
        return list(self._demos)

    @property
    def env_args(self) -> Any:
        return self._env_args

    def _open(self, demo: str) -> _Opened:
        return _Opened(child(self._data, demo))

    def _obs_keys_for(self, demo: str, o: _Opened) -> list[str]:
        keys = self._keys.get(demo)
        if keys is None:
            keys = self._keys[demo] = self._find_obs_keys(demo, o)
        return list(keys)

    def _find_obs_keys(self, demo: str, o: _Opened) -> list[str]:
        if not o.has("obs"):
            if self.opts.obs_keys:
                raise SourceFieldError(self.path, demo, "obs", "missing (this file has no observations; "
                                       "render them from states with 'ldp-data ingest render')")
            return []
        if not isinstance(o.get("obs"), h5py.Group):
            raise SourceFieldError(self.path, demo, "obs", "is not a group")
        if self.opts.obs_keys:
            return list(self.opts.obs_keys)
        return [k for k, _ in o.flat("obs")]

    def validate(self) -> None:
        if not self._demos:
            raise SourceError(self.path, "no data/demo_* groups (empty robomimic file)")
        first_keys: list[str] | None = None
        first_demo = ""
        for demo in self._demos:
            try:
                o = self._open(demo)
                self._validate_demo(demo, o)
                keys = self._obs_keys_for(demo, o)
            except SourceError:
                raise
            except (OSError, KeyError, RuntimeError) as exc:
                raise SourceFieldError(self.path, demo, "data", f"cannot be read (truncated or corrupt?): {exc}") from None
            if first_keys is None:
                first_keys, first_demo = keys, demo
            elif not self.opts.obs_keys:
                missing = sorted(set(first_keys) - set(keys))
                if missing:
                    raise SourceFieldError(self.path, demo, f"obs/{missing[0]}", f"missing (present in {first_demo})")
                extra = sorted(set(keys) - set(first_keys))
                if extra:
                    raise SourceFieldError(self.path, first_demo, f"obs/{extra[0]}", f"missing (present in {demo})")
        if not first_keys and not self.opts.state_only:
            raise SourceFieldError(
                self.path, first_demo, "obs",
                "missing: a state-only file (states and actions, no observations, like a raw robosuite demo); "
                "render observations with 'ldp-data ingest render', or pass --state-only to store it without them")

    def _dataset(self, demo: str, o: _Opened, name: str, label: str | None = None) -> h5py.Dataset:
        """The demo's member ``name`` checked to be a dataset whose shape the file backs; errors
        name ``label`` (default ``name``)."""
        ds = o.get(name)
        label = label or name
        if not isinstance(ds, h5py.Dataset):
            raise SourceFieldError(self.path, demo, label, "is a group, expected a dataset")
        problem = stored_fraction_problem(ds, o.shape(name))
        if problem:
            raise SourceFieldError(self.path, demo, label, problem)
        return ds

    def _check_finite(self, demo: str, name: str, ds: h5py.Dataset, shape: tuple[int, ...] | None = None) -> None:
        if not np.issubdtype(ds.dtype, np.floating):
            return
        vals = read_whole(ds, shape)
        bad = ~np.isfinite(vals.reshape(vals.shape[0], -1)).all(axis=1) if vals.ndim else ~np.isfinite(vals)
        if np.any(bad):
            t = int(np.flatnonzero(bad)[0])
            raise SourceFieldError(self.path, demo, name, f"NaN/inf at step {t} ({int(bad.sum())} steps)")

    def _validate_demo(self, demo: str, o: _Opened) -> None:
        g = o.group
        if not isinstance(g, h5py.Group):
            raise SourceFieldError(self.path, demo, demo, "is not a group")
        # shapes first, from metadata only: nothing is read before every length is known to fit
        if not o.has("actions"):
            raise SourceFieldError(self.path, demo, "actions", "missing (a robomimic demo has one action per step)")
        a = self._dataset(demo, o, "actions")
        a_shape = o.shape("actions")
        if len(a_shape) != 2:
            raise SourceFieldError(self.path, demo, "actions", f"expected (N, A), got shape {a_shape}")
        n = a_shape[0]
        if n == 0:
            raise SourceFieldError(self.path, demo, "actions", "zero steps")
        if n > MAX_STEPS:
            raise SourceFieldError(self.path, demo, "actions", f"declares {n:,} steps (corrupt header?)")
        if not np.issubdtype(a.dtype, np.number):
            raise SourceFieldError(self.path, demo, "actions", f"expected numbers, got {a.dtype}")
        if "num_samples" in g.attrs:
            try:
                declared = int(np.asarray(g.attrs["num_samples"]).item())
            except (TypeError, ValueError):
                raise SourceFieldError(self.path, demo, "num_samples", "attribute is not an integer") from None
            if declared != n:
                raise SourceFieldError(self.path, demo, "num_samples",
                                       f"attribute says {declared} steps but actions has {n}")
        keys = self._obs_keys_for(demo, o)
        obs: list[tuple[str, h5py.Dataset]] = []
        nexts = bool(keys) and self.opts.final_obs and o.has("next_obs")
        for key in keys:
            if not o.has(f"obs/{key}"):
                raise SourceFieldError(self.path, demo, f"obs/{key}", "missing")
            ds = self._dataset(demo, o, f"obs/{key}")
            shape, dtype = o.shape(f"obs/{key}"), ds.dtype
            if len(shape) == 0 or shape[0] != n:
                raise SourceFieldError(self.path, demo, f"obs/{key}",
                                       f"has {shape[0] if shape else 0} steps but actions has {n}")
            if key.endswith("_image"):
                if dtype != np.uint8:
                    raise SourceFieldError(self.path, demo, f"obs/{key}", f"images must be uint8, got {dtype}")
                if len(shape) != 4 or shape[-1] not in (1, 3, 4):
                    raise SourceFieldError(self.path, demo, f"obs/{key}", f"images must be (N, H, W, C), got {shape}")
            elif key.endswith("_depth"):
                pass
            elif not np.issubdtype(dtype, np.number):
                raise SourceFieldError(self.path, demo, f"obs/{key}", f"expected numbers, got {dtype}")
            if nexts and o.has(f"next_obs/{key}"):
                self._dataset(demo, o, f"next_obs/{key}")
                if o.shape(f"next_obs/{key}") != shape:
                    raise SourceFieldError(self.path, demo, f"next_obs/{key}",
                                           f"shape {o.shape(f'next_obs/{key}')} differs from obs/{key} {shape}")
            obs.append((f"obs/{key}", ds))
        for name in ("rewards", "dones"):
            if o.has(name):
                ds = self._dataset(demo, o, name)
                if ds.size != n:
                    raise SourceFieldError(self.path, demo, name, f"has {ds.size} values but actions has {n} steps")
                if not (np.issubdtype(ds.dtype, np.number) or ds.dtype == np.bool_):
                    raise SourceFieldError(self.path, demo, name, f"expected numbers, got {ds.dtype}")
        for name, ds in self._state_datasets(demo, o):
            if ds.ndim == 0 or ds.shape[0] != n:
                raise SourceFieldError(self.path, demo, name,
                                       f"has {ds.shape[0] if ds.ndim else 0} steps but actions has {n}")
        # then values
        self._check_finite(demo, "actions", a, a_shape)
        for name, ds in obs:
            if not name.endswith("_image"):
                self._check_finite(demo, name, ds, o.shape(name))
        if self.opts.optimality == "from-success" and self._success(o, g.attrs) is None:
            raise SourceFieldError(self.path, demo, "success",
                                   "--optimality from-success, but the file records no success for this demo "
                                   "(no 'success' attribute; try --success-from rewards)")

    def _state_datasets(self, demo: str, o: _Opened) -> list[tuple[str, h5py.Dataset]]:
        """``states`` as one dataset, or a nested group flattened (other simulators' recorders);
        nested members that are not per-step numbers are skipped with a warning."""
        if not o.has("states"):
            return []
        item = o.get("states")
        if isinstance(item, h5py.Dataset):
            problem = stored_fraction_problem(item)
            if problem:
                raise SourceFieldError(self.path, demo, "states", problem)
            if not np.issubdtype(item.dtype, np.number):
                raise SourceFieldError(self.path, demo, "states", f"expected numbers, got {item.dtype}")
            return [("states", item)]
        out = []
        for rel, ds in o.flat("states"):
            name = f"states/{rel}"
            if not np.issubdtype(ds.dtype, np.number) or ds.ndim == 0:
                self.warn(f"{self.path}: {demo}: {name}: not a per-step numeric array ({ds.dtype} {ds.shape}); skipped")
                continue
            problem = stored_fraction_problem(ds)
            if problem:
                raise SourceFieldError(self.path, demo, name, problem)
            out.append((name, ds))
        return out

    # -- reading -----------------------------------------------------------------------
    def _success(self, o: _Opened, attrs: Any) -> bool | None:
        """What the demo records of its success; ``attrs``: its attributes (a mapping)."""
        how = self.opts.success_from
        if how in ("auto", "attr") and "success" in attrs:
            return bool(np.asarray(attrs["success"]).item())
        if how == "rewards" and o.has("rewards"):
            return bool(np.asarray(o.get("rewards")[()]).max() >= 1.0)
        if how == "dones" and o.has("dones"):
            return bool(np.asarray(o.get("dones")[()])[-1])
        return None

    def _tags_for(self, demo: str) -> tuple[list[str], str | None, str | None]:
        tags = [k for k, members in self._masks.items() if demo in members]
        quality = next((q for q in QUALITY_KEYS if q in tags), None)
        operator = None
        for t in tags:
            if m := _OPERATOR_RE.match(t):
                operator = f"{m.group(1)}_{m.group(2)}"
        return tags, quality, operator

    random_access = True

    def iter_episodes(self) -> Iterator[Episode]:
        return self.iter_episodes_at(range(len(self._demos)))

    def iter_episodes_at(self, positions: Sequence[int]) -> Iterator[Episode]:
        for demo in (self._demos[i] for i in positions):
            try:
                yield self._read_demo(demo)
            except SourceError:
                raise
            except (OSError, KeyError, RuntimeError) as exc:
                raise SourceFieldError(self.path, demo, "data", f"cannot be read (truncated or corrupt?): {exc}") from None

    def _read_demo(self, demo: str) -> Episode:
        o = self._open(demo)
        g = o.group
        raw_attrs = dict(g.attrs.items())  # once: the flags below and the episode's attrs
        opts = self.opts
        keys = self._obs_keys_for(demo, o)
        final = bool(keys) and opts.final_obs and o.has("next_obs") and all(o.has(f"next_obs/{k}") for k in keys)
        if "ldp_terminal_obs" in raw_attrs and not bool(np.asarray(raw_attrs["ldp_terminal_obs"]).item()):
            final = False  # an ldp-data export of an episode without a final observation
        streams: dict[str, np.ndarray] = {}
        info: dict[str, StreamInfo] = {}
        for key in keys:
            arr = read_dataset(o.get(f"obs/{key}"), o.get(f"next_obs/{key}") if final else None)
            if key.endswith("_image"):
                if opts.flip_images:
                    arr = arr[:, ::-1]
                native = arr.shape[1:3]
                arr = resize_images(np.ascontiguousarray(arr), opts.image_size)
                resize = None
                if opts.image_size and tuple(native) != tuple(opts.image_size):
                    resize = f"{resize_filter_name(native, opts.image_size)} {native[0]}x{native[1]}->{arr.shape[1]}x{arr.shape[2]}"
                info[f"obs/{key}"] = StreamInfo(source=f"obs/{key}", resize=resize,
                                                extra={"flipped": opts.flip_images})
            else:
                if arr.ndim == 1:
                    arr = arr[:, None]
                arr = arr.astype(np.float32) if arr.dtype == np.float64 and not key.endswith("state") else arr
                info[f"obs/{key}"] = StreamInfo(source=f"obs/{key}")
            streams[f"obs/{key}"] = arr
        actions = o.get("actions")
        n = int(o.shape("actions")[0])
        pad = 1 if final else 0
        a = read_whole(actions, o.shape("actions")).astype(np.float32)
        if o.has("action_valid"):  # an ldp-data export: rows that held a neighbour's action
            ok = np.asarray(read_whole(o.get("action_valid")), dtype=bool).reshape(-1)
            if ok.shape[0] != a.shape[0]:
                raise SourceFieldError(self.path, demo, "action_valid", f"has {ok.shape[0]} steps but actions has {a.shape[0]}")
            a[~ok] = np.nan
        if pad:
            a = np.concatenate([a, np.full((1, a.shape[1]), np.nan, np.float32)])
        streams["action"] = a
        info["action"] = StreamInfo(source="actions")
        for src, dst, dtype, fill in (("rewards", "reward", np.float32, np.nan), ("dones", "done", np.bool_, True)):
            if o.has(src) and "ldp_filled" not in o.get(src).attrs:  # ldp_filled: not data, written for robomimic's loader
                v = read_whole(o.get(src)).astype(dtype).reshape(n)
                if pad:
                    v = np.concatenate([v, np.array([fill], dtype=dtype)])
                streams[dst] = v
        for name, ds in self._state_datasets(demo, o):
            s = read_whole(ds).astype(np.float64).reshape(n, -1)
            if s.shape[1] == 0:
                continue  # a zero-width member holds nothing
            if pad:
                s = np.concatenate([s, np.full((1, s.shape[1]), np.nan)])
            dst = "state" if name == "states" else f"state/{name[len('states/'):]}"
            streams[dst] = s
            info[dst] = StreamInfo(source=name, units="mujoco flattened state" if name == "states" else None)

        success = self._success(o, raw_attrs)
        if opts.optimality == "optimal":
            optimal: bool | None = True
        elif opts.optimality == "suboptimal":
            optimal = False
        elif opts.optimality == "unknown":
            optimal = None
        else:
            optimal = success
        tags, quality, operator = self._tags_for(demo)
        attrs: dict[str, Any] = {k: _attr_json(v) for k, v in raw_attrs.items()}
        attrs["file"] = self._file_attrs
        if operator:
            attrs["operator"] = operator
        env_name = self._env_args.get("env_name", "") if isinstance(self._env_args, dict) else ""
        task = opts.task or env_name or str(self._file_attrs.get("env", ""))
        return Episode(
            streams=streams,
            source_kind=opts.source_kind,
            source_uri=self.path,
            source_key=f"data/{demo}",
            task=task or "",
            optimal=optimal,
            success=success,
            quality=quality,
            tags=sorted(set(tags) | set(opts.extra_tags)),
            attrs=attrs,
            stream_info=info,
            terminal_obs=bool(final),
            actions_hidden=opts.no_actions,
        )


def _ldp_export_attrs(attrs: Any) -> dict[str, Any]:
    """``data.attrs['ldp_data']`` of a file that ``export --to robomimic`` wrote, else ``{}``."""
    value = attrs.get("ldp_data") if "ldp_data" in attrs else None
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    try:
        d = json.loads(value) if isinstance(value, str) else {}
    except ValueError:
        return {}
    return d if isinstance(d, dict) else {}


# -- reading gzip-chunked image datasets on both cores ----------------------------------------------
try:  # a dependency; plain zlib (slower, same bytes) where its wheel is missing
    from zlib_ng.zlib_ng import decompress as _inflate
    from zlib_ng.zlib_ng import error as _InflateError
except ImportError:  # pragma: no cover - zlib-ng is installed with the package
    _inflate = zlib.decompress
    _InflateError = zlib.error
_INFLATE_MIN_BYTES = 1 << 16
"""Smaller datasets (a frame or two) are left to h5py. Above it the raw path wins whatever the
length: a demo's first read of its 34-49-frame 84x84 cameras (0.7-1 MB, a quarter of the demos
in the real Lift renders), alternating fresh processes, 50-61 against 132-149 us a frame with
h5py, which inflates with zlib into its chunk cache first (a dataset read twice comes from that
cache: ~9 us a frame, which is what made the 1 MiB this was once look right)."""
def read_dataset(ds: h5py.Dataset, tail: h5py.Dataset | None = None) -> np.ndarray:
    """``ds[()]`` — with ``tail``, ``ds[()]`` and then ``tail``'s last row (an episode's final
    observation, from ``next_obs``). A large gzip-only dataset chunked along its first axis is
    read as raw chunks (:func:`_raw_chunks`) and inflated with zlib-ng (:data:`_inflate`) on a
    few threads straight into the result, the tail row placed after them: h5py inflates with
    zlib while holding the GIL, one chunk after another, which is most of an image ingest's
    reading time (robomimic's image files and rollouts are gzip-chunked frame by frame), and
    joining the tail on would copy every frame again. zlib-ng inflates the same bytes to the
    same frames about twice as fast as zlib (84×84 renders: ~41 against ~78 µs a frame).
    Anything else — other filters, chunks split along other axes, missing chunks, a tail of
    another dtype or row shape — is read by h5py as usual; the values are the same either way."""
    out = _read_gzip_rows(ds, tail)
    if out is not None:
        return out
    arr = read_whole(ds)
    return arr if tail is None else np.concatenate([arr, tail[-1:]], axis=0)  # type: ignore[no-any-return]


def _gzip_row_chunks(ds: h5py.Dataset) -> int | None:
    """The rows in each of ``ds``'s chunks where its raw chunks can be inflated here — gzip its
    only filter, chunked along its first axis alone, numbers in this machine's byte order —
    else None."""
    chunks = ds.chunks
    if (chunks is None or ds.ndim < 1 or set(ds._filters) != {"gzip"} or tuple(chunks[1:]) != tuple(ds.shape[1:])
            or ds.dtype.kind not in "biuf" or ds.dtype.byteorder == ">"):
        return None
    return int(chunks[0])


def _read_gzip_rows(ds: h5py.Dataset, tail: h5py.Dataset | None) -> np.ndarray | None:
    """:func:`read_dataset`'s threaded path, or None where it does not apply."""
    rows = _gzip_row_chunks(ds) if ds.nbytes >= _INFLATE_MIN_BYTES else None
    if rows is None:
        return None
    if tail is not None and (tail.dtype != ds.dtype or tuple(tail.shape[1:]) != tuple(ds.shape[1:]) or not tail.shape[0]):
        return None
    n = int(ds.shape[0])
    count = -(-n // rows)
    raw = _raw_chunks(ds, count, rows)
    if raw is None:
        return None
    per_chunk = rows * int(np.prod(ds.shape[1:], dtype=np.int64)) * ds.dtype.itemsize
    extra = 0 if tail is None else 1
    buf = np.empty((max(count * rows, n + extra), *ds.shape[1:]), dtype=ds.dtype)
    view = memoryview(buf).cast("B")

    def inflate(lo: int, hi: int) -> None:
        for k in range(lo, hi):
            got = _inflate(raw[k])
            if len(got) != per_chunk:
                raise ValueError(f"chunk inflates to {len(got)} bytes, not {per_chunk}")
            view[k * per_chunk : (k + 1) * per_chunk] = got

    # one share of consecutive chunks per thread, the calling thread taking the first (a task
    # per chunk would cost more in hand-offs than a frame takes to inflate)
    threads = max(1, min(read_threads(), count))
    cuts = [count * i // threads for i in range(threads + 1)]
    try:
        futures = [decode_pool().submit(inflate, cuts[i], cuts[i + 1]) for i in range(1, threads)]
        try:
            inflate(cuts[0], cuts[1])
        finally:
            errors = [e for f in futures if (e := f.exception()) is not None]
        if errors:
            raise errors[0]
    except (zlib.error, _InflateError, ValueError):
        return None  # not what the filter pipeline says: let h5py read (and report) it
    if tail is not None:  # after the chunks: the last one may inflate past row n (its padding)
        if not _last_row_into(tail, buf[n]):
            buf[n] = tail[-1]
    return buf[: n + extra]


def _last_row_into(ds: h5py.Dataset, out: np.ndarray) -> bool:
    """Inflate ``ds``'s last row into ``out`` from its raw chunk (zlib-ng: ~130 against ~245 us
    for h5py's ``ds[-1]`` of an 84x84 frame); False, with ``out`` untouched, where ``ds`` is not
    gzip-only, chunked along its first axis with ``out``'s row shape and dtype, or its last
    chunk is missing or was stored unfiltered."""
    rows = _gzip_row_chunks(ds)
    if rows is None or ds.dtype != out.dtype or tuple(ds.shape[1:]) != out.shape:
        return False
    n = int(ds.shape[0])
    start = (n - 1) // rows * rows
    try:
        mask, raw = ds.id.read_direct_chunk((start, *(0,) * out.ndim))
        if mask:
            return False
        got = np.frombuffer(_inflate(raw), dtype=out.dtype)
    except (KeyError, OSError, RuntimeError, ValueError, zlib.error, _InflateError):
        return False
    if got.size != rows * out.size:
        return False
    out[...] = got.reshape(rows, *out.shape)[n - 1 - start]
    return True


def _raw_chunks(ds: h5py.Dataset, count: int, rows: int) -> list[Any] | None:
    """The stored (still compressed) bytes of ``ds``'s ``count`` chunks, in order, or None if one
    was never written (it reads as the fill value) or was stored with its filter skipped. From a
    plain (``sec2``) file: their places from one ``chunk_iter`` walk, then one ``pread`` of each
    run of chunks stored back to back (frames written in order are: the whole dataset in one
    read), sliced without copying; about half what a ``read_direct_chunk`` per chunk costs (~3.4
    against ~7 µs). Elsewhere, or if a read comes back short, ``read_direct_chunk``."""
    fd = _descriptor(ds)
    places = _chunk_places(ds) if fd is not None else None
    if fd is not None and places is not None:
        if len(places) != count or any(p[0] != k * rows or p[3] for k, p in enumerate(places)):
            return None
        out = _read_runs(fd, places)
        if out is not None:
            return out
    if ds.id.get_num_chunks() != count:
        return None
    zeros = (0,) * (ds.ndim - 1)
    try:
        raw = [ds.id.read_direct_chunk((i, *zeros)) for i in range(0, count * rows, rows)]
    except (KeyError, OSError, RuntimeError, ValueError):
        return None
    if any(mask for mask, _ in raw):
        return None
    return [data for _, data in raw]


def _descriptor(ds: h5py.Dataset) -> int | None:
    """The OS file descriptor under ``ds``'s file where HDF5 keeps a plain one (``sec2``)."""
    if ds.file.driver != "sec2" or not hasattr(ds.id, "chunk_iter"):
        return None
    try:
        fd = ds.file.id.get_vfd_handle()
    except (OSError, RuntimeError, ValueError):
        return None
    return fd if isinstance(fd, int) else None


def _chunk_places(ds: h5py.Dataset) -> list[tuple[int, int, int, int]] | None:
    """Every stored chunk's (first row, file offset, size, filter mask), by first row."""
    places: list[tuple[int, int, int, int]] = []
    try:
        ds.id.chunk_iter(lambda c: places.append((int(c.chunk_offset[0]), int(c.byte_offset), int(c.size),
                                                  int(c.filter_mask))))
    except (OSError, RuntimeError, ValueError):
        return None
    return sorted(places)


def _read_runs(fd: int, places: list[tuple[int, int, int, int]]) -> list[memoryview] | None:
    """The chunks at ``places``, one ``pread`` per run of them stored back to back; None if a
    read fails or comes back short."""
    out: list[memoryview] = []
    k = 0
    while k < len(places):
        start = places[k][1]
        j, end = k + 1, start + places[k][2]
        while j < len(places) and places[j][1] == end:
            end += places[j][2]
            j += 1
        try:
            blob = os.pread(fd, end - start, start)
        except OSError:
            return None
        if len(blob) != end - start:
            return None
        whole = memoryview(blob)
        out += [whole[p[1] - start : p[1] - start + p[2]] for p in places[k:j]]
        k = j
    return out
