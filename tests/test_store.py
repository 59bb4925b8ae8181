"""The store: append/read round trips, flags, crash safety, the writer lock, idempotence."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import (
    EpisodeNotFoundError,
    ReadOnlyStoreError,
    StoreError,
    StoreFormatError,
    StoreLockedError,
)
from ldp_data.store import Store

from .helpers import ROOT, store_fingerprint


def make_episode(n: int, seed: int, *, actions: bool = True, key: str = "ep", image: int = 16,
                 optimal: bool | None = True) -> Episode:
    rng = np.random.default_rng(seed)
    streams = {
        "obs/agentview_image": rng.integers(0, 256, (n, image, image, 3), dtype=np.uint8),
        "obs/robot0_eef_pos": rng.standard_normal((n, 3)).astype(np.float32),
    }
    if actions:
        streams["action"] = rng.uniform(-1, 1, (n, 7)).astype(np.float32)
    return Episode(streams=streams, source_kind="test", source_uri="mem", source_key=f"{key}_{seed}",
                   optimal=optimal, stream_info={"obs/robot0_eef_pos": StreamInfo(names=["x", "y", "z"], units="m")})


def test_round_trip_and_slices(store_path: Path) -> None:
    eps = [make_episode(n, seed=i) for i, n in enumerate((5, 9, 3))]
    with Store.create(store_path) as st, st.operation("test"):
        ids = [st.append_episode(e).id for e in eps]
    assert ids == [0, 1, 2]
    st = Store.open(store_path)
    assert st.n_episodes == 3 and st.n_steps == 17
    assert st.episode_ends.tolist() == [5, 14, 17]
    for i, e in enumerate(eps):
        got = st.read_episode(i)
        for name, arr in e.streams.items():
            np.testing.assert_array_equal(got[name], arr)
        assert got["action_valid"].all()
    part = st.read_steps(1, 2, 6, streams=["obs/agentview_image"])
    np.testing.assert_array_equal(part["obs/agentview_image"], eps[1].streams["obs/agentview_image"][2:6])
    assert st.stream_specs["obs/robot0_eef_pos"].names == ["x", "y", "z"]
    assert st.stream_specs["obs/robot0_eef_pos"].units == "m"
    assert st.stream_specs["obs/agentview_image"].kind == "image"
    with pytest.raises(EpisodeNotFoundError):
        st.read_episode(3)
    with pytest.raises(StoreError):
        st.read_steps(0, 3, 9)


def test_images_are_sharded_one_frame_per_chunk(store_path: Path) -> None:
    with Store.create(store_path, steps_per_shard=8) as st, st.operation("test"):
        st.append_episode(make_episode(20, seed=0))
        arr = st.array("obs/agentview_image")
        assert arr.chunks == (1, 16, 16, 3)
        assert arr.shards == (8, 16, 16, 3)
    shard_files = [p for p in (store_path / "data" / "obs" / "agentview_image" / "c").rglob("*") if p.is_file()]
    assert len(shard_files) == 3  # 20 frames in shards of 8: three files, not twenty


def test_action_free_episode_reads_nan_and_mask(store_path: Path) -> None:
    with Store.create(store_path) as st, st.operation("test"):
        st.append_episode(make_episode(4, seed=0))
        st.append_episode(make_episode(6, seed=1, actions=False, optimal=True))
    st = Store.open(store_path)
    rec = st.episode(1)
    assert rec.has_actions is False and rec.optimal is True
    got = st.read_episode(1)
    assert np.isnan(got["action"]).all() and not got["action_valid"].any()
    assert st.episodes("has_actions=false")[0].id == 1


def test_duplicate_content_adds_nothing(store_path: Path) -> None:
    e = make_episode(5, seed=3)
    with Store.create(store_path) as st, st.operation("test"):
        first = st.append_episode(e)
        again = st.append_episode(make_episode(5, seed=3))
    assert first.id == 0 and again.duplicate and again.duplicate_of == 0 and again.id is None
    assert Store.open(store_path).n_episodes == 1


def test_shape_mismatch_is_refused_with_a_hint(store_path: Path) -> None:
    with Store.create(store_path) as st, st.operation("test"):
        st.append_episode(make_episode(5, seed=0, image=16))
        before = (st.n_episodes, st.n_steps)
        with pytest.raises(StoreFormatError, match=r"obs/agentview_image.*\[16, 16, 3\].*--image-size"):
            st.append_episode(make_episode(5, seed=1, image=8))
        assert (st.n_episodes, st.n_steps) == before


def test_read_only_store_refuses_writes(store_path: Path) -> None:
    Store.create(store_path).close()
    st = Store.open(store_path)
    with pytest.raises(ReadOnlyStoreError, match="mode='a'"):
        st.append_episode(make_episode(3, seed=0))


def test_second_writer_is_refused_in_process_and_across_processes(store_path: Path) -> None:
    with Store.create(store_path):
        with pytest.raises(StoreLockedError, match="another writer holds the store"):
            Store.open(store_path, mode="a")
        code = f"from ldp_data.store import Store; Store.open({str(store_path)!r}, mode='a')"
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
        assert proc.returncode != 0 and "StoreLockedError" in proc.stderr
        Store.open(store_path).close()  # readers are never blocked
    Store.open(store_path, mode="a").close()  # released on close


KILL_SCRIPT = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from tests.test_store import make_episode
    from ldp_data.store import Store
    from ldp_data.store import store as store_mod
    where = sys.argv[1]
    st = Store.open_or_create({path!r})
    commits = [0]
    if where == "commit":
        real_commit = store_mod.Store._commit
        def commit(self, info, **kw):
            commits[0] += 1
            if commits[0] == 3:      # data and table row of the 3rd episode written, not committed
                os.kill(os.getpid(), signal.SIGKILL)
            real_commit(self, info, **kw)
        store_mod.Store._commit = commit
    else:
        from ldp_data.store import _direct
        real_write = _direct._atomic_write
        calls = [0]
        def atomic_write(path, parts):
            if st.n_episodes == 2:          # writing the 3rd episode: die after two of its files
                calls[0] += 1
                if calls[0] == 3:
                    os.kill(os.getpid(), signal.SIGKILL)
            real_write(path, parts)
        _direct._atomic_write = atomic_write
    with st.operation("test"):
        for i in range(5):
            st.append_episode(make_episode(7, seed=i))
    """
)


@pytest.mark.parametrize("where", ["commit", "data"])
def test_killed_writer_leaves_whole_episodes_and_accepts_rerun(store_path: Path, where: str) -> None:
    script = KILL_SCRIPT.format(path=str(store_path))
    proc = subprocess.run([sys.executable, "-c", script, where], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == -9, proc.stderr  # SIGKILL
    st = Store.open(store_path)
    assert st.n_episodes == 2 and st.n_steps == 14
    for i in range(2):
        np.testing.assert_array_equal(st.read_episode(i)["obs/agentview_image"],
                                      make_episode(7, seed=i).streams["obs/agentview_image"])
    # the rerun takes the lock (the kernel dropped it), skips the two whole episodes, adds the rest
    with Store.open(store_path, mode="a") as st, st.operation("rerun"):
        results = [st.append_episode(make_episode(7, seed=i)) for i in range(5)]
    assert [r.duplicate for r in results] == [True, True, False, False, False]
    st = Store.open(store_path)
    assert st.n_episodes == 5 and st.n_steps == 35
    for i in range(5):
        np.testing.assert_array_equal(st.read_episode(i)["action"], make_episode(7, seed=i).streams["action"])


def test_rollback_restores_the_snapshot(store_path: Path) -> None:
    with Store.create(store_path) as st, st.operation("test"):
        st.append_episode(make_episode(4, seed=0))
    before = store_fingerprint(store_path)
    with Store.open(store_path, mode="a") as st:
        snap = st.snapshot()
        with st.operation("test"):
            st.append_episode(make_episode(4, seed=1, key="other"))
            st.append_episode(Episode(streams={"obs/new": np.zeros((3, 2), np.float32)}, source_kind="t",
                                      source_uri="m", source_key="k"))
        st.rollback(snap)
    assert store_fingerprint(store_path) == before
    assert "obs/new" not in Store.open(store_path).stream_specs


def test_unknown_format_version_is_refused(store_path: Path) -> None:
    import zarr

    Store.create(store_path).close()
    g = zarr.open_group(str(store_path), mode="r+")
    info = dict(g.attrs["ldp_data"])
    info["schema_version"] = 99
    g.attrs["ldp_data"] = info
    with pytest.raises(StoreError, match="format version 99"):
        Store.open(store_path)


def test_not_a_store(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no store here"):
        Store.open(tmp_path / "nothing")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(StoreError, match="not empty"):
        Store.create(tmp_path / "full")


def test_fsspec_url_read(store_path: Path) -> None:
    with Store.create(store_path) as st, st.operation("test"):
        e = make_episode(4, seed=0)
        st.append_episode(e)
    st = Store.open(f"file://{store_path}")
    np.testing.assert_array_equal(st.read_episode(0)["obs/agentview_image"], e.streams["obs/agentview_image"])
    with pytest.raises(StoreError, match="read-only"):
        Store.open(f"file://{store_path}", mode="a")


def test_provenance_records_commands(store_path: Path) -> None:
    with Store.create(store_path) as st:
        with st.operation("ingest test", {"files": ["a"]}) as op:
            st.append_episode(make_episode(3, seed=0))
            op.summary["added"] = 1
        with pytest.raises(RuntimeError), st.operation("failing"):
            raise RuntimeError("boom")
    recs = Store.open(store_path).provenance()
    assert [(r.command, r.status) for r in recs] == [("ingest test", "ok"), ("failing", "failed")]
    assert recs[0].args == {"files": ["a"]} and recs[0].summary == {"added": 1}
    assert "boom" in recs[1].summary["error"]
    assert Store.open(store_path).episode(0).ingest == 0


def test_episode_validation_messages() -> None:
    e = make_episode(4, seed=0)
    e.streams["action"] = e.streams["action"][:3]
    with pytest.raises(StoreFormatError, match="action: has 3 steps but the episode has 4"):
        e.validate()
    e = make_episode(4, seed=0)
    e.streams["obs/agentview_image"] = e.streams["obs/agentview_image"].astype(np.float32)
    with pytest.raises(StoreFormatError, match="images must be uint8"):
        e.validate()
    e = make_episode(4, seed=0)
    e.streams["action"][2, 1] = np.nan
    with pytest.raises(StoreFormatError, match="step 2 is partly NaN"):
        e.validate()


@pytest.mark.parametrize("fpc,shard,codec", [(1, 8, "zstd:3"), (4, 8, "zstd:1"), (3, 9, "zstd:3"), (2, 8, "none")])
def test_image_fast_path_is_plain_zarr(store_path: Path, fpc: int, shard: int, codec: str) -> None:
    """Frames appended by the store's direct shard writer read back identically through
    zarr-python itself, including action-free / image-less episodes (fill) and odd lengths."""
    import zarr

    from ldp_data.store._direct import supported as fast_path_supported

    eps = [make_episode(n, seed=i) for i, n in enumerate((5, 1, 13, 7))]
    no_image = Episode(streams={"obs/robot0_eef_pos": np.ones((6, 3), np.float32)}, source_kind="t",
                       source_uri="m", source_key="noimg")
    with Store.create(store_path, frames_per_chunk=fpc, steps_per_shard=shard, image_codec=codec) as st, \
            st.operation("t"):
        for e in eps[:2]:
            st.append_episode(e)
        st.append_episode(no_image)
    with Store.open(store_path, mode="a") as st, st.operation("t"):  # reopen: continue a partly filled shard
        assert fast_path_supported(st.array("obs/agentview_image"), store_path)
        for e in eps[2:]:
            st.append_episode(e)
    want = np.concatenate([eps[0].streams["obs/agentview_image"], eps[1].streams["obs/agentview_image"],
                           np.zeros((6, 16, 16, 3), np.uint8), eps[2].streams["obs/agentview_image"],
                           eps[3].streams["obs/agentview_image"]])
    plain = zarr.open_array(str(store_path / "data" / "obs" / "agentview_image"), mode="r")
    assert plain.shape == want.shape
    np.testing.assert_array_equal(plain[:], want)
    st = Store.open(store_path)
    for i in np.random.default_rng(0).permutation(len(want)):
        np.testing.assert_array_equal(st.read_frame("obs/agentview_image", int(i)), want[i])
    np.testing.assert_array_equal(st.read_episode(3)["obs/agentview_image"], eps[2].streams["obs/agentview_image"])


def test_reader_survives_a_writer_replacing_its_shard(store_path: Path) -> None:
    """A reader that reopens a shard file after a writer replaced it re-reads its index."""
    from ldp_data.store._direct import DirectReader

    first = make_episode(5, seed=0)
    with Store.create(store_path, frames_per_chunk=4, steps_per_shard=8) as st, st.operation("t"):
        st.append_episode(first)
    reader_store = Store.open(store_path)
    reader = DirectReader(reader_store.array("obs/agentview_image"), store_path, open_files=1)
    np.testing.assert_array_equal(reader.row(4), first.streams["obs/agentview_image"][4])
    with Store.open(store_path, mode="a") as st, st.operation("t"):
        st.append_episode(make_episode(2, seed=1))  # re-encodes the partly filled chunk holding row 4
    reader.close()  # descriptors closed (as when evicted), indexes kept
    reader._last = None
    np.testing.assert_array_equal(reader.row(4), first.streams["obs/agentview_image"][4])


def test_grouped_commits(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Inside ``grouped_commits`` an append is readable by its writer at once; another reader
    sees whole groups (committed when due and on leaving); a failed append takes the store back
    to the group's last commit, and appending goes on from there."""
    from ldp_data.store import store as store_mod

    path = tmp_path / "g.zarr"
    eps = [make_episode(5 + i, seed=i) for i in range(4)]

    def committed() -> int:
        with Store.open(path) as other:
            return other.n_episodes

    with Store.create(path) as st, st.grouped_commits(1e9, 2):
        st.append_episode(eps[0])
        np.testing.assert_array_equal(st.read_episode(0)["obs/agentview_image"], eps[0].streams["obs/agentview_image"])
        assert st.n_episodes == 1 and committed() == 0
        st.append_episode(eps[1])  # the group is due
        assert committed() == 2
        st.append_episode(eps[2])
        assert committed() == 2
    assert committed() == 3  # leaving commits the last group
    with Store.open(path) as other:
        for i in range(3):
            np.testing.assert_array_equal(other.read_episode(i)["obs/agentview_image"],
                                          eps[i].streams["obs/agentview_image"])

    path = tmp_path / "fail.zarr"
    real = store_mod.write_concurrently
    with Store.create(path) as st, st.grouped_commits(1e9, 10):
        st.append_episode(eps[0])
        st.append_episode(eps[1])
        calls = {"n": 0}

        def failing(writes: list) -> None:
            calls["n"] += 1
            if calls["n"] == 1:
                raise OSError("disk full")
            real(writes)

        monkeypatch.setattr(store_mod, "write_concurrently", failing)
        with pytest.raises(OSError, match="disk full"):
            st.append_episode(eps[2])
        assert st.n_episodes == 0 and st.n_steps == 0  # the group's last commit: none yet
        assert st.append_episode(eps[3]).id == 0
    with Store.open(path) as other:
        assert [r.source_key for r in other.episodes()] == [eps[3].source_key]
        np.testing.assert_array_equal(other.read_episode(0)["obs/agentview_image"], eps[3].streams["obs/agentview_image"])
        assert other.array("obs/agentview_image").shape[0] == eps[3].length


def test_grouped_commits_write_the_same_files(tmp_path: Path) -> None:
    """A store appended in groups (partly filled chunks compressed only when the group is
    written, shards filling mid-group) holds the same data files, byte for byte, as one
    committed per append; and the same episodes."""
    eps = [make_episode(5 + 3 * i, seed=i) for i in range(9)]
    for name, size in (("one.zarr", 0), ("grouped.zarr", 4)):
        with Store.create(tmp_path / name, steps_per_shard=16) as st, st.operation("test"):
            with st.grouped_commits(1e9, size) if size else contextlib.nullcontext():
                for e in eps:
                    st.append_episode(e)

    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for sub in ("data", "meta/episode_ends")
                for p in sorted((root / sub).rglob("*")) if p.is_file() and p.name != "zarr.json"}

    one, grouped = files(tmp_path / "one.zarr"), files(tmp_path / "grouped.zarr")
    assert len(one) > 10 and grouped == one
    assert store_fingerprint(tmp_path / "grouped.zarr") == store_fingerprint(tmp_path / "one.zarr")


def test_arrays_grow_by_doubling_and_end_as_long_as_their_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Appends outrunning an array double it (at least ``GROW_MIN_ROWS``, whole chunks or
    shards), so 60 episodes of 100 steps resize each stream a few times, not once per shard; the
    closed store's arrays are exactly as long as the data, every row read back."""
    import zarr

    from ldp_data.store import store as store_module
    from ldp_data.store._nodes import GROW_MIN_ROWS, grow_capacity

    assert grow_capacity(0, 10, 256) == GROW_MIN_ROWS
    assert grow_capacity(2048, 2049, 256) == 4096 and grow_capacity(4096, 9000, 256) == 9216
    assert grow_capacity(0, 5, 3000) == 3000 and grow_capacity(3000, 3001, 3000) == 6000
    resized: dict[str, int] = {}
    real = store_module.resize
    monkeypatch.setattr(store_module, "resize",
                        lambda arr, shape: (resized.__setitem__(arr.path, resized.get(arr.path, 0) + 1), real(arr, shape))[1])
    eps = [make_episode(100, seed, key=f"ep{seed}") for seed in range(60)]
    with Store.create(tmp_path / "s.zarr") as st, st.grouped_commits():
        for ep in eps:
            st.append_episode(ep)
    image = [p for p in resized if p.startswith("data/") and "image" in p]
    assert image and all(resized[p] == 4 for p in image), resized  # 0 -> 2048 -> 4096 -> 8192, trimmed to 6000
    st = Store.open(tmp_path / "s.zarr")
    root = zarr.open_group(tmp_path / "s.zarr", mode="r")
    for name in st.stream_names:
        assert root[f"data/{name}"].shape[0] == st.n_steps == 60 * 100
    for i in (0, 31, 59):
        for name, want in eps[i].streams.items():
            np.testing.assert_array_equal(st.read_episode(i)[name], want)
