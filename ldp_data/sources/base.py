"""The one interface every source format implements, and the shared ingest driver.

A source is opened on one file (or directory), checks it whole with :meth:`validate` — cheap
metadata and small-array checks that catch bad input before anything is written — and then
yields :class:`~ldp_data.episode.Episode` objects one at a time, so memory is bounded by one
episode, never by the dataset.
"""

from __future__ import annotations

import contextlib
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np
from PIL import Image

from ldp_data.episode import Episode
from ldp_data.errors import ConfigError, SourceError

if TYPE_CHECKING:
    from ldp_data.store import Store
    from ldp_data.store._prepare import PreparedEpisode

RESIZE_FILTER = "area (PIL BOX) when shrinking, bicubic when enlarging"


class EpisodeSource(ABC):
    """A file (or directory) of episodes in one format."""

    kind: str = "source"
    random_access: bool = False
    """True when :meth:`iter_episodes_at` reads only the episodes asked for (ingest workers then
    share one file's episodes; otherwise they share whole files)."""

    def __enter__(self) -> EpisodeSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abstractmethod
    def episode_keys(self) -> list[str]:
        """Keys of the episodes inside, in the order they will be yielded."""

    @abstractmethod
    def validate(self) -> None:
        """Check the whole source; raise a :class:`~ldp_data.errors.SourceError` on bad input."""

    @abstractmethod
    def iter_episodes(self) -> Iterator[Episode]:
        """Yield one episode at a time."""

    def iter_episodes_at(self, positions: Sequence[int]) -> Iterator[Episode]:
        """The episodes at these positions of :meth:`episode_keys` (ascending), as
        :meth:`iter_episodes` would yield them. This default reads every episode and keeps the
        ones asked for; a source that can seek sets :attr:`random_access` and overrides it."""
        want = set(positions)
        for i, ep in enumerate(self.iter_episodes()):
            if i in want:
                yield ep

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release file handles; safe to call twice."""

    def warn(self, message: str) -> None:
        """Record a problem the ingest goes on past (printed by the CLI, kept in the provenance
        record). ``message`` names the file and field, like an error line."""
        ws = self.__dict__.setdefault("_warnings", [])
        if message not in ws:
            ws.append(message)

    @property
    def warnings(self) -> list[str]:
        return list(self.__dict__.get("_warnings", []))


def open_hdf5(path: str, what: str) -> h5py.File:
    """Open ``path`` read-only as HDF5, or raise a one-line :class:`SourceError` saying why not."""
    p = Path(path)
    if not p.exists():
        raise SourceError(path, "no such file")
    if p.stat().st_size == 0:
        raise SourceError(path, f"empty file (0 bytes), not {what}")
    if not h5py.is_hdf5(path):
        raise SourceError(path, "not an HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise SourceError(path, f"HDF5 file cannot be opened (truncated or corrupt?): {exc}") from None


def stored_fraction_problem(ds: h5py.Dataset, shape: tuple[int, ...] | None = None) -> str | None:
    """Why a dataset's declared shape is not backed by data in the file, or None.

    A header can declare any length (say 10^12 rows) without the file holding it; reading it
    would allocate the declared size. HDF5 allocates storage only when data is written, so a
    dataset with fewer stored chunks (or bytes) than its shape needs was never written whole.
    ``shape``: ``ds.shape`` where the caller has it (each ask is an HDF5 call, ~9 us).
    """
    try:
        dsid = ds.id
        if shape is None:
            shape = dsid.shape  # the low-level calls: each high-level property re-asks HDF5 for a plist
        if 0 in shape:
            return None
        plist = dsid.get_create_plist()
        layout = plist.get_layout()
        if layout == h5py.h5d.VIRTUAL or plist.get_external_count() > 0:
            return None  # the data lives in other files: nothing here to count
        if layout != h5py.h5d.CHUNKED:
            if layout == h5py.h5d.COMPACT:
                return None
            stored = dsid.get_storage_size()
            nbytes = math.prod(shape) * ds.dtype.itemsize  # Python ints: no overflow, no numpy call
            if stored < nbytes:
                return f"declares shape {shape} ({nbytes:,} bytes) but the file stores {stored:,} bytes of it"
            return None
        need = 1
        for dim, c in zip(shape, plist.get_chunk(), strict=True):
            need *= -(-dim // c)
        have = dsid.get_num_chunks()
    except (OSError, RuntimeError, ValueError) as exc:
        return f"storage cannot be read (truncated or corrupt?): {exc}"
    if have < need:
        return f"declares shape {shape} but the file stores only {have:,} of its {need:,} chunks"
    return None


def resize_images(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Resize ``(T, H, W, C)`` uint8 frames to ``size = (H', W')`` with :data:`RESIZE_FILTER`."""
    if size is None or tuple(frames.shape[1:3]) == tuple(size):
        return frames
    h, w = size
    shrink = h <= frames.shape[1] and w <= frames.shape[2]
    resample = Image.Resampling.BOX if shrink else Image.Resampling.BICUBIC
    out = np.empty((frames.shape[0], h, w, frames.shape[3]), dtype=np.uint8)
    for t in range(frames.shape[0]):
        f = frames[t]
        img = Image.fromarray(f[..., 0] if f.shape[-1] == 1 else f)
        r = np.asarray(img.resize((w, h), resample=resample))
        out[t] = r[..., None] if r.ndim == 2 else r
    return out


def resize_filter_name(native: Sequence[int], size: Sequence[int]) -> str:
    """The filter :func:`resize_images` uses between two sizes: ``'area'`` or ``'bicubic'``."""
    return "area" if size[0] <= native[0] and size[1] <= native[1] else "bicubic"


def parse_image_size(text: str | None) -> tuple[int, int] | None:
    """``'64'`` → (64, 64); ``'64x96'`` → (64, 96) as H×W; ``None``/``'native'`` → None."""
    if text is None or text in ("", "native", "none"):
        return None
    try:
        if "x" in text:
            h, w = (int(v) for v in text.lower().split("x"))
        else:
            h = w = int(text)
    except ValueError:
        raise ConfigError(f"--image-size: expected N or HxW, got '{text}'") from None
    if h <= 0 or w <= 0:
        raise ConfigError(f"--image-size: sizes must be positive, got '{text}'")
    return (h, w)


@dataclass
class IngestSummary:
    """Counts in = counts out: every source episode is added, a duplicate, or reported."""

    files: int = 0
    episodes_seen: int = 0
    added: list[int] = field(default_factory=list)
    duplicates: list[dict[str, Any]] = field(default_factory=list)
    steps_added: int = 0
    warnings: list[str] = field(default_factory=list)

    def warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)

    def as_dict(self) -> dict[str, Any]:
        return {
            "files": self.files,
            "episodes_seen": self.episodes_seen,
            "added": len(self.added),
            "duplicates": len(self.duplicates),
            "steps_added": self.steps_added,
            "added_ids": self.added,
            "duplicate_of": self.duplicates,
            "warnings": list(self.warnings),
        }


def ingest_sources(
    store: Store,
    sources: Sequence[Callable[[], EpisodeSource]],
    *,
    command: str,
    args: dict[str, Any],
    on_episode: Callable[[Episode], None] | None = None,
    on_total: Callable[[int], None] | None = None,
    workers: int | None = 0,
) -> IngestSummary:
    """Validate every source, then append their episodes; on any error undo the whole command.

    ``sources`` are factories so each file is opened only while it is read. Appends are
    committed in groups (:meth:`Store.grouped_commits`, at least every half second). If the
    process is killed instead, every whole episode committed so far stays, and a rerun skips
    them as duplicates and adds the rest.

    ``workers``: who reads, decodes, checks and hashes episodes while this thread compresses and
    commits them (``sources/_parallel.py``): 0 inline (the default: one episode in memory at a
    time), 1 one reader thread, N >= 2 N processes (the factories must then pickle:
    :func:`iter_factories` of a top-level class or ``functools.partial``). Each worker holds up
    to ``QUEUE_DEPTH`` + 1 episodes, or more while they hold under ``HOLD_BYTES`` (worker
    processes), so sources with very long episodes are best left inline. On a new store, worker
    processes start with the streams' encodings, worked out from the first episode, which this
    thread reads before the check (:func:`_read_first`; else they are told them once a worker
    has read it, :func:`_first_word`), so they compress while the check runs.
    Episodes are appended in source order whatever ``workers`` is, so the store is the same.
    ``workers=None``: :func:`auto_workers` of the files' episode count.
    """
    from ldp_data.sources._parallel import forked_tasks, plan_tasks, prepared_episodes

    if workers is not None and workers < 0:
        raise ConfigError(f"--workers: must be 0 or more, got {workers}")
    summary = IngestSummary()
    early = planned = None
    guessed: dict[str, Any] = {}  # a new store's encodings, worked out from the first episode

    def encodings() -> dict[str, Any]:
        return store.frame_encodings() or guessed

    if workers is None or workers >= 2:  # processes take a while to start: they start while the files are checked
        planned = _episode_counts(sources)
        if workers is None:
            workers = auto_workers(sum(n for n, _ in planned))
    ahead: list[Any] = []
    if workers >= 2:
        tasks = plan_tasks(planned, workers)
        # workers forked with these tasks (start_early) are reading the first episode already
        if len(tasks) > 1 and tasks[0] == (0, [0]) and not store.frame_encodings() and forked_tasks() != tasks:
            ahead = _read_first(store, sources, guessed)
            if ahead:
                tasks = tasks[1:]  # the workers start with the encodings, and without this episode
        early = prepared_episodes(list(sources), tasks, workers, encodings)
    with contextlib.closing(early) if early is not None else contextlib.nullcontext():  # stops the workers
        deferred: BaseException | None = None
        if early is not None and not store.frame_encodings() and not ahead:
            ahead, deferred = _first_word(store, early, guessed)
        checked: list[tuple[int, bool]] = []
        for i, make in enumerate(sources):  # validation pass: nothing is written until every file checks out
            with make() as src:
                src.validate()
                checked.append((len(src.episode_keys()), src.random_access))
                for w in src.warnings:
                    summary.warn(w)
                if planned is not None and checked[i] != planned[i]:
                    raise SourceError(str(getattr(src, "path", f"source {i + 1}")),
                                      "changed while it was being checked (its episodes differ between two reads)")
        if deferred is not None:
            raise deferred  # a worker's error, once the files' own check found nothing
        if on_total:
            on_total(sum(n for n, _ in checked))
        if early is None:
            early = prepared_episodes(list(sources), plan_tasks(checked, workers), workers, store.frame_encodings)
        return _append_all(store, command, args, summary, on_episode, _replay(ahead, early))


AUTO_PROCESS_EPISODES = 40
"""From this many episodes, ``workers=None`` reads on processes: below it their start-up (~0.4 s)
costs more than they save (measured on real 84x84 Lift renders, 2 cores: 20 demos 0.69x the
h5py + zstd floor with 2 processes against 0.77x with one reader thread; 60 demos 1.03x against
0.93x)."""


def auto_workers(episodes: int) -> int:
    """``workers=None``: one process per CPU, at most 4, for :data:`AUTO_PROCESS_EPISODES`
    episodes or more on two CPUs or more, else one reader thread. (The cap is an estimate, not
    measured beyond 2 cores: the single writer spends ~120 us a step, a worker ~450, so about
    four workers keep it busy.)"""
    import os

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return min(cpus, 4) if cpus >= 2 and episodes >= AUTO_PROCESS_EPISODES else 1


def _episode_counts(sources: Sequence[Callable[[], EpisodeSource]]) -> list[tuple[int, bool]]:
    """Each source's ``(episodes, random_access)``, what :func:`plan_tasks` cuts into tasks."""
    out = []
    for make in sources:
        with make() as src:
            out.append((len(src.episode_keys()), src.random_access))
    return out


def start_early(sources: Sequence[Callable[[], EpisodeSource]], workers: int | None) -> None:
    """Start the worker processes now, where ``workers`` (``None``: by :func:`auto_workers`) will
    read on processes, so that their start overlaps what the caller does before
    :func:`ingest_sources`, such as creating the store. Called while this process runs a single
    thread (the CLI calls it before it opens the store), it forks them from itself
    (:func:`~ldp_data.sources._parallel.fork_workers`: nothing is imported again); else it starts
    their fork server (its imports, ~0.25-0.35 s of CPU, then run beside the caller's). Only a
    head start: the ingest starts workers anyway, and the store comes out the same. Forked
    workers that no ingest takes (the store could not be opened) wait, holding what they have
    read, until the next ``start_early`` lets them go or this process exits."""
    if workers is not None and workers < 2:
        return
    planned = _episode_counts(sources)
    if workers is None:
        workers = auto_workers(sum(n for n, _ in planned))
    if workers >= 2:
        from ldp_data.sources._parallel import fork_workers, plan_tasks, start_fork_server

        tasks = plan_tasks(planned, workers)
        if not fork_workers(sources, min(workers, max(len(tasks), 1)), tasks):
            start_fork_server(sources)


def _read_first(store: Store, sources: Sequence[Callable[[], EpisodeSource]], guessed: dict[str, Any]) -> list[Any]:
    """On a new store, before the workers start: read the first file's first episode here and work out from
    it the encodings the store's image streams will have (:meth:`Store.planned_frame_encodings`,
    into ``guessed``), so the workers start with them and compress from their first episode.
    Returns the feed's items for that episode (it, then its warnings), or ``[]`` — nothing to
    plan (no image streams), or the episode cannot be read — where the workers read it and the
    first word waits for it (:func:`_first_word`), so that an error is raised as before.

    Measured on 60 real 84x84 Lift renders (6.8k steps, 2 cores): the encodings were known
    0.38-0.40 s after the start instead of 0.42-0.61 s, when a worker had read the episode (the
    writer idle till then), and the workers never waited for them."""
    from ldp_data.sources._parallel import start_fork_server
    from ldp_data.store._prepare import prepare_episode

    start_fork_server(sources)  # no wait: its start overlaps this read (a no-op if start_early ran)
    try:
        with sources[0]() as src:
            prepared = prepare_episode(next(iter(src.iter_episodes_at([0]))))
            warnings = src.warnings
        planned = store.planned_frame_encodings(prepared.episode)
    except Exception:  # noqa: BLE001 - read again by a worker, whose error comes after the check's
        return []
    if not planned:
        return []
    guessed.update(planned)
    return [(0, prepared, []), (0, None, warnings)]


def _first_word(store: Store, feed: Generator[Any, None, None], guessed: dict[str, Any]) -> tuple[list[Any], BaseException | None]:
    """On a store without image streams, before the files are checked, where :func:`_read_first`
    did not read the first episode (it could not plan from it, or workers forked with their
    tasks by ``start_early`` were reading it already): take the workers' items up to it, work out from it the
    encodings its streams will have (:meth:`Store.planned_frame_encodings`, nothing written),
    and take one item more, which sends the workers that word (the feed tells them before it waits). The workers then compress while
    this thread checks the files, instead of waiting for the first append after it (measured:
    a core idle for 1.4 s of a 7.4 s ingest of 20k real steps). Returns the items taken and the
    error the feed raised, if any: it is raised only if the check finds nothing, whose own error
    comes first, as without workers."""
    ahead: list[Any] = []
    try:
        for item in feed:
            ahead.append(item)
            if item[1] is not None:
                guessed.update(store.planned_frame_encodings(item[1].episode))
                ahead.append(next(feed))
                break
    except StopIteration:
        pass
    except Exception as exc:  # noqa: BLE001 - raised after the check (ingest_sources)
        return ahead, exc
    return ahead, None


def _replay(ahead: list[Any], feed: Generator[Any, None, None]) -> Generator[Any, None, None]:
    """The items already taken from ``feed``, then the rest of it."""
    yield from ahead
    yield from feed


def _append_all(store: Store, command: str, args: dict[str, Any], summary: IngestSummary,
                on_episode: Callable[[Episode], None] | None,
                feed: Generator[tuple[int, PreparedEpisode | None, list[str]], None, None]) -> IngestSummary:
    """:func:`ingest_sources` once every file checked out: append what ``feed`` hands over."""
    before = store.snapshot()
    with store.operation(command, args) as op:
        try:
            started: set[int] = set()
            with contextlib.closing(feed), store.grouped_commits():  # stops the workers; commits the last group
                for s, prepared, warnings in feed:
                    if s not in started:
                        started.add(s)
                        summary.files += 1
                    if prepared is None:
                        for w in warnings:
                            summary.warn(w)
                        continue
                    ep = prepared.episode
                    summary.episodes_seen += 1
                    res = store.append_episode(prepared)
                    if res.duplicate:
                        summary.duplicates.append(
                            {"source": f"{ep.source_uri}:{ep.source_key}", "existing_id": res.duplicate_of}
                        )
                    else:
                        assert res.id is not None
                        summary.added.append(res.id)
                        summary.steps_added += ep.length
                    if on_episode:
                        on_episode(ep)
        except BaseException:
            store.rollback(before)
            raise
        op.summary.update({k: v for k, v in summary.as_dict().items() if not k.endswith("_ids")})
    return summary


def iter_factories(paths: Iterable[str], factory: Callable[[str], EpisodeSource]) -> list[Callable[[], EpisodeSource]]:
    """One factory per path. ``factory`` a top-level class or a ``functools.partial`` of one
    (not a lambda) makes them picklable, as ingest worker processes need."""
    import functools

    return [functools.partial(factory, p) for p in paths]
