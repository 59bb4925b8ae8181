"""Store behaviours the mutation run (docs/results/mutation-testing.md, "Store") found unchecked
in ``ldp_data/store/``. Each test names the mutants it kills; all run on real zarr stores in
``tmp_path``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from zarr.codecs import BytesCodec, GzipCodec

from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import QueryError
from ldp_data.store import Store
from ldp_data.store.collection import COLLECTION_FORMAT, is_manifest, write_manifest
from ldp_data.store.merge import merge
from ldp_data.store.migrate import TEXT_NODES, migrate

from .helpers import ROOT


def _ep(i: int, n: int = 4, *, image: int = 8, **kw: object) -> Episode:
    rng = np.random.default_rng(i)
    streams = {"obs/agentview_image": rng.integers(0, 256, (n, image, image, 3), dtype=np.uint8),
               "obs/pos": rng.standard_normal((n, 3)).astype(np.float32),
               "action": rng.uniform(-1, 1, (n, 2)).astype(np.float32)}
    return Episode(streams=streams, source_kind="test", source_uri="mem", source_key=f"e{i}", **kw)  # type: ignore[arg-type]


def test_numpy_values_in_attrs_and_report_are_stored_as_json(store_path: Path) -> None:
    """Source metadata often arrives as numpy values (HDF5 / MCAP attributes): they are stored as
    plain JSON (arrays as lists, scalars as numbers, bytes as text). Kills
    ``_table.x__encode__mutmut_19`` (``json.dumps(..., default=None)``: the append fails)."""
    attrs = {"fps": np.float32(20.0), "joints": np.arange(3, dtype=np.int64), "robot": b"panda",
             "n": np.int16(7)}
    with Store.create(store_path) as st, st.operation("test"):
        st.append_episode(_ep(0, attrs=attrs, report={"lag_s": np.float64(0.25)}))
    st = Store.open(store_path)
    assert st.episode_attrs(0) == {"fps": 20.0, "joints": [0, 1, 2], "robot": "panda", "n": 7}
    assert st.episode_report(0) == {"lag_s": 0.25}


def test_numpy_scalar_fields_survive_the_commit_record(store_path: Path) -> None:
    """An episode whose flags are numpy scalars (``np.bool_`` read from a file) is committed:
    its row waits in the commit record (JSON) until the table is flushed, and reads back the
    same before and after the flush. Kills ``_table.xǁTableǁencode_row__mutmut_15`` (numpy
    scalars left in the commit record, which is then not JSON-serialisable)."""
    with Store.create(store_path) as st, st.operation("test"):
        st.append_episode(_ep(0, terminal_obs=np.bool_(True), optimal=np.bool_(False)))
        st.append_episode(_ep(1, terminal_obs=np.bool_(False), optimal=np.bool_(True)))
        assert st.info.pending_rows and json.dumps(st.info.model_dump(mode="json"))  # not flushed yet
        pending = Store.open(store_path)  # a reader sees the rows from the commit record
        assert [(r.terminal_obs, r.optimal) for r in pending.episodes()] == [(True, False), (False, True)]
    st = Store.open(store_path)
    assert not st.info.pending_rows  # the writer flushed on close
    assert [(r.terminal_obs, r.optimal) for r in st.episodes()] == [(True, False), (False, True)]


def test_appends_to_text_columns_re_encoded_by_another_zarr_writer(store_path: Path) -> None:
    """A store whose text arrays another zarr v3 tool rewrote with a codec the direct path does
    not handle (gzip) is still a valid store: appends go through zarr, and no value is lost.
    Kills ``_text.xǁTextColumnǁappend__mutmut_33`` (the zarr path's values dropped)."""
    with Store.create(store_path) as st, st.operation("test"):
        st.append_episode(_ep(0, task="lift"))
    for child in ("bytes", "offsets"):  # meta/episodes/task/{bytes,offsets}, same values, gzip
        where = str(store_path / "meta" / "episodes" / "task" / child)
        old = zarr.open_array(where, mode="r")
        data, chunks, fill = old[...], old.chunks, old.fill_value
        new = zarr.create_array(where, shape=data.shape, dtype=data.dtype, chunks=chunks, fill_value=fill,
                                serializer=BytesCodec(), compressors=[GzipCodec()], overwrite=True, zarr_format=3)
        new[...] = data
    assert Store.open(store_path).episode(0).task == "lift"
    with Store.open(store_path, mode="a") as st, st.operation("test"):
        st.append_episode(_ep(1, task="stack blocks"))
        st.append_episode(_ep(2, task="lift"))
    st = Store.open(store_path)
    assert [r.task for r in st.episodes()] == ["lift", "stack blocks", "lift"]
    assert [r.task for r in st.episodes("task=lift")] == ["lift", "lift"]


def test_a_store_of_small_images_only(store_path: Path) -> None:
    """Camera-only episodes (no actions, no low-dim streams) with small frames: the one stream
    whose chunk is large (>= 4 KB, the size that sends streams to the compression threads) is
    the store's own ``action_valid``, so it is written alone on this thread; every stream reads
    back exactly. Kills ``store.xǁStoreǁ_write_rows__mutmut_185`` (the lone big stream's rows
    taken from a second one that does not exist)."""
    rng = np.random.default_rng(0)
    videos = [rng.integers(0, 256, (3 + i, 16, 16, 3), dtype=np.uint8) for i in range(2)]  # 768 B a frame
    with Store.create(store_path) as st, st.operation("test"):
        for i, v in enumerate(videos):
            st.append_episode(Episode(streams={"obs/agentview_image": v}, source_kind="test", source_uri="mem",
                                      source_key=f"v{i}"))
    st = Store.open(store_path)
    assert st.n_steps == 7 and not any(r.has_actions for r in st.episodes())
    for i, v in enumerate(videos):
        got = st.read_episode(i)
        np.testing.assert_array_equal(got["obs/agentview_image"], v)
        assert "action" not in got
        np.testing.assert_array_equal(st.read_frame("obs/agentview_image", st.episode(i).start), v[0])


def test_open_or_create_creates_then_reopens(tmp_path: Path) -> None:
    """``open_or_create`` on a new path creates the store there (with the layout asked for),
    and on that path again opens it for appending. Kills
    ``store.xǁStoreǁopen_or_create__mutmut_19`` (the path not passed to ``create``)."""
    p = tmp_path / "new" / "s.zarr"
    with Store.open_or_create(p, frames_per_chunk=2, steps_per_shard=4) as st, st.operation("test"):
        st.append_episode(_ep(0))
    with Store.open_or_create(p) as st, st.operation("test"):
        assert st.n_episodes == 1
        st.append_episode(_ep(1))
    st = Store.open(p)
    assert st.n_episodes == 2 and [r.source_key for r in st.episodes()] == ["e0", "e1"]
    assert (st.info.frames_per_chunk, st.info.steps_per_shard) == (2, 4)


def test_query_range_error_names_the_clause(store_path: Path) -> None:
    """A range with a non-integer end is a one-line error naming the clause and the form.
    Kills ``query.x__parse_clause__mutmut_75`` (the error's message replaced by ``None``)."""
    with Store.create(store_path) as st, st.operation("test"):
        st.append_episode(_ep(0))
    st = Store.open(store_path)
    assert [r.id for r in st.episodes("id in 0..0")] == [0]
    with pytest.raises(QueryError, match=r"^query clause 'id in 0\.\.x': range must be A\.\.B with integers$"):
        st.episodes("id in 0..x")


def test_migrated_text_groups_say_what_a_new_store_says(tmp_path: Path) -> None:
    """After ``migrate``, every text group of the version-1 fixture carries the attribute a
    store created by this version gives it (``values``: ``json`` for the JSON columns and the
    provenance log, ``text`` for the rest). Kills ``migrate.x__values_kind__mutmut_16`` (the
    kinds swapped)."""
    old = tmp_path / "old.zarr"
    shutil.copytree(ROOT / "tests" / "data" / "store-v1", old)
    assert migrate(old).migrated
    fresh = tmp_path / "fresh.zarr"
    Store.create(fresh).close()

    def text_attr(root: Path, node: str) -> object:
        return json.loads((root / node / "zarr.json").read_text())["attributes"]["ldp_data_text"]

    kinds = {node: text_attr(fresh, node) for node in TEXT_NODES}
    assert {k["values"] for k in kinds.values()} == {"json", "text"}  # type: ignore[index]
    assert kinds["meta/episodes/tags"]["values"] == "json" and kinds["meta/episodes/task"]["values"] == "text"  # type: ignore[index]
    assert {node: text_attr(old, node) for node in TEXT_NODES} == kinds


def test_is_manifest_reads_only_the_head_of_a_file(tmp_path: Path) -> None:
    """Telling a manifest from a store looks at a file's first 4 KB only, so a large data file
    passed by mistake is not read whole, and the collection format named deep inside one does
    not make it a manifest. Kills ``collection.x_is_manifest__mutmut_13`` (``read(None)``: the
    whole file)."""
    manifest = tmp_path / "c.json"
    manifest.write_text(json.dumps({"format": COLLECTION_FORMAT, "shards": []}))
    assert is_manifest(manifest) and is_manifest(str(manifest))
    data = tmp_path / "big.jsonl"
    data.write_bytes(b" " * 4096 + json.dumps({"format": COLLECTION_FORMAT}).encode())
    assert not is_manifest(data)
    assert not is_manifest(tmp_path)  # a directory
    assert not is_manifest(tmp_path / "missing.json")


def _shard(path: Path, first: int, n: int) -> list[Episode]:
    eps = [Episode(streams=_ep(i).streams, source_kind="test", source_uri="mem", source_key=f"e{i}",
                   stream_info={"obs/pos": StreamInfo(names=["x", "y", "z"], units="m", rate_hz=20.0)})
           for i in range(first, first + n)]
    with Store.create(path) as st, st.operation("test"):
        for e in eps:
            st.append_episode(e)
    return eps


def test_batches_from_a_store_opened_by_url_go_through_zarr(store_path: Path) -> None:
    """A store opened by URL (fsspec: no direct chunk readers) reads the same batches of image
    and low-dim rows as the local path does. Kills ``_read.x_rows_of__mutmut_43`` (the zarr
    path's ``np.unique`` without the steps)."""
    _shard(store_path, 0, 3)
    local, remote = Store.open(store_path), Store.open(f"file://{store_path}")
    steps = np.array([7, 0, 3, 3, 11, 1])
    a, b = local.read_batch(steps), remote.read_batch(steps)
    assert a.keys() == b.keys() and {"obs/agentview_image", "obs/pos", "action", "action_valid"} <= set(a)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_merge_keeps_stream_info_and_records_its_sources(tmp_path: Path) -> None:
    """``merge`` of two shards, one named by URL (read through zarr, not the direct readers):
    every episode and step arrives, the streams keep their names / units / rate, the merge's
    provenance record lists its sources, and its result reports the time it took. Kills
    ``merge.x__stream_info__mutmut_1`` (names dropped), ``merge.x_merge__mutmut_57`` (the
    record's ``sources`` key renamed), ``merge.xǁMergeResultǁas_dict__mutmut_26`` (``seconds``
    always 2) and ``collection.x_raw_rows__mutmut_5`` (the direct reader used where there is none)."""
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    eps = _shard(a, 0, 2) + _shard(b, 2, 2)
    sources = [str(a), f"file://{b}"]
    res = merge(sources, tmp_path / "m.zarr")
    d = res.as_dict()
    assert (d["added"], d["steps_added"], d["duplicates"]) == (4, 16, 0)
    assert d["seconds"] == round(res.seconds, 2) and json.loads(json.dumps(d)) == d
    st = Store.open(tmp_path / "m.zarr")
    spec = st.stream_specs["obs/pos"]
    assert (spec.names, spec.units, spec.rate_hz) == (["x", "y", "z"], "m", 20.0)
    for i, e in enumerate(eps):
        got = st.read_episode(i)
        for name, arr in e.streams.items():
            np.testing.assert_array_equal(got[name], arr, err_msg=f"{i} {name}")
    rec = st.provenance()[-1]
    assert "merge" in rec.command and rec.args["sources"] == sources


def test_a_batch_over_more_shard_files_than_the_reader_keeps_open(store_path: Path) -> None:
    """A batch of steps spread over more shard files (one step each here) than a reader keeps
    descriptors open for (256) reads right: the chunks are read in waves of at most 128 files.
    Kills ``_read.x__plan__mutmut_37`` (a wave that grows past that many files: the reader's LRU
    closes descriptors the wave still reads, "Bad file descriptor")."""
    rng = np.random.default_rng(1)
    video = rng.integers(0, 256, (300, 4, 4, 3), dtype=np.uint8)
    with Store.create(store_path, frames_per_chunk=1, steps_per_shard=1) as st, st.operation("test"):
        st.append_episode(Episode(streams={"obs/agentview_image": video}, source_kind="test", source_uri="mem",
                                  source_key="long"))
    st = Store.open(store_path)
    steps = rng.permutation(300)
    np.testing.assert_array_equal(st.read_batch(steps, ["obs/agentview_image"])["obs/agentview_image"], video[steps])


def test_derived_stream_with_blocks_in_the_last_shard_only(tmp_path: Path) -> None:
    """A derived stream whose blocks all fall in a collection's last shard: the shards before it
    get the stream too, all fill (NaN), so the collection holds it whole. Kills
    ``collection.xǁCollectionǁwrite_derived_stream__mutmut_38`` (those shards given ``None``
    for their blocks)."""
    shards = [tmp_path / f"s{k}.zarr" for k in range(3)]
    for k, p in enumerate(shards):
        _shard(p, 2 * k, 2)
    manifest = tmp_path / "c.json"
    write_manifest(manifest, shards)
    with Store.open(manifest, mode="a", command="encode") as coll, coll.operation("encode", {}):
        last = [r for r in coll.episodes() if r.id >= 4]
        coll.write_derived_stream("latent/test", [2], "float32", {"vae_checkpoint": "abc"},
                                  iter([(r.start, np.full((r.length, 2), r.id, np.float32)) for r in last]))
    coll = Store.open(manifest)
    assert coll.stream_specs["latent/test"].derived_from == {"vae_checkpoint": "abc"}
    for r in coll.episodes():
        got = coll.read_episode(r.id, ["latent/test"])["latent/test"]
        assert got.shape == (r.length, 2)
        assert (got == r.id).all() if r.id >= 4 else np.isnan(got).all(), r.id
    for p in shards[:2]:
        assert "latent/test" in Store.open(p).stream_specs
