"""Image layouts (frames per zstd chunk, the optional dictionary codec): frames read back
bit-exact through ldp-data, plain zarr-python and tensorstore; a store keeps the layout it records
whatever the defaults of the code writing to it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ldp_data.episode import Episode
from ldp_data.errors import StoreError
from ldp_data.models import DEFAULT_FRAMES_PER_CHUNK, DEFAULT_IMAGE_CODEC
from ldp_data.store import Store
from ldp_data.store._direct import supported

from .test_store import make_episode


def file_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root``, by relative path, with its bytes."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

IMG = "obs/agentview_image"


def _frames(eps: list[Episode], name: str = IMG) -> np.ndarray:
    return np.concatenate([e.streams[name] for e in eps])


PLAIN_ZARR = """
import json, sys, numpy as np, zarr
np.save(sys.argv[2], zarr.open_array(sys.argv[1], mode="r")[:])
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in ("ldp_data", "ldp_models"))))
"""


@pytest.mark.parametrize("codec,fpc", [(None, None), ("zstd:3", None), ("zstd:3", 4)])
def test_layouts_plain_zarr_reads_bit_exact(tmp_path: Path, codec: str | None, fpc: int | None) -> None:
    """The default (one frame per chunk, zstd-3 with a per-camera dictionary), one-frame and
    multi-frame chunks of zarr core codecs, whose chunks run across episode boundaries:
    ldp-data's direct path writes what plain zarr-python reads, in a process that imports no
    ldp-data code itself (the installed package's ``zarr.codecs`` entry point brings the
    dictionary codec; zarr core codecs need nothing)."""
    import json
    import subprocess
    import sys

    from zarr.codecs import ShardingCodec, ZstdCodec

    from ldp_data.store.zstd_dict import ZstdDictCodec

    eps = [make_episode(n, seed=i) for i, n in enumerate((5, 1, 13, 7, 4))]  # odd lengths: chunks span episodes
    kw = {k: v for k, v in (("image_codec", codec), ("frames_per_chunk", fpc)) if v is not None}
    with Store.create(tmp_path / "s.zarr", **kw) as st, st.operation("t"):
        for e in eps:
            st.append_episode(e)
    st = Store.open(tmp_path / "s.zarr")
    spec = st.stream_specs[IMG]
    want_codec, want_fpc = codec or DEFAULT_IMAGE_CODEC, fpc or DEFAULT_FRAMES_PER_CHUNK
    assert (spec.codec, spec.frames_per_chunk) == (want_codec, want_fpc)
    assert (DEFAULT_IMAGE_CODEC, DEFAULT_FRAMES_PER_CHUNK) == ("zstd-dict:3", 1)
    arr = st.array(IMG)
    (shard,) = arr.metadata.codecs
    assert isinstance(shard, ShardingCodec) and shard.chunk_shape[0] == want_fpc
    inner = list(shard.codecs)[-1]
    assert isinstance(inner, ZstdDictCodec if want_codec == "zstd-dict:3" else ZstdCodec) and inner.level == 3
    assert supported(arr, tmp_path / "s.zarr")  # ldp-data's direct reader and appender take it
    want = _frames(eps)
    out = tmp_path / "plain.npy"
    proc = subprocess.run([sys.executable, "-c", PLAIN_ZARR,
                           str(tmp_path / "s.zarr" / "data" / "obs" / "agentview_image"), str(out)],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    np.testing.assert_array_equal(np.load(out), want)
    loaded = json.loads(proc.stdout.splitlines()[-1])  # ldp-data code zarr loaded by itself
    assert ("ldp_data.store.zstd_dict" in loaded) == (want_codec == "zstd-dict:3"), loaded
    for i in np.random.default_rng(0).permutation(len(want)):
        np.testing.assert_array_equal(st.read_frame(IMG, int(i)), want[i])
    for i, e in enumerate(eps):
        np.testing.assert_array_equal(st.read_steps(i, 0, e.length, [IMG])[IMG], e.streams[IMG])


def test_tensorstore_reads_multi_frame_chunks(tmp_path: Path) -> None:
    """tests/test_store_format.py reads every array of a default store with tensorstore; this is
    the 4-frame layout (zarr core codecs too)."""
    ts = pytest.importorskip("tensorstore")
    eps = [make_episode(n, seed=i) for i, n in enumerate((6, 3, 9))]
    with Store.create(tmp_path / "s.zarr", frames_per_chunk=4, image_codec="zstd:3") as st, st.operation("t"):
        for e in eps:
            st.append_episode(e)
    arr = ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": str(tmp_path / "s.zarr" / "data" / "obs" / "agentview_image")}},
                  open=True).result()
    np.testing.assert_array_equal(arr.read().result(), _frames(eps))


@pytest.mark.parametrize("fpc", [4, 8])
def test_a_store_keeps_the_layout_it_records(tmp_path: Path, fpc: int) -> None:
    """A store created with another layout than the default reads and grows with its own, also
    for an image stream that first appears later."""
    p = tmp_path / "s.zarr"
    first = [make_episode(n, seed=i) for i, n in enumerate((5, 3))]
    with Store.create(p, frames_per_chunk=fpc, steps_per_shard=max(256, fpc)) as st, st.operation("t"):
        for e in first:
            st.append_episode(e)
    later = make_episode(6, seed=7)
    later.streams["obs/wrist_image"] = np.random.default_rng(1).integers(0, 256, (6, 16, 16, 3), dtype=np.uint8)
    with Store.open(p, mode="a") as st, st.operation("t"):
        st.append_episode(later)
    st = Store.open(p)
    for name in (IMG, "obs/wrist_image"):
        assert st.stream_specs[name].frames_per_chunk == fpc
        assert st.array(name).metadata.codecs[0].chunk_shape[0] == fpc
    np.testing.assert_array_equal(st.array(IMG)[:], _frames([*first, later]))
    np.testing.assert_array_equal(st.read_episode(2, ["obs/wrist_image"])["obs/wrist_image"], later.streams["obs/wrist_image"])
    assert not st.read_steps(0, 0, 5, ["obs/wrist_image"])["obs/wrist_image"].any()  # fill where it lacks the camera


def test_bad_layout_options_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="at least 1"):
        Store.create(tmp_path / "a.zarr", frames_per_chunk=0)
    with pytest.raises(StoreError, match="multiple of frames_per_chunk"):
        Store.create(tmp_path / "b.zarr", frames_per_chunk=3, steps_per_shard=256)
    assert not (tmp_path / "a.zarr").exists() and not (tmp_path / "b.zarr").exists()


def test_dictionary_layout_is_bit_exact_smaller_and_readable_with_the_codec_registered(tmp_path: Path) -> None:
    """``--image-codec zstd-dict:3``: one frame per chunk, a dictionary trained on the first
    episode in the array's metadata; ldp-data's direct path writes the bytes zarr-python's
    codec pipeline reads (with ``ldp_data.store.zstd_dict`` imported), and it is smaller than
    plain one-frame zstd on frames that share a scene."""
    import json
    import subprocess
    import sys

    rng = np.random.default_rng(0)
    scene = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)  # a fixed scene, a small moving object

    def episode(n: int, seed: int) -> Episode:
        fr = np.repeat(scene[None], n, axis=0)
        for t in range(n):
            y = (seed * 3 + t) % 24
            fr[t, y : y + 6, 4:10] = 255 - fr[t, y : y + 6, 4:10]
        return Episode(streams={IMG: fr, "action": rng.uniform(-1, 1, (n, 2)).astype(np.float32)},
                       source_kind="t", source_uri="m", source_key=f"e{seed}")

    eps = [episode(n, i) for i, n in enumerate((20, 3, 11))]
    sizes = {}
    for codec in ("zstd-dict:3", "zstd:3"):
        p = tmp_path / f"{codec.replace(':', '')}.zarr"
        with Store.create(p, image_codec=codec, frames_per_chunk=1) as st, st.operation("t"):
            for e in eps[:2]:
                st.append_episode(e)
        with Store.open(p, mode="a") as st, st.operation("t"):  # reopen: the dictionary comes from the metadata
            st.append_episode(eps[2])
        st = Store.open(p)
        assert supported(st.array(IMG), p)
        want = _frames(eps)
        for i in range(len(want)):
            np.testing.assert_array_equal(st.read_frame(IMG, i), want[i])
        # batches and windows decode on the read pool's threads, each with its own decompressor
        steps = list(range(len(want)))[::-1]
        np.testing.assert_array_equal(st.read_batch(steps, [IMG])[IMG], want[steps])
        np.testing.assert_array_equal(st.read_steps(0, 0, 20, streams=[IMG])[IMG], want[:20])
        sizes[codec] = sum(f.stat().st_size for f in (p / "data" / "obs" / "agentview_image" / "c").rglob("*") if f.is_file())
    meta = json.loads((tmp_path / "zstd-dict3.zarr" / "data" / "obs" / "agentview_image" / "zarr.json").read_text())
    assert meta["codecs"][0]["configuration"]["codecs"][1]["name"] == "ldp_data.zstd_dict"
    assert sizes["zstd-dict:3"] < 0.5 * sizes["zstd:3"], sizes
    code = ("import sys, numpy as np, zarr, ldp_data.store.zstd_dict\n"
            f"a = zarr.open_array({str(tmp_path / 'zstd-dict3.zarr' / 'data' / 'obs' / 'agentview_image')!r}, mode='r')\n"
            "np.save(sys.stdout.buffer, a[:])\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, check=True)
    import io

    np.testing.assert_array_equal(np.load(io.BytesIO(proc.stdout)), _frames(eps))


def test_parallel_chunk_encoding_writes_the_same_bytes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An append compresses its chunks together on several zstd threads, in batches that cross
    shard files: every chunk file is byte-for-byte what one-by-one encoding writes, also for the
    core zstd codec and a multi-frame layout whose first chunk completes a partly filled one."""
    from ldp_data.store import _direct

    eps = [make_episode(n, seed=i) for i, n in enumerate((3, 300, 70))]  # 300 > one batch and one shard
    for kw in ({}, {"image_codec": "zstd:3"}, {"frames_per_chunk": 4}):  # default (zstd-dict), core zstd, 4-frame
        files = {}
        for threads in (1, 2):
            monkeypatch.setattr(_direct, "ENCODE_THREADS", threads)
            p = tmp_path / f"{len(files)}-{sorted(kw.items())}.zarr"
            with Store.create(p, **kw) as st, st.operation("t"):
                for e in eps:
                    st.append_episode(e)
            root = p / "data" / "obs" / "agentview_image" / "c"
            files[threads] = file_bytes(root)
            np.testing.assert_array_equal(Store.open(p).array(IMG)[:], _frames(eps))
        assert len(files[1]) >= 2 and files[1] == files[2], kw


def test_dictionary_codec_reads_arrays_written_with_a_trained_dictionary(tmp_path: Path) -> None:
    """Arrays written before ``dict_type`` existed hold a trained dictionary and no dict_type in
    their configuration: they still round-trip (zstd reads the dictionary as trained), and new
    configurations say ``raw`` and hold evenly spaced frames of the sample."""
    import json

    import zarr
    import zstandard

    from ldp_data.store.zstd_dict import DICT_BYTES, ZstdDictCodec, sample_dictionary

    rng = np.random.default_rng(0)
    frames = np.repeat(rng.integers(0, 256, (1, 16, 16, 3), dtype=np.uint8), 40, axis=0)
    frames[:, :4] = rng.integers(0, 256, (40, 4, 16, 3), dtype=np.uint8)
    trained = zstandard.train_dictionary(4096, [f.tobytes() for f in frames], level=3).as_bytes()
    old = ZstdDictCodec(level=3, dictionary=trained)
    assert "dict_type" not in old.to_dict()["configuration"]
    arr = zarr.create_array(str(tmp_path / "old.zarr"), shape=frames.shape, chunks=(1, 16, 16, 3), dtype="uint8",
                            compressors=[old])
    arr[:] = frames
    meta = json.loads((tmp_path / "old.zarr" / "zarr.json").read_text())
    assert "dict_type" not in meta["codecs"][1]["configuration"]
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "old.zarr"), mode="r")[:], frames)
    raw = sample_dictionary(frames)
    per = frames[0].nbytes
    assert len(raw) == per * min(8, DICT_BYTES // per) and raw[:per] == frames[0].tobytes()
    assert raw[-per:] == frames[-1].tobytes()  # evenly spaced: first to last
    assert ZstdDictCodec(level=3, dictionary=raw, dict_type="raw").to_dict()["configuration"]["dict_type"] == "raw"
    with pytest.raises(ValueError, match="dict_type"):
        ZstdDictCodec(level=3, dictionary=raw, dict_type="trained")


def test_dictionary_kept_only_where_it_pays(tmp_path: Path) -> None:
    """Under ``zstd-dict:3`` each camera keeps its dictionary only if it shrinks the first
    episode's frames (those not in the dictionary) by at least ``MIN_GAIN``: a fixed scene keeps
    it, frames that share nothing (noise) are stored with zarr's core zstd, which the stream's
    spec records; both read back bit-exact through ldp-data and plain zarr, and later episodes
    keep the layout the first one chose."""
    import json

    from ldp_data.store.zstd_dict import MIN_GAIN, dictionary_pays

    rng = np.random.default_rng(5)
    scene = rng.integers(0, 256, (24, 24, 3), dtype=np.uint8)

    def episode(n: int, seed: int) -> Episode:
        r = np.random.default_rng(seed)
        fr = np.repeat(scene[None], n, axis=0)
        for t in range(n):
            fr[t, t % 18 : t % 18 + 5, 3:9] = 255 - fr[t, t % 18 : t % 18 + 5, 3:9]
        noise = r.integers(0, 256, (n, 24, 24, 3), dtype=np.uint8)
        return Episode(streams={IMG: fr, "obs/wrist_image": noise,
                                "action": r.uniform(-1, 1, (n, 2)).astype(np.float32)},
                       source_kind="t", source_uri="m", source_key=f"e{seed}")

    eps = [episode(30, 0), episode(12, 1)]
    p = tmp_path / "s.zarr"
    with Store.create(p) as st, st.operation("t"):
        st.append_episode(eps[0])
    with Store.open(p, mode="a") as st, st.operation("t"):
        st.append_episode(eps[1])
    st = Store.open(p)
    assert st.info.image_codec == "zstd-dict:3"
    assert st.stream_specs[IMG].codec == "zstd-dict:3"
    assert st.stream_specs["obs/wrist_image"].codec == "zstd:3"
    for name, codec in ((IMG, "ldp_data.zstd_dict"), ("obs/wrist_image", "zstd")):
        meta = json.loads((p / "data" / name / "zarr.json").read_text())
        assert meta["codecs"][0]["configuration"]["codecs"][1]["name"] == codec
        want = _frames(eps, name)
        np.testing.assert_array_equal(st.read_steps(0, 0, 30, [name])[name], want[:30])
        np.testing.assert_array_equal(st.read_batch(np.arange(len(want))[::-1], [name])[name], want[::-1])
        import zarr

        np.testing.assert_array_equal(zarr.open_array(str(p / "data" / name), mode="r")[:], want)
    assert dictionary_pays(eps[0].streams[IMG], 3) and not dictionary_pays(eps[0].streams["obs/wrist_image"], 3)
    assert dictionary_pays(None, 3) and dictionary_pays(eps[0].streams["obs/wrist_image"][:8], 3)  # nothing to try
    assert 0 < MIN_GAIN < 1


def test_nodes_are_those_zarr_writes(tmp_path: Path) -> None:
    """A new store's empty groups and arrays, written straight as their zarr.json
    (``NodeWriter``, what ``Store.create`` uses), are byte for byte the files zarr-python's own
    ``create_group`` / ``create_array`` write for them; and a store created so reads, takes an
    episode and opens in plain zarr-python."""
    import zarr

    from ldp_data.store._nodes import NodeWriter
    from ldp_data.store.store import empty_nodes

    by_zarr, direct = tmp_path / "by_zarr", tmp_path / "direct"
    empty_nodes(zarr.open_group(str(by_zarr), mode="a", zarr_format=3))
    zarr.open_group(str(direct), mode="a", zarr_format=3)
    empty_nodes(NodeWriter(direct))

    want = file_bytes(by_zarr)
    assert len(want) >= 50 and file_bytes(direct) == want
    with pytest.raises(ValueError, match="empty arrays only"):
        NodeWriter(direct).create_array("x", shape=(3,), dtype=np.int64, chunks=(4,), fill_value=0)

    with Store.create(tmp_path / "s.zarr") as st:
        st.append_episode(make_episode(5, seed=1))
    with Store.open(tmp_path / "s.zarr") as st:
        assert st.n_episodes == 1 and st.episodes()[0].length == 5
    root = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")
    assert root["meta/episodes/length"][:].tolist() == [5]


@pytest.mark.parametrize("kind", ["sharded", "chunked", "flat", "dotted"])
def test_resize_is_zarr_s_resize(tmp_path: Path, kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """``_nodes.resize`` (a store's array growth and its close's trim, written straight) leaves
    the very files zarr's ``Array.resize`` leaves — the same ``zarr.json`` bytes, the chunk (or
    shard) files wholly past a shrunk end gone, the one holding the new end kept — growing and
    shrinking, for shards, chunks, a 1-D array and ``.``-separated chunk keys; the array object
    answers the new shape, and the rows that stay read back. A read-only array is refused as
    zarr refuses it."""
    import zarr
    from zarr.storage import LocalStore

    from ldp_data.store._nodes import resize

    rng = np.random.default_rng(7)
    kw: dict = {"sharded": dict(shape=(40, 3, 2), chunks=(1, 3, 2), shards=(8, 3, 2)),
                "chunked": dict(shape=(40, 5), chunks=(6, 5)),
                "flat": dict(shape=(40,), chunks=(16,)),
                "dotted": dict(shape=(40, 2), chunks=(4, 2), chunk_key_encoding={"name": "default", "separator": "."})}[kind]
    data = rng.integers(0, 99, kw["shape"]).astype(np.int32)

    arrays = {}
    for side in ("zarr", "ours"):
        a = zarr.create_array(str(tmp_path / side), dtype=np.int32, fill_value=0, zarr_format=3, **kw)
        a[:] = data
        arrays[side] = a
    for n in (23, 100, 9, 9, 64):
        shape = (n, *kw["shape"][1:])
        arrays["zarr"].resize(shape)
        with monkeypatch.context() as m:  # written straight, not handed to zarr
            m.setattr(zarr.Array, "resize", lambda *a: pytest.fail("went to zarr's resize"))
            resize(arrays["ours"], shape)
        assert file_bytes(tmp_path / "ours") == file_bytes(tmp_path / "zarr"), n
        assert arrays["ours"].shape == shape
        reopened = zarr.open_array(str(tmp_path / "ours"), mode="r")
        np.testing.assert_array_equal(reopened[:9], data[:9])
        assert reopened.shape == shape
    read_only = zarr.open_array(LocalStore(str(tmp_path / "ours"), read_only=True), mode="r")
    with pytest.raises(Exception, match="read"):  # noqa: B017 - zarr's own error, whatever its class
        resize(read_only, (5, *kw["shape"][1:]))


def test_resize_falls_back_to_zarr_where_it_cannot_write_straight(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``_nodes.resize`` hands an array it does not write straight to zarr's own resize: one in
    memory, a resize along another axis, and one whose metadata lacks what it uses (another
    zarr-python), which leaves no file touched before zarr resizes it."""
    import zarr
    from zarr.core.metadata.v3 import ArrayV3Metadata
    from zarr.storage import MemoryStore

    from ldp_data.store._nodes import resize

    calls: list[tuple[int, ...]] = []
    real = zarr.Array.resize
    monkeypatch.setattr(zarr.Array, "resize", lambda self, shape: (calls.append(tuple(shape)), real(self, shape))[1])
    mem = zarr.create_array(MemoryStore(), shape=(10, 2), chunks=(4, 2), dtype=np.int16, fill_value=0, zarr_format=3)
    resize(mem, (20, 2))
    disk = zarr.create_array(str(tmp_path / "a"), shape=(10, 2), chunks=(4, 2), dtype=np.int16, fill_value=0,
                             zarr_format=3)
    disk[:] = np.arange(20, dtype=np.int16).reshape(10, 2)
    resize(disk, (10, 3))
    assert calls == [(20, 2), (10, 3)] and mem.shape == (20, 2) and disk.shape == (10, 3)
    monkeypatch.setattr(ArrayV3Metadata, "update_shape", lambda self, shape: (_ for _ in ()).throw(AttributeError("x")))
    before = file_bytes(tmp_path / "a")
    monkeypatch.setattr(zarr.Array, "resize", lambda self, shape: calls.append(tuple(shape)))
    resize(disk, (4, 3))
    assert calls[-1] == (4, 3)
    assert file_bytes(tmp_path / "a") == before
