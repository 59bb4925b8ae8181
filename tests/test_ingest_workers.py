"""Ingest with workers (``ingest robomimic --workers N``): the store is the same as a serial
ingest — the same episodes in the same order with the same content hashes and bytes — and a bad
file still fails the whole command with one line naming file, episode and field."""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from ldp_data.errors import SourceFieldError
from ldp_data.sources import _parallel
from ldp_data.sources.base import ingest_sources, iter_factories
from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
from ldp_data.store import Store
from ldp_data.testing.synthetic import write_robomimic

from .helpers import assert_one_line_error, run_cli, store_fingerprint


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    d = tmp_path_factory.mktemp("workers")
    return [write_robomimic(d / "a.hdf5", n_demos=5, length=[7, 12, 9, 3, 10], image_size=16, seed=1,
                            masks={"train": [0, 2, 4]}),
            write_robomimic(d / "b.hdf5", n_demos=3, length=8, image_size=16, seed=2)]


@pytest.fixture(scope="module")
def serial(files: list[Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, tuple[list[tuple[str, str, int]], str]]:
    store = tmp_path_factory.mktemp("serial") / "serial.zarr"
    return _ingest(files, store, 0), _contents(store)


def _ingest(files: list[Path], store: Path, workers: int, fpc: int = 4, **create_kw: int) -> dict:
    factories = iter_factories([str(f) for f in files], functools.partial(RobomimicSource, options=RobomimicOptions()))
    with Store.create(store, frames_per_chunk=fpc, **create_kw) as st:
        return ingest_sources(st, factories, command="ingest robomimic", args={}, workers=workers).as_dict()


def _contents(store: Path) -> tuple[list[tuple[str, str, int]], str]:
    with Store.open(store) as st:
        rows = [(r.source_key, r.content_hash, r.length) for r in st.episodes()]
    return rows, store_fingerprint(store)


@pytest.mark.parametrize("workers", [1, 3])
def test_workers_give_the_serial_store(files: list[Path], serial: tuple, tmp_path: Path, workers: int) -> None:
    """1: one reader thread; 3: three processes sharing 8 demos of 2 files (uneven on purpose)."""
    summary, (want_rows, want_fp) = serial
    par = _ingest(files, tmp_path / "par.zarr", workers)
    assert par["added"] == summary["added"] == 8 and par["steps_added"] == summary["steps_added"]
    assert par["files"] == 2
    rows, fp = _contents(tmp_path / "par.zarr")
    assert [r[0] for r in rows] == [f"data/demo_{i}" for i in range(5)] + [f"data/demo_{i}" for i in range(3)]
    assert rows == want_rows
    assert fp == want_fp  # every record, spec and committed step of every stream


def test_workers_frames_bit_exact(files: list[Path], tmp_path: Path) -> None:
    _ingest(files, tmp_path / "s.zarr", 2)
    with Store.open(tmp_path / "s.zarr") as st, h5py.File(files[0]) as f:
        for rec in st.episodes()[:5]:
            demo = rec.source_key.split("/")[1]
            got = st.read_episode(rec.id, ["obs/agentview_image"])["obs/agentview_image"]
            want = np.concatenate([f["data"][demo]["obs"]["agentview_image"][()],
                                   f["data"][demo]["next_obs"]["agentview_image"][-1:]])
            assert np.array_equal(got, want)


def test_a_bad_demo_in_a_worker_fails_the_whole_ingest(files: list[Path], tmp_path: Path) -> None:
    bad = tmp_path / "bad.hdf5"
    write_robomimic(bad, n_demos=4, length=6, image_size=16, seed=3)
    _corrupt_frames(bad, "demo_2")
    for workers in (1, 2):
        with pytest.raises(SourceFieldError, match=r"bad\.hdf5: data/demo_2|bad\.hdf5: demo_2: data: cannot be read"):
            _ingest([files[1], bad], tmp_path / f"w{workers}.zarr", workers)
        assert not (tmp_path / f"w{workers}.zarr").exists()  # a failed first ingest leaves nothing


def _corrupt_frames(path: Path, demo: str) -> None:
    """Rewrite ``demo``'s agentview frames as one gzip chunk and spoil its deflate stream: the
    file's check reads no frames, a worker reading the demo does."""
    name = f"data/{demo}/obs/agentview_image"
    with h5py.File(path, "a") as f:
        frames = f[name][()]
        del f[name]
        info = f.create_dataset(name, data=frames, compression="gzip", chunks=frames.shape).id.get_chunk_info(0)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + 8)
        fh.write(b"\xff" * 64)


@pytest.mark.slow
def test_cli_workers(files: list[Path], serial: tuple, tmp_path: Path) -> None:
    a = tmp_path / "a.zarr"
    proc = run_cli("ingest", "robomimic", *map(str, files), "--store", str(a), "--workers", "2", "--json", check=True)
    assert '"added": 8' in proc.stdout
    assert _contents(a)[0] == serial[1][0]  # the CLI's options are the defaults _ingest uses
    proc = run_cli("ingest", "robomimic", str(files[0]), "--store", str(tmp_path / "c.zarr"), "--workers", "-1")
    assert_one_line_error(proc, "--workers")


@pytest.mark.slow
def test_aloha_workers_one_file_each(tmp_path: Path) -> None:
    """ALOHA keeps one episode per file: workers share the files; a JPEG that fails to decode in
    a worker process is still one line naming file and field, and the store is left as it was."""
    from ldp_data.sources.aloha import AlohaOptions, AlohaSource
    from ldp_data.testing.aloha import write_act_episode_file

    d = tmp_path / "eps"
    d.mkdir()
    for i in range(3):
        write_act_episode_file(d / f"episode_{i}.hdf5", length=5 + i, cameras=("cam_high",), compress=True, sim=False, seed=i)
    factories = iter_factories([str(d / f"episode_{i}.hdf5") for i in range(3)],
                               functools.partial(AlohaSource, options=AlohaOptions(image_size=(16, 16))))
    got = {}
    for w in (0, 2):
        with Store.create(tmp_path / f"w{w}.zarr") as st:
            ingest_sources(st, factories, command="ingest aloha", args={}, workers=w)
        got[w] = _contents(tmp_path / f"w{w}.zarr")
    assert got[0] == got[2] and len(got[0][0]) == 3
    with h5py.File(d / "episode_2.hdf5", "a") as f:  # as test_aloha_source's corrupt-jpeg case
        ds = f["/observations/images/cam_high"]
        row = ds[3]
        row[2:200] = 0x5A  # the start marker stays; the headers after it are garbage
        ds[3] = row
    proc = run_cli("ingest", "aloha", str(d), "--store", str(tmp_path / "w0.zarr"), "--image-size", "16", "--workers", "2")
    assert_one_line_error(proc, "episode_2.hdf5", "/observations/images/cam_high: row 3: cannot decode JPEG")
    assert _contents(tmp_path / "w0.zarr") == got[0]


def _chunk_files(store: Path) -> dict[str, bytes]:
    """Every image chunk / shard file of a store, by path inside it."""
    return {str(p.relative_to(store)): p.read_bytes()
            for p in sorted((store / "data").rglob("*")) if p.is_file() and "/c/" in str(p) and "image" in str(p)}


@pytest.mark.parametrize("workers", [1, 3])
def test_workers_hand_over_compressed_frames(files: list[Path], tmp_path: Path, workers: int,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """The default layout (one frame per chunk): worker processes compress the frames of streams
    the store already has, and the writer places their chunks as they are (the reader thread of
    ``workers=1`` leaves compressing to the writer). The chunk files are byte for byte those of a
    serial ingest, and frames read back equal the source's: into a new store (where the first
    episode comes raw: it makes the streams) and into one that has the streams (where every
    episode comes compressed)."""
    placed = _count_placed(monkeypatch)
    for name, w in (("serial.zarr", 0), ("par.zarr", workers)):
        _ingest(files[:1], tmp_path / name, w, fpc=1, steps_per_shard=16)  # shards fill mid-episode
        first = len(placed)
        _ingest_more(files[1:], tmp_path / name, w)
        if w == 0:
            assert placed == []
    if workers == 3:
        # a, into a new store: only its first episode comes raw (the writer reads it and works out
        # the streams' encodings from it; the workers start with them), the others compressed
        # (12, 9, 3, 10 steps and a final observation, both cameras)
        assert placed[:first] == [13, 13, 10, 10, 4, 4, 11, 11]
        assert placed[first:] == [9] * 6  # b: 3 episodes of 8 steps and a final observation
    else:
        assert placed == []
    want = _chunk_files(tmp_path / "serial.zarr")
    assert len(want) >= 8 and _chunk_files(tmp_path / "par.zarr") == want
    assert _contents(tmp_path / "par.zarr") == _contents(tmp_path / "serial.zarr")
    with Store.open(tmp_path / "par.zarr") as st, h5py.File(files[1]) as f:
        assert st.n_episodes == 8
        for rec in st.episodes()[5:]:
            demo = rec.source_key.split("/")[1]
            got = st.read_episode(rec.id, ["obs/robot0_eye_in_hand_image"])["obs/robot0_eye_in_hand_image"]
            want_frames = np.concatenate([f["data"][demo]["obs"]["robot0_eye_in_hand_image"][()],
                                          f["data"][demo]["next_obs"]["robot0_eye_in_hand_image"][-1:]])
            assert np.array_equal(got, want_frames)


def _count_placed(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The sizes of the runs of finished chunks the writer places as they came (compressed by a
    worker), in order, recorded as they are placed."""
    from ldp_data.store import _direct

    placed: list[int] = []
    place = _direct.DirectAppender._place

    def counting(self: _direct.DirectAppender, chunks: tuple[bytes, ...], flush: bool) -> None:
        placed.append(len(chunks))
        place(self, chunks, flush)

    monkeypatch.setattr(_direct.DirectAppender, "_place", counting)
    return placed


def _ingest_more(files: list[Path], store: Path, workers: int) -> dict:
    factories = iter_factories([str(f) for f in files], functools.partial(RobomimicSource, options=RobomimicOptions()))
    with Store.open(store, "a") as st:
        return ingest_sources(st, factories, command="ingest robomimic", args={}, workers=workers).as_dict()


def test_encoded_rows_fall_back_to_raw_where_they_do_not_fit(tmp_path: Path) -> None:
    """Chunks made with another encoding than the array's are decoded and compressed again, and
    a stream of another dtype or row shape is not compressed by a worker at all."""
    from ldp_data.episode import Episode
    from ldp_data.store._direct import FrameEncoding
    from ldp_data.store.store import prepare_episode

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (6, 8, 8, 3), dtype=np.uint8)

    def ep(i: int, img: np.ndarray) -> Episode:
        return Episode(streams={"obs/agentview_image": img, "action": np.zeros((len(img), 2), np.float32) + i},
                       source_kind="test", source_uri="mem", source_key=f"ep{i}")

    with Store.create(tmp_path / "s.zarr") as st:
        st.append_episode(ep(0, frames))
        enc = st.frame_encodings()["obs/agentview_image"]
        other = FrameEncoding(enc.dtype, enc.row_shape, 9)  # plain zstd at another level
        p = prepare_episode(ep(1, frames[::-1].copy()), {"obs/agentview_image": other})
        assert "obs/agentview_image" in p.encoded and "obs/agentview_image" not in p.episode.streams
        st.append_episode(p)
        wrong = prepare_episode(ep(2, frames[:, :4]), {"obs/agentview_image": enc})
        assert wrong.encoded == {}  # left raw: the writer refuses it with its own message
        with pytest.raises(Exception, match="per-step shape"):
            st.append_episode(wrong)
        only = prepare_episode(Episode(streams={"obs/agentview_image": frames}, source_kind="test",
                                       source_uri="mem", source_key="ep3"), {"obs/agentview_image": enc})
        assert only.encoded == {}  # nothing else would carry the episode's length
    with Store.open(tmp_path / "s.zarr") as st:
        assert st.n_episodes == 2
        got = st.read_episode(1, ["obs/agentview_image"])["obs/agentview_image"]
        assert np.array_equal(got, frames[::-1])
        assert st.episode(1).streams == sorted(["obs/agentview_image", "action"])


def test_a_file_that_changes_between_the_plan_and_the_check_is_refused(files: list[Path], tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """With worker processes the episodes are planned before the files are checked (so the
    workers start meanwhile): a file whose episodes differ between the two reads is refused, and
    nothing is written."""
    from ldp_data.errors import SourceError

    keys = RobomimicSource.episode_keys
    calls = {"n": 0}

    def shifting(self: RobomimicSource) -> list[str]:
        calls["n"] += 1
        return keys(self)[:-1] if calls["n"] == 1 else keys(self)

    monkeypatch.setattr(RobomimicSource, "episode_keys", shifting)
    with pytest.raises(SourceError, match=r"a\.hdf5: changed while it was being checked"):
        _ingest(files, tmp_path / "s.zarr", 2, fpc=1)
    assert not (tmp_path / "s.zarr").exists()  # a failed first ingest leaves nothing


def test_a_worker_starts_without_zarr_or_the_store() -> None:
    """What a worker process imports (the source, ``_prepare``, ``_parallel``) leaves zarr, the
    store and the task registry (pydantic) out: ~0.4 s and ~0.12 s of CPU less before each
    ingest's first episode. Worker processes come from a fork server that has imported them
    once; task names come with their tasks."""
    import subprocess
    import sys

    code = ("import sys, ldp_data.sources.robomimic, ldp_data.store._prepare, ldp_data.sources._parallel as p\n"
            "bad = sorted(m for m in sys.modules if m in ('zarr', 'pydantic', 'ldp_data.tasks')\n"
            "             or m.startswith(('zarr.', 'pydantic.', 'ldp_data.store.store', 'ldp_data.models')))\n"
            "print(bad)\n"
            "import functools\n"
            "from ldp_data.sources.robomimic import RobomimicSource\n"
            "ctx = p._context([functools.partial(RobomimicSource, 'x.hdf5')])\n"
            "print(ctx.get_start_method())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == "[]", out
    import multiprocessing as mp

    assert out[1] == ("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")


def test_gzip_frames_are_inflated_by_zlib_ng() -> None:
    """The ingest's inflate is zlib-ng's (a dependency: ~2x zlib on 84x84 renders), and it gives
    zlib's bytes."""
    import zlib

    from ldp_data.sources import robomimic

    assert robomimic._inflate.__module__.startswith("zlib_ng"), robomimic._inflate
    data = np.random.default_rng(0).integers(0, 8, 100_000, dtype=np.uint8).tobytes()
    for level in (1, 4, 9):
        assert robomimic._inflate(zlib.compress(data, level)) == data


def test_workers_on_a_new_store_without_image_streams(files: list[Path], tmp_path: Path) -> None:
    """Workers on a new store wait for the writer's first word before compressing; with no
    image streams that word is an empty set of encodings, and the ingest goes on (the same
    store as a serial one), instead of waiting for encodings that never come."""
    opts = RobomimicOptions(obs_keys=["object", "robot0_eef_pos"])
    stores = {}
    for w in (0, 3):
        factories = iter_factories([str(f) for f in files], functools.partial(RobomimicSource, options=opts))
        with Store.create(tmp_path / f"w{w}.zarr") as st:
            out = ingest_sources(st, factories, command="ingest robomimic", args={}, workers=w)
            assert st.frame_encodings() == {} and len(out.added) == 8
        stores[w] = _contents(tmp_path / f"w{w}.zarr")
    assert stores[3] == stores[0] and len(stores[0][0]) == 8


@pytest.mark.parametrize("layout", [{}, {"image_codec": "zstd:3"}, {"image_codec": "none"},
                                    {"frames_per_chunk": 4, "steps_per_shard": 16}])
def test_planned_frame_encodings_are_those_the_first_append_makes(files: list[Path], tmp_path: Path,
                                                                  layout: dict) -> None:
    """Workers on a new store compress with encodings worked out from the first episode before
    the files are checked (nothing written then); they are those the first append gives the
    streams — a dictionary where it pays, plain zstd, raw, or none at all for chunks of several
    frames."""
    from ldp_data.store._prepare import prepare_episode

    with RobomimicSource(str(files[0]), options=RobomimicOptions()) as src:
        prepared = prepare_episode(next(iter(src.iter_episodes_at([0]))))
    with Store.create(tmp_path / "s.zarr", **layout) as st:
        guess = st.planned_frame_encodings(prepared.episode)
        assert st.n_episodes == 0 and not any(k.startswith("obs/") for k in st.info.streams)
        st.append_episode(prepared)
        assert guess == st.frame_encodings()
        assert bool(guess) == (layout.get("frames_per_chunk", 1) == 1)
        assert st.planned_frame_encodings(prepared.episode) == {}  # its streams exist now


def test_the_writer_reads_a_new_store_s_first_episode_and_the_workers_the_rest(
        files: list[Path], serial: tuple, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """On a new store with image streams, the writer reads the first file's first episode itself,
    before the workers start, and they start with the encodings worked out from it: it reads
    nothing else, no episode is read twice (the store is the serial one), and every other
    episode comes compressed."""

    read: list[tuple[str, list[int]]] = []  # this process's reads: the worker processes' are their own
    real = RobomimicSource.iter_episodes_at

    def recording(self: RobomimicSource, positions: list[int]):  # type: ignore[no-untyped-def]
        read.append((Path(self.path).name, list(positions)))
        return real(self, positions)

    monkeypatch.setattr(RobomimicSource, "iter_episodes_at", recording)
    placed = _count_placed(monkeypatch)
    _ingest(files, tmp_path / "par.zarr", 2, fpc=1)
    assert read == [(files[0].name, [0])]
    assert len(placed) == 2 * 7  # the 7 episodes after the first, two cameras each
    _ingest(files, tmp_path / "serial.zarr", 0, fpc=1)
    assert _contents(tmp_path / "par.zarr") == _contents(tmp_path / "serial.zarr")


def test_the_check_s_error_comes_before_a_worker_s(tmp_path: Path) -> None:
    """On a new store the writer reads the first episode before it checks the files, or, where it
    cannot, takes it from the workers. A worker error met there (a corrupt frame of demo_0, which
    the check does not read) waits: the check's own error (NaN actions in demo_1) is the one
    reported, as without workers."""
    bad = tmp_path / "bad.hdf5"
    write_robomimic(bad, n_demos=3, length=6, image_size=16, seed=4)
    with h5py.File(bad, "a") as f:
        f["data/demo_1/actions"][2, 0] = np.nan
    _corrupt_frames(bad, "demo_0")
    for workers in (0, 2):
        with pytest.raises(SourceFieldError, match=r"bad\.hdf5: demo_1: actions: NaN/inf at step 2"):
            _ingest([bad], tmp_path / f"w{workers}.zarr", workers)
        assert not (tmp_path / f"w{workers}.zarr").exists()


@pytest.mark.parametrize("threshold", [1, 1000])
def test_auto_workers(files: list[Path], serial: tuple, tmp_path: Path, threshold: int,
                      monkeypatch: pytest.MonkeyPatch) -> None:
    """``workers=None`` (the CLI's default): processes from AUTO_PROCESS_EPISODES episodes on,
    one reader thread below; the same store either way."""
    import os

    from ldp_data.sources import base

    cpus = len(os.sched_getaffinity(0))
    assert base.auto_workers(base.AUTO_PROCESS_EPISODES - 1) == 1
    assert base.auto_workers(base.AUTO_PROCESS_EPISODES) == (min(cpus, 4) if cpus >= 2 else 1)
    monkeypatch.setattr(base, "AUTO_PROCESS_EPISODES", threshold)
    used: list[int] = []
    real = _parallel.prepared_episodes
    monkeypatch.setattr(_parallel, "prepared_episodes", lambda f, t, w, e=None: (used.append(w), real(f, t, w, e))[1])
    _ingest(files, tmp_path / "auto.zarr", None)  # type: ignore[arg-type]
    assert used == [base.auto_workers(8)]
    assert _contents(tmp_path / "auto.zarr") == serial[1]


def test_start_early_in_a_threaded_process_only_starts_the_fork_server(files: list[Path], serial: tuple,
                                                                     tmp_path: Path) -> None:
    """Called where another thread runs, ``start_early`` forks nothing (a thread may hold a lock
    the child would need): it starts the workers' fork server, and the ingest then uses it and
    gives the serial store. A file that is not there fails there, with the ingest's own
    one-line error."""
    import threading

    from ldp_data.errors import SourceError
    from ldp_data.sources.base import start_early

    factories = iter_factories([str(f) for f in files], functools.partial(RobomimicSource, options=RobomimicOptions()))
    done = threading.Event()
    other = threading.Thread(target=done.wait, daemon=True)
    other.start()
    try:
        assert not _parallel.can_fork_now()
        start_early(factories, 2)
        assert _parallel._FORKED is None
        start_early(factories, None)  # 8 demos: one reader thread, nothing to start
        with Store.create(tmp_path / "early.zarr", frames_per_chunk=4) as st:
            ingest_sources(st, factories, command="ingest robomimic", args={}, workers=2)
    finally:
        done.set()
        other.join()
    assert _contents(tmp_path / "early.zarr") == serial[1]
    with pytest.raises(SourceError, match=r"nope\.hdf5: no such file"):
        start_early(iter_factories([str(tmp_path / "nope.hdf5")], RobomimicSource), None)


def test_sources_that_do_not_pickle_are_refused_for_processes(files: list[Path], tmp_path: Path) -> None:
    """Factories that cannot go to worker processes (a lambda): ``start_early`` forks nothing
    and raises nothing, and the ingest refuses them with one line that says what to do."""
    from ldp_data.errors import ConfigError
    from ldp_data.sources.base import start_early

    factories = [lambda f=f: RobomimicSource(str(f), options=RobomimicOptions()) for f in files]
    start_early(factories, 2)
    assert _parallel._FORKED is None
    with Store.create(tmp_path / "s.zarr") as st, \
            pytest.raises(ConfigError, match=r"cannot be handed to worker processes .*; use --workers 1"):
        ingest_sources(st, factories, command="ingest robomimic", args={}, workers=2)


_EARLY_INGEST = """
import functools, json, os, sys, threading
from ldp_data.sources import _parallel
from ldp_data.sources.base import ingest_sources, iter_factories, start_early
from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource

def children():
    me = os.getpid()
    out = set()
    for t in os.listdir(f"/proc/{me}/task"):
        with open(f"/proc/{me}/task/{t}/children") as fh:
            out |= {int(c) for c in fh.read().split()}
    return sorted(out)

if __name__ == "__main__":
    store, mode, early, workers, *files = sys.argv[1:]
    factories = iter_factories(files, functools.partial(RobomimicSource, options=RobomimicOptions()))
    from ldp_data.store import Store  # as the CLI does: the store imported, not yet opened
    start_early(factories, int(early))
    forked = list(_parallel._FORKED.procs) if _parallel._FORKED is not None else []
    handed = _parallel.forked_tasks()
    at_start = children()
    with (Store.create(store, frames_per_chunk=4) if mode == "create" else Store.open(store, mode="a")) as st:
        ingest_sources(st, factories, command="ingest robomimic", args={}, workers=int(workers))
    print(json.dumps({"forked": sorted(p.pid for p in forked), "at_start": at_start, "left": children(),
                      "forked_alive": [p.is_alive() for p in forked], "handed": handed}))
"""


def _early_ingest(tmp_path: Path, store: Path, mode: str, early: int, workers: int, files: list[Path]) -> dict:
    import json
    import subprocess

    script = tmp_path / "early.py"
    script.write_text(_EARLY_INGEST)
    out = subprocess.run([sys.executable, str(script), str(store), mode, str(early), str(workers), *map(str, files)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers are forked from the writer on Linux only")
@pytest.mark.parametrize(("early", "workers"), [(2, 2), (2, 3)])
def test_start_early_forks_the_workers_from_a_single_threaded_writer(files: list[Path], serial: tuple,
                                                                     tmp_path: Path, early: int, workers: int) -> None:
    """In a process that runs one thread (the CLI, before it opens the store), ``start_early``
    forks the worker processes from it, handed their tasks at once: no fork server, no imports
    again. The ingest takes what they read and gives the serial store, and they are gone once it
    ends. Forked for another number of workers than the ingest then asks for, they are let go
    and the ingest starts its own (from the fork server) — the same store."""
    got = _early_ingest(tmp_path, tmp_path / "s.zarr", "create", early, workers, files)
    assert len(got["forked"]) == 2 and got["at_start"] == got["forked"]  # this process's only children
    assert got["handed"] == [[0, [i]] for i in range(5)] + [[1, [i]] for i in range(3)]
    assert got["forked_alive"] == [False, False]
    if workers == early:
        assert got["left"] == []  # no fork server was started beside them
    else:
        assert got["left"]  # the fork server the ingest's own workers came from
    assert _contents(tmp_path / "s.zarr") == serial[1]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers are forked from the writer on Linux only")
def test_workers_forked_early_append_to_a_store_with_encodings(files: list[Path], tmp_path: Path) -> None:
    """Appending to a store whose image streams exist: the workers, handed their tasks when
    forked and no encodings, are sent the store's as soon as the ingest starts, and the store is
    the one a serial append gives."""
    for name in ("serial", "early"):
        _ingest(files[:1], tmp_path / f"{name}.zarr", 0)
    factories = iter_factories([str(files[1])], functools.partial(RobomimicSource, options=RobomimicOptions()))
    with Store.open(tmp_path / "serial.zarr", mode="a") as st:
        ingest_sources(st, factories, command="ingest robomimic", args={}, workers=0)
    got = _early_ingest(tmp_path, tmp_path / "early.zarr", "append", 2, 2, files[1:])
    assert len(got["forked"]) == 2 and got["left"] == [] and got["handed"] == [[0, [i]] for i in range(3)]
    assert _contents(tmp_path / "early.zarr") == _contents(tmp_path / "serial.zarr")


_SLOW_WRITER = """
import functools, sys, time
from ldp_data.sources.base import ingest_sources, iter_factories, start_early
from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
from ldp_data.store import Store
import ldp_data.store.store as S

def slow(self, ep):
    print("appending", flush=True)
    time.sleep(60)

if __name__ == "__main__":
    S.Store.append_episode = slow
    early, files = sys.argv[2] == "early", sys.argv[3:]
    factories = iter_factories(files, functools.partial(RobomimicSource, options=RobomimicOptions()))
    if early:
        start_early(factories, 2)
    with Store.create(sys.argv[1]) as st:
        ingest_sources(st, factories, command="ingest robomimic", args={}, workers=2)
"""


@pytest.mark.parametrize("start", ["early", "late"])
def test_workers_end_when_the_writer_is_killed(files: list[Path], tmp_path: Path, start: str) -> None:
    """A writer killed (SIGKILL) while its worker processes wait on it: they see it gone and
    exit, and so does the fork server, instead of waiting for ever. ``early``: the workers were
    forked from the writer by ``start_early``; ``late``: they came from the fork server."""
    import signal
    import subprocess
    import sys
    import time

    import psutil

    script = tmp_path / "slow_writer.py"
    script.write_text(_SLOW_WRITER)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path / "s.zarr"), start, *map(str, files)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "appending"
        time.sleep(0.5)  # the workers fill what they may hold and wait
        helpers = psutil.Process(proc.pid).children(recursive=True)
        # two workers (forked from the writer), or the fork server, two workers and a resource tracker
        forked = start == "early" and sys.platform.startswith("linux")
        assert (len(helpers) == 2) if forked else (len(helpers) >= 3), helpers
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        gone, alive = psutil.wait_procs(helpers, timeout=10)
        assert not alive, [p.cmdline()[-1][:80] for p in alive]
    finally:
        if proc.poll() is None:
            proc.kill()


def test_workers_name_tasks_as_the_registry_does() -> None:
    """A worker names an episode's task from the spellings it is handed, as
    :func:`~ldp_data.tasks.canonical_task` does: every known spelling in any case, and an
    unknown name kept as given."""
    from ldp_data.episode import Episode
    from ldp_data.store._prepare import canonical_name, prepare_episode
    from ldp_data.tasks import TASK_ALIASES, TASK_SPELLINGS, TASKS, canonical_task

    names = [*TASKS, *(s.env_name for s in TASKS.values()), *TASK_ALIASES, "Unknown Task", "", " Lift "]
    for name in names + [n.upper() for n in names]:
        assert canonical_name(name, TASK_SPELLINGS) == canonical_task(name), name
    ep = Episode(streams={"action": np.zeros((3, 2), np.float32)}, source_kind="robomimic", source_uri="f.hdf5",
                 source_key="data/demo_0", task="PickPlaceCan")
    for spellings in (TASK_SPELLINGS, None):
        got = prepare_episode(ep, None, spellings).episode
        assert got.task == "can" and got.attrs["source_task"] == "PickPlaceCan"


def test_worker_processes_start_beside_the_writer() -> None:
    """Worker processes are started on a thread (the fork server may still be importing), so
    the writer goes on at once; waiting for them raises what starting one raised, unless told
    not to (the ingest's clean-up), and a worker never started is not waited on."""
    import threading

    from ldp_data.sources._parallel import _start

    class Proc:
        def __init__(self, fail: bool) -> None:
            self.fail, self.ident, self.thread = fail, None, None

        def start(self) -> None:
            self.thread = threading.current_thread()
            if self.fail:
                raise OSError("fork server gone")
            self.ident = 1

    ok, bad, never = Proc(False), Proc(True), Proc(False)
    wait = _start([ok, bad, never])
    with pytest.raises(OSError, match="fork server gone"):
        wait()
    wait(raise_error=False)
    assert ok.ident == 1 and ok.thread is not threading.current_thread()
    assert bad.ident is None and never.thread is None  # the ones after a failure are not started
