"""Reading and preparing episodes beside the store's single writer, in source order.

An ingest is read → decode/resize → check + hash (:func:`~ldp_data.store.store.prepare_episode`)
→ compress + write + commit. Everything before the write needs no store, so it runs on workers
while the writer (the calling thread) appends what they hand over, strictly in source order: the
store comes out the same whatever the number of workers.

The work is cut into *tasks*, in order: one per episode for a source that can read an episode by
its position (:attr:`EpisodeSource.random_access`), one per file otherwise. Task ``t`` goes to
worker ``t % n``; each worker runs its tasks in order and puts their episodes on its own bounded
queue; the writer takes task ``t``'s episodes from queue ``t % n``. A worker is never more than
``QUEUE_DEPTH`` episodes ahead, or (a process) as many more as hold under ``HOLD_BYTES`` in all,
so memory stays bounded per worker, whatever the files' size.

``workers=0`` reads inline (no threads); ``1`` reads on one thread of this process (h5py
holds the GIL, hashing and zstd do not, so that alone overlaps reading with compressing);
``N >= 2`` reads on N processes: forked from this process by :func:`fork_workers` while it still
runs a single thread (``start_early``, before the store opens: what the CLI does), else from a
fork server, or spawned. The writer's state after that point (the store, zarr's I/O thread, open
files) is never inherited.
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing as mp
import os
import pickle
import queue
import sys
import threading
from collections.abc import Callable, Generator, Sequence
from typing import TYPE_CHECKING, Any

from ldp_data.errors import ConfigError

if TYPE_CHECKING:
    from ldp_data.sources.base import EpisodeSource
    from ldp_data.store._frames import FrameEncoding
    from ldp_data.store._prepare import PreparedEpisode

QUEUE_DEPTH = 2
HOLD_BYTES = 16 << 20
"""A worker process may run further ahead than ``QUEUE_DEPTH`` episodes while what it has
prepared and the writer has not taken stays under this many bytes (:class:`_Gate`): ~9 episodes
of 150 steps of two compressed 84x84 cameras; larger episodes go ``QUEUE_DEPTH`` at a time, as
before. The writer's check of the files comes first, and workers that stopped after
``QUEUE_DEPTH`` episodes left a core idle through it (1.4 s of a 7.4 s ingest of 20k real
steps). Measured on real renders, a worker's peak RSS at 6.8k / 20k / 41k steps: 105 / 143 /
146 MB (32 MB: 119 / 186 / 223 MB, no faster; none: ~93 MB, 8 % slower at 20k and 41k)."""
Task = tuple[int, list[int] | None]  # (source number, episode positions or None for all)


def plan_tasks(sources: Sequence[tuple[int, bool]], workers: int) -> list[Task]:
    """Tasks in source order from each source's ``(episodes, random_access)``: per episode where
    the source reads by position (and there are workers to share them), else per source."""
    tasks: list[Task] = []
    for s, (n, ra) in enumerate(sources):
        if ra and workers > 1:
            tasks.extend((s, [i]) for i in range(n))
        else:
            tasks.append((s, None))
    return tasks


def _pack_error(exc: BaseException) -> tuple[str, str, str, dict[str, Any]]:
    return (type(exc).__module__, type(exc).__qualname__, str(exc),
            {k: v for k, v in vars(exc).items() if _picklable(v)})


def _unpack_error(module: str, name: str, message: str, attrs: dict[str, Any]) -> BaseException:
    """The worker's exception, rebuilt without its ``__init__`` (LdpError subclasses format their
    message from several arguments): the same class, the same one-line message."""
    try:
        cls = importlib.import_module(module)
        for part in name.split("."):
            cls = getattr(cls, part)
        exc = cls.__new__(cls)  # type: ignore[operator]
        BaseException.__init__(exc, message)
        exc.__dict__.update(attrs)
        return exc  # type: ignore[no-any-return]
    except Exception:  # noqa: BLE001 - an exotic exception class: keep its text
        return RuntimeError(f"{name}: {message}")


def _picklable(v: Any) -> bool:
    try:
        pickle.dumps(v)
    except Exception:  # noqa: BLE001
        return False
    return True


def held_bytes(p: PreparedEpisode) -> int:
    """The bytes a prepared episode holds: its arrays and its compressed chunks."""
    return (sum(int(getattr(v, "nbytes", 0)) for v in p.episode.streams.values())
            + sum(len(c) for e in p.encoded.values() for c in e.chunks))


class _Gate:
    """How far a worker process runs ahead of the writer: ``QUEUE_DEPTH`` episodes whatever their
    size, more while they hold under :data:`HOLD_BYTES` in all. Shared by the worker (``enter``
    before it hands an episode over) and the writer (``leave`` once it took it)."""

    def __init__(self, ctx: Any) -> None:
        self.cond = ctx.Condition()
        self.held = ctx.Array("q", 2, lock=False)  # episodes and bytes handed over, not yet taken

    def enter(self, nbytes: int, stop: Any) -> bool:
        with self.cond:
            while not stop.is_set():
                n, b = self.held[0], self.held[1]
                if n < QUEUE_DEPTH or b + nbytes <= HOLD_BYTES:
                    self.held[0], self.held[1] = n + 1, b + nbytes
                    return True
                self.cond.wait(0.2)
        return False

    def leave(self, nbytes: int) -> None:
        with self.cond:
            self.held[0] -= 1
            self.held[1] -= nbytes
            self.cond.notify_all()


def _produce(factories: Sequence[Callable[[], EpisodeSource]], tasks: Sequence[Task], out: Any,
             stop: Any, encodings: Callable[[], dict[str, FrameEncoding]] | None = None,
             gate: _Gate | None = None, spellings: dict[str, str] | None = None) -> None:
    """Run ``tasks`` in order; put ``("ep", PreparedEpisode)`` items, then ``("end", warnings)``
    per task; on an error ``("error", packed)`` and return. ``encodings()``: the writer's frame
    encodings as last heard, to compress with (:func:`~ldp_data.store.store.prepare_episode`).
    ``gate``: how far ahead to run (else ``out``'s own bound). ``spellings``: the task names
    (:data:`ldp_data.tasks.TASK_SPELLINGS`, handed to worker processes so they need not import
    the task registry)."""
    from ldp_data.store._prepare import prepare_episode

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                out.put(item, timeout=0.2)
                return True
            except queue.Full:
                continue
        return False

    src: EpisodeSource | None = None
    current = -1
    try:
        for s, positions in tasks:
            if s != current:
                if src is not None:
                    src.close()
                src, current = factories[s](), s
            it = src.iter_episodes() if positions is None else src.iter_episodes_at(positions)
            for ep in it:
                prepared = prepare_episode(ep, encodings, spellings)
                if gate is not None and not gate.enter(held_bytes(prepared), stop):
                    return
                if not put(("ep", prepared)):
                    return
            if not put(("end", list(src.warnings))):
                return
    except BaseException as exc:  # noqa: BLE001 - handed to the writer, which raises it
        put(("error", exc if isinstance(out, queue.Queue) else _pack_error(exc)))  # a thread: the exception itself
    finally:
        if src is not None:
            src.close()


class _Heard:
    """A worker process's view of the writer's frame encodings: the latest it was sent.

    On a store that has none yet (a new one), the writer works them out from the first episode
    (:meth:`~ldp_data.store.store.Store.planned_frame_encodings`): usually it has read that
    episode itself and the workers start with them (``first``; ``base._read_first``), else it
    sends them, or an empty set, once it has heard back from its first task.
    A worker other than that task's waits for this first word before it compresses (its episode
    already read, checked and hashed): left raw, the episode would cost the writer its
    compression, ~6x the append of one that came compressed."""

    def __init__(self, inbox: Any, first: dict[str, FrameEncoding], stop: Any, first_task: bool) -> None:
        self.inbox, self.latest, self.stop = inbox, first, stop
        self.waiting = not first  # for the writer's first word
        self.free_pass = first_task  # the writer's first task must not wait: its episode makes them

    def __call__(self) -> dict[str, FrameEncoding]:
        if self.waiting:
            if self.free_pass:
                self.free_pass = False
            else:
                while not self.stop.is_set():  # a stopped writer: the episode stays raw, and is not sent
                    try:
                        self.latest, self.waiting = self.inbox.get(timeout=0.2), False
                        break
                    except queue.Empty:
                        continue
        with contextlib.suppress(queue.Empty):
            while True:
                self.latest, self.waiting = self.inbox.get_nowait(), False
        return self.latest


def _context(factories: Sequence[Callable[[], EpisodeSource]]) -> Any:
    """Where worker processes come from when :func:`fork_workers` did not fork them from the
    writer while it was single-threaded: a fork server where the platform has one, else spawn.

    A spawned worker imports what it needs afresh (~0.33 s of CPU each; ~0.75 s while that
    included zarr and the store), the same import on both cores at once while the writer checks
    the files. The fork server is one process that imports it (and the caller's main module)
    once; each worker is then forked from it, a few milliseconds. Like spawn, it never forks the
    writer itself, whose threads by now (zarr's I/O loop, the decode pool) a fork would copy
    mid-step.
    Its preload takes effect when the server starts, on the first ingest of this process; later
    ones reuse that server."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["__main__", *_worker_modules(factories)])
    return ctx


def _worker_modules(factories: Sequence[Callable[[], EpisodeSource]]) -> list[str]:
    """What a worker process needs imported: ``_prepare``, this module and the sources' modules
    (not ``ldp_data.tasks``: task names come with the tasks)."""
    modules = ["ldp_data.store._prepare", __name__]
    for f in factories:
        mod = getattr(getattr(f, "func", f), "__module__", None)
        if isinstance(mod, str) and mod not in modules and mod != "__main__":
            modules.append(mod)
    return modules


def _exit_with_the_writer() -> None:
    """In a worker process: exit at once if the writer dies (killed before it could say stop).
    A worker waits on the writer in several places — for room to hand an episode over, for the
    first word, at exit for its queue's pipe to drain — and would otherwise wait for ever. It
    holds nothing the writer needs: the store is the writer's to recover."""
    parent = mp.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()  # returns when the writer's end of the sentinel pipe closes
        os._exit(1)

    threading.Thread(target=watch, name="ldp-ingest-watch", daemon=True).start()


class _Workers:
    """``n`` worker processes from ``ctx`` (forked from the writer by :func:`fork_workers`, or
    from :func:`_context`), each with its queue, gate and inbox. Each waits for its work as the
    first item of its inbox (:meth:`hand`), or ``None`` (not needed: exit). ``handed``: what
    they were given, if anything yet."""

    def __init__(self, ctx: Any, n: int) -> None:
        self.handed: tuple[bytes, list[Task], bool] | None = None
        self.stop = ctx.Event()
        self.queues = [ctx.Queue() for _ in range(n)]  # bounded by the gates
        self.gates = [_Gate(ctx) for _ in range(n)]
        self.inboxes = [ctx.Queue() for _ in range(n)]
        self.procs = [ctx.Process(target=_worker_main, args=(self.queues[w], self.stop, self.gates[w], self.inboxes[w]),
                                  name=f"ldp-ingest-{w}", daemon=True) for w in range(n)]

    def hand(self, blob: bytes, tasks: list[Task], heard: dict[str, FrameEncoding], listen: bool) -> None:
        """Give the workers their work: worker ``w`` tasks ``w, w + n, ...`` of ``tasks``, the
        encodings heard so far, and whether to listen for more on the inbox."""
        from ldp_data.tasks import TASK_SPELLINGS

        n = len(self.procs)
        for w, box in enumerate(self.inboxes):
            box.put((blob, tasks[w::n], heard, w == 0, TASK_SPELLINGS, listen))
        self.handed = (blob, tasks, listen)

    def release(self) -> None:
        """Tell the workers they are not needed (stop what they were handed), and wait for them to go."""
        self.stop.set()
        for box in self.inboxes:
            box.put(None)
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
        for box in self.inboxes:
            box.close()


def _worker_main(out: Any, stop: Any, gate: _Gate, inbox: Any) -> None:
    """A worker process: wait for its work (:meth:`_Workers.hand`), then run it."""
    _exit_with_the_writer()
    job = inbox.get()
    if job is None:
        return
    factories, tasks, first, first_task, spellings, listen = job
    heard = _Heard(inbox, first or {}, stop, first_task) if listen else None
    _produce(pickle.loads(factories), tasks, out, stop, heard, gate, spellings)
    if stop.is_set():  # the writer stopped listening: exit without flushing what it will not read
        out.cancel_join_thread()


_FORKED: _Workers | None = None


def can_fork_now() -> bool:
    """Whether worker processes may be forked from this process now: on Linux, while it runs no
    thread but its main one (a thread that held a lock at the fork, h5py's or zarr's, would hold
    it for ever in the child). Native pools such as OpenBLAS's are not Python threads and mend
    themselves at a fork."""
    return (sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods()
            and threading.active_count() == 1)


def fork_workers(factories: Sequence[Callable[[], EpisodeSource]], n: int, tasks: list[Task]) -> bool:
    """Fork ``n`` worker processes from this process now, while it is single-threaded
    (:func:`can_fork_now`), and hand them ``tasks`` (the ingest's, :func:`plan_tasks`) for the
    next ingest to take (:func:`prepared_episodes` with the same work); returns whether it did.
    They inherit what this process has imported, the workers' modules first imported here (the
    writer needs them too), so no process imports them again: a fork server spends ~0.25-0.3 s
    of CPU on that, ~6 % of an ingest of 6.8k real steps on two cores (in the CLI mostly on a
    core that would idle while the writer imports zarr: there the ingest of 6.8k real steps took
    0.96-0.99x the time, of 20k 1.00x). No fork server process and no resource tracker stay
    beside them. Workers forked earlier and not taken are let go.

    They get no encodings yet: they read, check and hash their first episodes while the writer
    opens the store, and compress once it sends the encodings (the first task's episode, from
    which the writer plans them, comes raw: :func:`~ldp_data.sources.base._first_word`). Handed
    their tasks only once the ingest starts, they idled: one core for the first ~0.2 s of an
    ingest of 6.8k real steps."""
    global _FORKED
    if _FORKED is not None:
        _FORKED.release()
        _FORKED = None
    if n < 2 or not can_fork_now():
        return False
    for mod in _worker_modules(factories):
        importlib.import_module(mod)
    try:
        blob = pickle.dumps(list(factories))  # before the fork: pickling may import
    except Exception:  # noqa: BLE001 - they cannot go to processes: the ingest says so (_feed)
        return False
    from ldp_data.tasks import TASK_SPELLINGS  # noqa: F401 - imported once, here, for hand()

    if not can_fork_now():  # an import started a thread
        return False
    forked = _Workers(mp.get_context("fork"), n)
    for p in forked.procs:
        p.start()
    forked.hand(blob, tasks, {}, True)
    _FORKED = forked
    return True


def forked_tasks() -> list[Task] | None:
    """The tasks the workers :func:`fork_workers` started were handed, if they are there."""
    return _FORKED.handed[1] if _FORKED is not None and _FORKED.handed is not None else None


def _take_forked(n: int, blob: bytes, tasks: list[Task], listen: bool) -> _Workers | None:
    """The workers :func:`fork_workers` started, for an ingest of ``tasks`` on ``n`` workers: if
    they are ``n``, alive, and were handed exactly this work (else they are let go)."""
    global _FORKED
    forked, _FORKED = _FORKED, None
    if forked is not None and not (len(forked.procs) == n and all(p.is_alive() for p in forked.procs)
                                   and forked.handed == (blob, tasks, listen)):
        forked.release()
        forked = None
    return forked


def start_fork_server(factories: Sequence[Callable[[], EpisodeSource]]) -> None:
    """Start the fork server :func:`_context` uses, with its preload, without waiting for it
    (not where :func:`fork_workers` has started the workers)."""
    if _FORKED is None and _context(factories).get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


def prepared_episodes(factories: Sequence[Callable[[], EpisodeSource]], tasks: list[Task], workers: int,
                      encodings: Callable[[], dict[str, FrameEncoding]] | None = None,
                      ) -> Generator[tuple[int, PreparedEpisode | None, list[str]], None, None]:
    """Start the workers now; the generator returned yields ``(source number, prepared episode,
    [])`` in task order, and ``(source, None, warnings)`` when a task ends. Closing it (or
    leaving a ``contextlib.closing`` block) stops the workers. Started before the caller checks
    its files, worker processes spend their start-up beside that check.

    ``encodings`` (the writer's :meth:`~ldp_data.store.store.Store.frame_encodings`) is asked
    before the workers start and again each time the caller comes back for an episode (it has
    appended the last one, which may have made new streams); worker processes are sent what
    changed. Worker processes then hand over those streams compressed; inline reading
    (``workers=0``) and the one reader thread (``1``) leave compression to the writer."""
    if workers < 0:
        raise ConfigError(f"--workers: must be 0 or more, got {workers}")
    gen = _feed(factories, tasks, workers, encodings)
    next(gen)  # runs up to the workers' start
    return gen


def _start(procs: Sequence[Any]) -> Callable[..., None]:
    """Start ``procs`` on a thread; returns what waits for that (and raises what starting them
    raised, unless told not to). A process from the fork server starts only once the server has
    imported what the workers need (~0.25 s after it was asked to start): the writer checks the
    files meanwhile instead of waiting (measured on 60 real renders: the check began 0.06-0.14 s
    sooner)."""
    errors: list[BaseException] = []

    def run() -> None:
        try:
            for p in procs:
                p.start()
        except BaseException as exc:  # noqa: BLE001 - raised by the writer, when it waits for them
            errors.append(exc)

    thread = threading.Thread(target=run, name="ldp-ingest-start", daemon=True)
    thread.start()

    def wait(raise_error: bool = True) -> None:
        thread.join()
        if errors and raise_error:
            raise errors[0]

    return wait


def _feed(factories: Sequence[Callable[[], EpisodeSource]], tasks: list[Task], workers: int,
          encodings: Callable[[], dict[str, FrameEncoding]] | None,
          ) -> Generator[tuple[int, PreparedEpisode | None, list[str]], None, None]:
    """:func:`prepared_episodes`' generator: its first item (``None``-filled) marks the workers started."""
    from ldp_data.store._prepare import prepare_episode

    if workers == 0:
        yield -1, None, []

        for s, positions in tasks:
            with factories[s]() as src:
                for ep in (src.iter_episodes() if positions is None else src.iter_episodes_at(positions)):
                    yield s, prepare_episode(ep), []
                yield s, None, list(src.warnings)
        return
    n = min(workers, max(len(tasks), 1))
    heard: dict[str, FrameEncoding] = encodings() if encodings is not None else {}
    told = bool(heard)  # workers that start with no encodings wait for the first word (_Heard)
    inboxes: list[Any] = []
    spent: list[Any] = []  # the inboxes sent to: not waited on at exit
    gates: list[_Gate] = []
    if n == 1:
        stop: Any = threading.Event()
        queues: list[Any] = [queue.Queue(maxsize=QUEUE_DEPTH)]
        # the one reader thread leaves compressing to the writer, which spreads it over threads
        # (measured: a reader thread that also compressed made the ingest 1.3x slower)
        procs: list[Any] = [threading.Thread(target=_produce, args=(factories, tasks, queues[0], stop),
                                             name="ldp-ingest-reader", daemon=True)]
    else:
        try:
            blob = pickle.dumps(list(factories))
        except Exception as exc:  # noqa: BLE001
            raise ConfigError(f"--workers {workers}: the sources cannot be handed to worker processes "
                              f"({type(exc).__name__}: {exc}); use --workers 1") from None
        listen = encodings is not None
        pool = _take_forked(n, blob, tasks, listen)
        if pool is None:
            pool = _Workers(_context(factories), n)
            pool.hand(blob, tasks, heard, listen)
        elif heard:  # forked with these tasks and no encodings (start_early): these are the first word
            for box in pool.inboxes:
                box.put(heard)
        stop, queues, gates, procs = pool.stop, pool.queues, pool.gates, pool.procs
        inboxes = pool.inboxes if listen else [None] * n
        spent = pool.inboxes
    started = _start([p for p in procs if p.ident is None])
    try:
        yield -1, None, []
        started()
        for t, (s, _) in enumerate(tasks):
            q, proc = queues[t % n], procs[t % n]
            while True:
                try:
                    kind, value = q.get(timeout=1.0)
                except queue.Empty:
                    if not proc.is_alive():
                        raise RuntimeError(f"ingest worker {proc.name} ended without a result "
                                           f"(exit code {getattr(proc, 'exitcode', None)})") from None
                    continue
                if kind not in ("ep", "end"):
                    raise value if isinstance(value, BaseException) else _unpack_error(*value)
                if kind == "ep" and gates:
                    gates[t % n].leave(held_bytes(value))
                yield (s, value, []) if kind == "ep" else (s, None, value)
                if encodings is not None:
                    now = encodings()
                    if now != heard or not told:  # a stream was made (or a guess corrected), or the first word
                        heard, told = now, True
                        for box in inboxes:
                            if box is not None:
                                box.put(now)
                if kind == "end":
                    break
    finally:
        started(raise_error=False)
        stop.set()
        for box in spent:  # a worker that has ended reads no more: do not wait on its pipe at exit
            if box is not None:
                box.cancel_join_thread()
        for q in queues:  # unblock workers waiting to put
            with contextlib.suppress(Exception):
                while True:
                    q.get_nowait()
        for p in procs:
            if p.ident is None:
                continue  # never started (starting an earlier one failed)
            p.join(timeout=5)
            if p.is_alive() and hasattr(p, "terminate"):
                p.terminate()
                p.join(timeout=5)
