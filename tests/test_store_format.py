"""Store format version 2: every array in core zarr v3 types, read whole by an independent
implementation (tensorstore); migration of a store written by version 1, killed and rerun."""

from __future__ import annotations

import json
import os
import shutil
import signal
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ldp_data.curation import LabelChange, label, split_fractions
from ldp_data.episode import Episode, StreamInfo
from ldp_data.errors import ReadOnlyStoreError, StoreError, StoreFormatWarning
from ldp_data.models import SCHEMA_VERSION, EpisodeRecord, ProvenanceRecord
from ldp_data.store import Store
from ldp_data.store.migrate import TEXT_NODES, migrate

from .helpers import ROOT, assert_one_line_error, run_cli

FIXTURE = ROOT / "tests" / "data" / "store-v1"  # written by format version 1 (tests/data/make_store_v1.py)
EXPECTED = json.loads((ROOT / "tests" / "data" / "store-v1.expected.json").read_text())


# -- what an outside reader needs: the documented decoding, in a few lines -----------------------
def ts_read(store: Path, array: str) -> np.ndarray:
    import tensorstore as ts

    spec = {"driver": "zarr3", "kvstore": {"driver": "file", "path": str(store / array)}}
    return ts.open(spec, read=True).result().read().result()


def ts_text(store: Path, node: str) -> list[str]:
    """docs/store-format.md: value i = bytes[offsets[i, 0]:offsets[i, 1]], UTF-8."""
    data = ts_read(store, f"{node}/bytes").tobytes()
    return [data[a:b].decode("utf-8") for a, b in ts_read(store, f"{node}/offsets")]


def array_paths(store: Path) -> list[str]:
    """Every zarr array in the hierarchy (found on disk, not from the store's own lists)."""
    out = []
    for meta in sorted(store.rglob("zarr.json")):
        if json.loads(meta.read_text())["node_type"] == "array":
            out.append(meta.parent.relative_to(store).as_posix())
    return out


def records_from_columns(store: Path, n: int) -> list[EpisodeRecord]:
    """The episode table rebuilt from raw columns (docs/store-format.md's table)."""
    col = {name: ts_read(store, f"meta/episodes/{name}") for name in
           ("start", "length", "ingest", "optimal", "success", "source_has_actions", "actions_stripped",
            "terminal_obs")}
    text = {name: ts_text(store, f"meta/episodes/{name}") for name in
            ("source_kind", "source_uri", "source_key", "content_hash", "task", "quality", "tags", "splits",
             "streams")}
    assert all(len(v) == n for v in [*col.values(), *text.values()])

    def tri(v: int) -> bool | None:
        return None if v < 0 else bool(v)

    return [EpisodeRecord(
        id=i, start=int(col["start"][i]), length=int(col["length"][i]), ingest=int(col["ingest"][i]),
        optimal=tri(int(col["optimal"][i])), success=tri(int(col["success"][i])),
        has_actions=bool(col["source_has_actions"][i]) and not bool(col["actions_stripped"][i]),
        actions_stripped=bool(col["actions_stripped"][i]), terminal_obs=bool(col["terminal_obs"][i]),
        source_kind=text["source_kind"][i], source_uri=text["source_uri"][i], source_key=text["source_key"][i],
        content_hash=text["content_hash"][i], task=text["task"][i], quality=text["quality"][i] or None,
        tags=json.loads(text["tags"][i]), splits=json.loads(text["splits"][i]),
        streams=json.loads(text["streams"][i]),
    ) for i in range(n)]


def assert_tensorstore_reads_what_store_returns(path: Path) -> int:
    """Open every array with tensorstore; compare each with what ``Store`` returns. Returns
    how many arrays there were."""
    st = Store.open(path)
    n, steps = st.n_episodes, st.n_steps
    seen: set[str] = set()
    for name in st.stream_specs:
        arr = ts_read(path, f"data/{name}")
        seen.add(f"data/{name}")
        np.testing.assert_array_equal(arr, st.array(name)[:], err_msg=name)
        assert arr.shape[0] == steps
        for rec in st.episodes():
            raw = st.read_episode(rec.id, [name], include_stripped=True)[name]
            np.testing.assert_array_equal(arr[rec.start : rec.stop], raw, err_msg=f"{name} episode {rec.id}")
    np.testing.assert_array_equal(ts_read(path, "meta/episode_ends"), st.episode_ends)
    rebuilt = records_from_columns(path, n)
    assert rebuilt == st.episodes()
    for i in range(n):  # what Store hides for a stripped episode follows from the columns read
        if rebuilt[i].actions_stripped:
            got = st.read_episode(i)
            assert np.isnan(got["action"]).all() and not got["action_valid"].any()
    attrs = ts_text(path, "meta/episodes/attrs")
    reports = ts_text(path, "meta/episodes/report")
    assert [json.loads(a) for a in attrs] == [st.episode_attrs(i) for i in range(n)]
    assert [json.loads(r) if r else None for r in reports] == [st.episode_report(i) for i in range(n)]
    prov = [ProvenanceRecord.model_validate_json(s) for s in ts_text(path, "meta/provenance") if s]
    assert prov == st.provenance() and prov
    seen.add("meta/episode_ends")
    seen.update(f"meta/episodes/{c}" for c in ("start", "length", "ingest", "optimal", "success",
                                                "source_has_actions", "actions_stripped", "terminal_obs"))
    seen.update(f"{node}/{child}" for node in TEXT_NODES for child in ("bytes", "offsets"))
    every = array_paths(path)
    assert set(every) == seen, set(every) ^ seen  # nothing left unread, nothing missing
    for p in every:
        meta = json.loads((path / p / "zarr.json").read_text())
        assert meta["data_type"] in ("bool", "int8", "int64", "uint8", "float32", "float64"), (p, meta["data_type"])
    return len(every)


def _episode(n: int, seed: int, *, actions: bool = True, image: bool = True, **kw: Any) -> Episode:
    rng = np.random.default_rng(seed)
    streams = {"obs/robot0_eef_pos": rng.standard_normal((n, 3)).astype(np.float32),
               "state": rng.standard_normal((n, 5)),
               "done": np.arange(n) == n - 1}
    if image:
        streams["obs/agentview_image"] = rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)
    if actions:
        streams["action"] = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    kw.setdefault("source_key", f"data/demo_{seed}")
    return Episode(streams=streams, source_kind="test", source_uri=kw.pop("source_uri", "mem.hdf5"), task="Lift",
                   stream_info={"obs/robot0_eef_pos": StreamInfo(names=["x", "y", "z"], units="m")}, **kw)


def test_tensorstore_reads_every_array_of_a_store_with_every_stream_kind(store_path: Path) -> None:
    pytest.importorskip("tensorstore")
    def make(i: int) -> Episode:
        kind = i % 5
        ep = _episode(3 + i % 4, i, actions=kind != 2, image=kind != 4, optimal=[True, False, None][i % 3],
                      success=[True, False, None][i % 3], quality="better" if kind == 0 else None,
                      tags=["mask/train"] if i % 2 else [], attrs={"operator": "Zoë 😀", "i": i, "model": "x" * 3000},
                      source_uri="démo.hdf5" if i == 7 else "mem.hdf5",
                      report={"sync": {"skew_ms": 1.5}} if kind == 3 else None, terminal_obs=kind == 1)
        if kind == 1:
            ep.streams["action"][-1] = np.nan  # a final observation without an action
        return ep

    # images in zstd:3, the layout of zarr core codecs that any zarr v3 reader opens (the default
    # zstd-dict codec is read by zarr-python with ldp-data installed: tests/test_store_layout.py)
    with Store.create(store_path, steps_per_shard=8, image_codec="zstd:3") as st, st.operation("ingest", {"n": 40}):
        for i in range(40):
            st.append_episode(make(i))
    # reopened: appends continue partly filled chunks; past one batch of pending rows (64); the
    # attrs column's bytes cross several 64 KB chunks
    with Store.open(store_path, mode="a") as st, st.operation("ingest", {"n": 30}):
        for i in range(40, 70):
            st.append_episode(make(i))
    with Store.open(store_path, mode="a") as st:
        label(st, "id in 10..14", LabelChange(strip_actions=True))
        label(st, "optimal=true", LabelChange(add_tags=["reviewed", "qualité"], quality="okay"))
        split_fractions(st, "default", val=0.2, seed=0)
        with st.operation("report"):
            st.set_episode_report(5, {"checked": "Łukasz"})
        rng = np.random.default_rng(1)
        with st.operation("latents"):
            st.write_derived_stream("latent/vae", [4], "float32", {"vae_checkpoint": "abc"},
                                    [(0, rng.standard_normal((st.n_steps, 4)).astype(np.float32))])
    st = Store.open(store_path)
    recs = st.episodes()
    assert any(r.actions_stripped for r in recs) and any(r.terminal_obs for r in recs)
    assert any(not r.has_actions and not r.actions_stripped for r in recs)
    assert all(r.splits for r in recs) and any("qualité" in r.tags for r in recs)
    assert n_arrays_expected(st) == assert_tensorstore_reads_what_store_returns(store_path)


def n_arrays_expected(st: Store) -> int:
    return len(st.stream_specs) + 1 + 8 + 2 * len(TEXT_NODES)


def test_version_1_text_is_what_tensorstore_cannot_open() -> None:
    """Why version 2 exists: the fixture's string arrays fail in tensorstore, its numbers do not."""
    pytest.importorskip("tensorstore")
    np.testing.assert_array_equal(ts_read(FIXTURE, "meta/episode_ends")[: EXPECTED["n_episodes"]],
                                  EXPECTED["episode_ends"])
    with pytest.raises(ValueError, match="string"):
        ts_read(FIXTURE, "meta/episodes/task")


def _facts(path: Path) -> dict[str, Any]:
    """The parts of tests/data/make_store_v1.py's record that a migration must keep."""
    from tests.data.make_store_v1 import expected

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StoreFormatWarning)
        return expected(path)


KEPT = ("n_episodes", "n_steps", "episode_ends", "records", "attrs", "reports", "stream_specs", "streams", "reads")


# record fields added after format 1 was written, with the value an old episode must read as
NEWER_FIELDS = {"scores": {}, "trim_head": 0, "trim_tail": 0}


def assert_same_store(got: dict[str, Any], *, migrated: bool) -> None:
    for key in KEPT:
        if key == "records":
            assert [{k: v for k, v in r.items() if k not in NEWER_FIELDS} for r in got[key]] == EXPECTED[key], key
            assert all(r.get(k, v) == v for r in got[key] for k, v in NEWER_FIELDS.items()), key
            continue
        assert got[key] == EXPECTED[key], key
    if migrated:
        assert got["provenance"][:-1] == EXPECTED["provenance"]
        last = got["provenance"][-1]
        assert last["command"] == "migrate" and last["status"] == "ok" and last["index"] == len(EXPECTED["provenance"])
    else:
        assert got["provenance"] == EXPECTED["provenance"]


def test_version_1_store_opens_read_only_until_migrated(tmp_path: Path) -> None:
    path = tmp_path / "old.zarr"
    shutil.copytree(FIXTURE, path)
    with pytest.warns(StoreFormatWarning, match=r"format version 1 .*ldp-data migrate"):
        st = Store.open(path)
    assert st.format_version == 1 and st.info.pending_rows  # a writer died with rows pending
    assert_same_store(_facts(path), migrated=False)  # this version reads it as version 1 did
    with pytest.raises(StoreError, match=r"format version 1 .*run 'ldp-data migrate"):
        Store.open(path, mode="a")
    with pytest.raises(ReadOnlyStoreError, match="ldp-data migrate"):
        label(st, "id=0", LabelChange(add_tags=["x"]))
    with pytest.raises(StoreError, match="ldp-data migrate"):
        Store.open_or_create(path)

    res = migrate(path)
    assert (res.migrated, res.from_version, res.to_version, res.n_episodes) == (True, 1, SCHEMA_VERSION, 7)
    with warnings.catch_warnings():
        warnings.simplefilter("error", StoreFormatWarning)
        st = Store.open(path)
    assert st.format_version == SCHEMA_VERSION and st.info.commit.table_rows == st.n_episodes
    assert_same_store(_facts(path), migrated=True)
    for node in TEXT_NODES:  # finished: groups, version-1 chunks gone
        assert json.loads((path / node / "zarr.json").read_text())["node_type"] == "group"
        assert not (path / node / "c").exists()
    assert not migrate(path).migrated  # already current: nothing to do

    # the migrated store is an ordinary writable store; content hashes still find duplicates
    from tests.data.make_store_v1 import episode

    with Store.open(path, mode="a") as st, st.operation("again"):
        again = st.append_episode(episode(5, 0, optimal=True, success=True, quality="better", tags=["mask/train"],
                                          attrs={"model_file": "<mujoco model='lift'/>", "operator": "Zoë 😀"}))
        assert again.duplicate and again.duplicate_of == 0
        assert st.append_episode(episode(4, 99, tags=["new"])).id == 7
        label(st, "id=7", LabelChange(add_tags=["après"]))
    st = Store.open(path)
    assert st.episode(7).tags == ["après", "new"] and st.episodes()[:7] == [EpisodeRecord(**r) for r in EXPECTED["records"]]
    pytest.importorskip("tensorstore")
    assert_tensorstore_reads_what_store_returns(path)


def test_cli_migrate_and_the_one_line_notice(tmp_path: Path) -> None:
    path = tmp_path / "old.zarr"
    shutil.copytree(FIXTURE, path)
    log = run_cli("log", str(path))
    assert log.returncode == 0, log.stderr
    notice = [ln for ln in log.stderr.splitlines() if "StoreFormatWarning" in ln]
    assert len(notice) == 1 and "ldp-data migrate" in notice[0] and "Traceback" not in log.stderr
    assert "ingest fixture" in log.stderr  # and the log itself is printed
    assert_one_line_error(run_cli("label", str(path), "--where", "id=0", "--tag", "x"), "StoreError",
                          "format version 1", "ldp-data migrate")
    proc = run_cli("migrate", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["migrated"] and res["from_version"] == 1 and res["to_version"] == SCHEMA_VERSION
    proc = run_cli("migrate", str(path))
    assert proc.returncode == 0 and "already format version" in proc.stderr


def _migrate_in_child(path: Path, limit: int, action: Any = None) -> tuple[int, int]:
    """Run ``migrate(path)`` (or ``action()``) in a forked child that SIGKILLs itself just before
    its ``limit``-th file write or tree deletion (0: never). Returns ``(signal or 0, writes)``."""
    import zarr.storage._local as local

    from ldp_data.store import _direct
    from ldp_data.store import migrate as mig

    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: count, die at the chosen write, never return into pytest
        try:
            os.close(read_fd)
            count = [0]

            def wrap(fn: Any, victim_arg: bool = False) -> Any:
                def inner(*a: Any, **k: Any) -> Any:
                    count[0] += 1
                    if count[0] == limit:
                        victim = Path(a[0]) if victim_arg else None
                        if victim is not None and victim.is_dir():  # die half-way through a deletion
                            files = sorted(f for f in victim.rglob("*") if f.is_file())
                            if files:
                                files[0].unlink()
                        os.kill(os.getpid(), signal.SIGKILL)
                    return fn(*a, **k)
                return inner

            local._put = wrap(local._put)  # every zarr file write (an atomic replace)
            _direct._atomic_write = wrap(_direct._atomic_write)  # the store's own file writes
            mig._remove_tree = wrap(mig._remove_tree, True)  # deletions of staged / old trees
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                action() if action is not None else mig.migrate(path)
            os.write(write_fd, str(count[0]).encode())
            os._exit(0)
        except BaseException:  # noqa: BLE001 - report as a distinct exit code
            os._exit(3)
    os.close(write_fd)
    _, status = os.waitpid(pid, 0)
    out = os.read(read_fd, 64).decode()
    os.close(read_fd)
    if os.WIFSIGNALED(status):
        return os.WTERMSIG(status), 0
    assert os.WEXITSTATUS(status) == 0, f"migrate failed in the child (exit {os.WEXITSTATUS(status)})"
    return 0, int(out)


def _kill_points(n: int, commit: int, every: bool) -> list[int]:
    """Where to kill: ``commit`` is the write of the root attribute (the commit point), ``n`` the
    writes of a whole run. Each text node's stage is the same 6 writes (2 deletions, 2 array
    creations, 2 chunk writes), each one's finish 2 (group metadata, deletion)."""
    if every:  # slow: every kind of write of every phase
        return sorted(set(range(1, 15)) | set(range(commit - 2, min(n, commit + 29) + 1)) | set(range(1, n + 1, 5)))
    # in staging, just before / after the commit, in finishing, in the closing writer's trim
    return sorted({commit // 2, commit, commit + 1, commit + 12, n - 3})


def _commit_write(path: Path) -> int:
    """The number of the write that replaces the root zarr.json (the commit point) in a migration."""
    import zarr.storage._local as local

    from ldp_data.store import _direct
    from ldp_data.store import migrate as mig

    seen: list[str] = []
    real = local._put, _direct._atomic_write, mig._remove_tree

    def note(fn: Any) -> Any:
        def inner(p: Any, *a: Any, **k: Any) -> Any:
            seen.append(str(p))
            return fn(p, *a, **k)
        return inner

    local._put, _direct._atomic_write, mig._remove_tree = (note(f) for f in real)
    try:
        migrate(path)
    finally:
        local._put, _direct._atomic_write, mig._remove_tree = real
    return seen.index(str(path / "zarr.json")) + 1


def _version(path: Path) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StoreFormatWarning)
        return Store.open(path).format_version


@pytest.mark.parametrize("every", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_migrate_killed_anywhere_opens_and_a_rerun_completes(tmp_path: Path, every: bool) -> None:
    """kill -9 at a write of the migration (every one of them, when slow tests run): the store
    opens, as version 1 or 2, with the same content; running migrate again completes it."""
    whole = tmp_path / "whole.zarr"
    shutil.copytree(FIXTURE, whole)
    sig, n_writes = _migrate_in_child(whole, 0)
    assert sig == 0 and n_writes > 30  # staging 13 text nodes, the commit, finishing, the writer's close
    shutil.rmtree(whole)
    shutil.copytree(FIXTURE, whole)
    commit = _commit_write(whole)
    versions = []
    for k in _kill_points(n_writes, commit, every):
        path = tmp_path / f"k{k}.zarr"
        shutil.copytree(FIXTURE, path)
        sig, _ = _migrate_in_child(path, k)
        assert sig == signal.SIGKILL, k
        got = _facts(path)  # it opens, whichever version it is now
        versions.append(_version(path))
        assert versions[-1] == (1 if k <= commit else SCHEMA_VERSION), k
        assert_same_store(got, migrated=versions[-1] == SCHEMA_VERSION)
        if k % 2:  # killed again in the rerun (if it gets that far), before the rerun that completes
            _migrate_in_child(path, max(1, k // 2))
            assert_same_store(_facts(path), migrated=_version(path) == SCHEMA_VERSION)
        res = migrate(path)  # the rerun completes
        assert res.to_version == SCHEMA_VERSION
        assert_same_store(_facts(path), migrated=True)
        for node in TEXT_NODES:
            assert json.loads((path / node / "zarr.json").read_text())["node_type"] == "group", (k, node)
            assert not (path / node / "c").exists(), (k, node)
        shutil.rmtree(path)
    assert 1 in versions and SCHEMA_VERSION in versions  # kills fell both sides of the commit point


@pytest.mark.parametrize("every", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_killed_label_leaves_every_text_row_whole(store_path: Path, every: bool) -> None:
    """kill -9 at a write (every write, when slow tests run) of a label that edits text (tags, quality) and flags: a reader sees
    each row old or new, never torn; the next writer finishes (journal) or never started it."""
    with Store.create(store_path) as st, st.operation("ingest"):
        for i in range(30):
            st.append_episode(_episode(3, i, image=False, tags=["mask/train"] if i % 2 else [], quality="okay"))
    before = Store.open(store_path).episodes()
    pristine = store_path.with_name("pristine.zarr")
    shutil.copytree(store_path, pristine)

    def edit() -> None:
        with Store.open(store_path, mode="a") as st:
            label(st, "id in 3..26", LabelChange(add_tags=["reviewed — ok"], quality="better", optimal=False))

    sig, n_writes = _migrate_in_child(store_path, 0, edit)
    assert sig == 0 and n_writes > 5
    after = Store.open(store_path).episodes()
    assert after != before and sum(a != b for a, b in zip(after, before, strict=True)) == 24
    for k in range(1, n_writes + 1) if every else sorted({1, n_writes // 3, n_writes // 2, 2 * n_writes // 3}):
        shutil.rmtree(store_path)
        shutil.copytree(pristine, store_path)
        assert _migrate_in_child(store_path, k, edit)[0] == signal.SIGKILL, k
        seen = Store.open(store_path).episodes()  # a reader, before any writer recovers
        for r, b, a in zip(seen, before, after, strict=True):  # columns land one by one, each whole
            for field, value in r.model_dump().items():
                assert value in (getattr(b, field), getattr(a, field)), (k, r.id, field, value)
        with Store.open(store_path, mode="a"):
            pass  # recovery: re-applies the journal if it was written
        final = Store.open(store_path).episodes()
        assert final in (before, after), k
        assert_tensorstore_text_matches(store_path)


def assert_tensorstore_text_matches(path: Path) -> None:
    pytest.importorskip("tensorstore")
    st = Store.open(path)
    assert records_from_columns(path, st.n_episodes) == st.episodes()


def test_text_group_attributes_follow_their_schema(store_path: Path) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    import zarr

    from ldp_data.schemas import SCHEMA_DIR

    schema = json.loads((SCHEMA_DIR / "text-column.schema.json").read_text())
    Store.create(store_path).close()
    root = zarr.open_group(str(store_path), mode="r")
    kinds = {}
    for node in TEXT_NODES:
        attrs = root[node].attrs["ldp_data_text"]
        jsonschema.validate(attrs, schema)
        kinds[node.rsplit("/", 1)[-1]] = attrs["values"]
    assert kinds["tags"] == kinds["attrs"] == kinds["provenance"] == "json" and kinds["task"] == "text"
