"""The read path (``ldp_data/store/_read.py``): batches, windows and single frames read through
the low-dim cache and the decode pool equal what plain zarr-python reads from the same store,
bit for bit, and the cache follows every write made through the same Store object."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import zarr

from ldp_data.errors import EpisodeNotFoundError, StoreError
from ldp_data.store import Store, _pool, _read

from .interop_fixtures import make_episode

STRIPPED = 3  # episode whose actions are kept but hidden
ACTION_FREE = 1


def _episodes(n: int = 5, seed: int = 0) -> list:
    eps = []
    for i in range(n):
        ep = make_episode(i, actions=i != ACTION_FREE, seed=seed, length=7)
        if i == STRIPPED:
            ep = dataclasses.replace(ep, actions_hidden=True)
        eps.append(ep)
    return eps


def _build(path: Path, *, fpc: int = 1, shard: int = 4, codec: str = "zstd:3", seed: int = 0) -> Path:
    with Store.create(path, frames_per_chunk=fpc, steps_per_shard=shard, image_codec=codec) as st, \
            st.operation("test"):
        for ep in _episodes(seed=seed):
            st.append_episode(ep)
    return path


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One store at the default layout, shared by the tests that only read it."""
    return _build(tmp_path_factory.mktemp("read") / "s.zarr")


def _plain(path: Path) -> dict[str, np.ndarray]:
    """Every committed row of every stream, read by zarr-python alone."""
    root = zarr.open_group(str(path), mode="r")
    info = root.attrs["ldp_data"]
    n = info["commit"]["n_steps"]
    return {name: root[f"data/{name}"][:n] for name in info["streams"]}


def _masked(st: Store, plain: dict[str, np.ndarray], steps: np.ndarray, name: str) -> np.ndarray:
    """What a reader must see for ``name`` at ``steps``: stripped episodes' actions hidden."""
    want = plain[name][steps].copy()
    ends = st.episode_ends
    ep = np.searchsorted(ends, steps, side="right")
    hidden = np.array([st.episode(int(e)).actions_stripped for e in ep], dtype=bool)
    if name == "action":
        want[hidden] = np.nan
    if name == "action_valid":
        want[hidden] = False
    return want


def _same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape, (a.dtype, b.dtype, a.shape, b.shape)
    np.testing.assert_array_equal(a, b)  # NaN == NaN here, bit-exact otherwise


@pytest.mark.parametrize(("fpc", "shard", "codec"),
                         [(1, 4, "zstd:3"), (1, 8, "zstd-dict:3"), (3, 6, "zstd:1"), (1, 256, "none")])
def test_batches_windows_and_frames_equal_plain_zarr(tmp_path: Path, fpc: int, shard: int, codec: str,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(_read, "_WAVE_FILES", 2)  # several waves of files in one batch
    monkeypatch.setattr(_read, "SPAN_PARALLEL_BYTES", 0)  # these small frames' windows split over threads too
    path = _build(tmp_path / "s.zarr", fpc=fpc, shard=shard, codec=codec)
    plain = _plain(path)
    st = Store.open(path)
    names = st.stream_names
    assert {"obs/agentview_image", "obs/wrist_image", "obs/eef_pos", "reward", "done", "state", "action"} <= set(names)
    rng = np.random.default_rng(1)
    for size in (1, 2, 5, 64):  # below and above the pool's threshold; repeats and any order
        steps = rng.integers(0, st.n_steps, size=size)
        got = st.read_batch(steps)
        assert list(got) == [*names, "action_valid"]
        for name, rows in got.items():
            _same(rows, _masked(st, plain, steps, name))
        raw = st.read_batch(steps, ["action"], include_stripped=True)
        _same(raw["action"], plain["action"][steps])
    _same(st.read_batch([], ["obs/wrist_image"])["obs/wrist_image"], plain["obs/wrist_image"][:0])
    for i in rng.permutation(st.n_steps)[:20]:
        for name in st.stream_specs:
            got1 = st.read_frame(name, int(i))
            assert type(got1) is type(plain[name][i]) and got1.dtype == plain[name][i].dtype
            np.testing.assert_array_equal(got1, plain[name][i])
    for rec in st.episodes():
        n = rec.length
        for lo, hi in ((0, n), (0, 1), (n - 1, n), (0, min(3, n)), (n - 3, n), (2, 2), (1, n - 1)):
            win = st.read_steps(rec.id, lo, hi)
            steps = np.arange(rec.start + lo, rec.start + hi)
            want_names = [s for s in rec.streams if s != "action_valid"]
            if "action" not in want_names:
                want_names.append("action")
            assert list(win) == [*want_names, "action_valid"]
            for name, rows in win.items():
                _same(rows, _masked(st, plain, steps, name))
            two = st.read_steps(rec.id, lo, hi, ["obs/wrist_image", "obs/agentview_image", "state"])
            for name, rows in two.items():
                _same(rows, _masked(st, plain, steps, name))
            one = st.read_steps(rec.id, lo, hi, ["obs/wrist_image"])  # one long read split over threads
            _same(one["obs/wrist_image"], plain["obs/wrist_image"][steps])
    _same(st.episode_ends, zarr.open_group(str(path), mode="r")["meta/episode_ends"][:])


def _rewrite_shard(path: Path, order: list[int], empty: set[int]) -> None:
    """Store a shard's inner chunks in ``order`` (zarr allows any order) and mark ``empty`` ones
    as never written (they read as the fill value), index and checksum rewritten to match."""
    import google_crc32c

    blob = path.read_bytes()
    k = len(order)
    index = np.frombuffer(blob[-(16 * k + 4):-4], dtype="<u8").reshape(k, 2)
    pieces, new = [], np.full((k, 2), np.iinfo(np.uint64).max, dtype="<u8")
    at = 0
    for c in order:
        if c in empty or index[c, 0] == np.iinfo(np.uint64).max:
            continue
        piece = blob[int(index[c, 0]):int(index[c, 0] + index[c, 1])]
        new[c] = (at, len(piece))
        pieces.append(piece)
        at += len(piece)
    idx = new.tobytes()
    path.write_bytes(b"".join(pieces) + idx + np.uint32(google_crc32c.value(idx)).tobytes())


@pytest.mark.parametrize("codec", ["zstd-dict:3", "zstd:3"])
def test_windows_read_shards_in_any_order_and_with_empty_chunks(tmp_path: Path, codec: str,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """A window's frames are fetched with one read per shard file when its chunks lie back to
    back in order (what the store writes); shards written otherwise — chunks in another order,
    a chunk never written — read the same as zarr-python reads them."""
    path = _build(tmp_path / "s.zarr", fpc=1, shard=8, codec=codec)
    files = sorted((path / "data" / "obs" / "wrist_image" / "c").rglob("*"))
    shards = [f for f in files if f.is_file()]
    assert len(shards) >= 3
    _rewrite_shard(shards[0], [7, 6, 5, 4, 3, 2, 1, 0], set())
    _rewrite_shard(shards[1], list(range(8)), {3})
    plain = _plain(path)
    st = Store.open(path)
    n = st.n_steps
    seen = {"spans": 0, "general": 0}
    plan_spans = _read._plan_spans

    def counted(*a: object) -> object:
        got = plan_spans(*a)  # type: ignore[arg-type]
        seen["spans" if got is not None else "general"] += 1
        return got

    monkeypatch.setattr(_read, "_plan_spans", counted)
    monkeypatch.setattr(_read, "SPAN_PARALLEL_BYTES", 0)
    for rec in st.episodes():  # 7-step episodes over 8-frame shards: windows inside and across files
        for lo, hi in ((0, rec.length), (1, rec.length - 1), (0, 2), (rec.length - 3, rec.length)):
            got = st.read_steps(rec.id, lo, hi, ["obs/wrist_image", "obs/agentview_image"])
            for name in ("obs/wrist_image", "obs/agentview_image"):
                _same(got[name], plain[name][rec.start + lo : rec.start + hi])
    assert seen["spans"] and seen["general"]  # both ways of planning were taken
    assert not plain["obs/wrist_image"][11].any()  # the emptied chunk: fill value
    _same(st.read_batch(np.arange(n), ["obs/wrist_image"])["obs/wrist_image"], plain["obs/wrist_image"])


def test_read_errors_are_one_line(built: Path) -> None:
    st = Store.open(built)
    with pytest.raises(StoreError, match=r"step 999 outside \[0, "):
        st.read_batch([0, 999])
    with pytest.raises(StoreError, match=r"step -1 outside"):
        st.read_batch([-1])
    with pytest.raises(StoreError, match="no stream 'obs/nope'"):
        st.read_batch([0], ["obs/nope"])
    with pytest.raises(StoreError, match="integer step indices"):
        st.read_batch([0.5])
    with pytest.raises(StoreError, match=r"episode 0: steps \[3, 99\) outside"):
        st.read_steps(0, 3, 99, ["action"])
    with pytest.raises(StoreError, match="episode 0: no stream 'obs/nope'"):
        st.read_steps(0, 0, 1, ["obs/nope"])
    with pytest.raises(EpisodeNotFoundError):
        st.read_steps(99, 0, 1, ["action"])


def test_cache_follows_writes_through_the_same_store(tmp_path: Path) -> None:
    path = tmp_path / "s.zarr"
    eps = _episodes()
    other = _episodes(seed=7)
    with Store.create(path) as st, st.operation("test"):
        st.append_episode(eps[0])
        assert st.read_batch([0], ["obs/eef_pos"])["obs/eef_pos"].shape == (1, 3)  # cache filled
        ends0 = st.episode_ends
        snap = st.snapshot()
        st.append_episode(eps[2])
        assert len(st.episode_ends) == len(ends0) + 1
        n0 = eps[0].length
        got = st.read_batch(np.arange(st.n_steps), ["obs/eef_pos", "obs/wrist_image"])
        _same(got["obs/eef_pos"], np.concatenate([eps[0].streams["obs/eef_pos"], eps[2].streams["obs/eef_pos"]]))
        _same(got["obs/wrist_image"][n0:], eps[2].streams["obs/wrist_image"])
        # undo, then append different rows of the same length at the same place
        st.rollback(snap)
        _same(st.episode_ends, ends0)
        with pytest.raises(StoreError, match="outside"):
            st.read_batch([n0], ["obs/eef_pos"])
        st.append_episode(other[2])
        _same(st.read_steps(1, streams=["obs/eef_pos"])["obs/eef_pos"], other[2].streams["obs/eef_pos"])
        _same(st.read_frame("reward", n0), other[2].streams["reward"][0])
        # a trim is a view: reads through every API honour it at once
        st.write_columns({"trim.head": np.array([0, 2]), "trim.tail": np.array([1, 0])})
        _same(st.read_steps(1, streams=["reward"])["reward"], other[2].streams["reward"][2:])
        _same(st.read_steps(0, streams=["reward"])["reward"], eps[0].streams["reward"][:-1])
        # a derived stream rewritten in place reads anew
        st.write_derived_stream("latent/z", (2,), "float32", {"k": 1}, [(0, np.ones((st.n_steps, 2)))])
        _same(st.read_batch([0], ["latent/z"])["latent/z"], np.ones((1, 2), np.float32))
        st.write_derived_stream("latent/z", (2,), "float32", {"k": 2}, [(0, np.full((st.n_steps, 2), 3.0))])
        _same(st.read_batch([0], ["latent/z"])["latent/z"], np.full((1, 2), 3.0, np.float32))
        st.update_episodes({"quality": (np.array([0]), ["better"])})
        _same(st.read_steps(1, streams=["reward"])["reward"], other[2].streams["reward"][2:])
    # a later appender (another Store object) and a fresh reader agree
    with Store.open(path, mode="a") as st, st.operation("test"):
        st.read_batch([0], ["obs/eef_pos"])
        st.append_episode(eps[4])
        _same(st.read_episode(2, ["obs/eef_pos"])["obs/eef_pos"], eps[4].streams["obs/eef_pos"])
    st = Store.open(path)
    _same(st.read_episode(2, ["obs/eef_pos"])["obs/eef_pos"], eps[4].streams["obs/eef_pos"])
    assert st.n_episodes == 3 and len(st.episode_ends) == 3


def test_lowdim_held_once_and_bounded(built: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = built
    plain = _plain(path)
    st = Store.open(path)
    steps = np.arange(st.n_steps)
    st.read_batch(steps)
    cache = st._read_cache()
    lowdim = [n for n, s in st.stream_specs.items() if s.kind != "image"]
    per_step = sum(plain[n][0].nbytes for n in lowdim)
    assert cache.held_bytes == per_step * st.n_steps  # the documented bound: low-dim bytes per step
    got = st.read_batch(steps)
    assert cache.held_bytes == per_step * st.n_steps  # held once, not per read
    got["obs/eef_pos"][:] = 0  # the caller's copy: the cache is untouched
    _same(st.read_batch([1], ["obs/eef_pos"])["obs/eef_pos"], plain["obs/eef_pos"][[1]])
    # over the budget: nothing held, reads chunk by chunk, same rows
    monkeypatch.setenv("LDP_DATA_LOWDIM_CACHE_MB", "0")
    small = Store.open(path)
    for name, rows in small.read_batch(steps, include_stripped=True).items():
        _same(rows, plain[name])
    _same(small.read_steps(2, 1, 4, ["state"])["state"], plain["state"][small.episode(2).start + 1:][:3])
    assert small._read_cache().held_bytes == 0


def test_pool_threads_configurable(built: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One thread or several: the same frames (the pool is per process, made anew after a fork)."""
    path = built
    plain = _plain(path)
    steps = np.random.default_rng(3).integers(0, len(plain["done"]), size=40)
    for threads in ("1", "3"):
        monkeypatch.setenv("LDP_DATA_READ_THREADS", threads)
        monkeypatch.setattr(_pool, "_POOL", None)  # the decode pool lives in store/_pool.py
        got = Store.open(path).read_batch(steps, ["obs/agentview_image", "obs/wrist_image"])
        for name, rows in got.items():
            _same(rows, plain[name][steps])
