"""robomimic ingest: demo naming, obs/next_obs, masks → tags/quality, flags, options, bad inputs."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from ldp_data.errors import SourceError, SourceFieldError
from ldp_data.sources.base import ingest_sources, resize_images
from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource, demo_keys_sorted
from ldp_data.store import Store

from .helpers import assert_one_line_error, run_cli, store_fingerprint

MakeFile = Callable[..., Path]


def ingest(store_path: Path, *files: Path, **opts: object) -> dict:
    with Store.open_or_create(store_path) as st:
        o = RobomimicOptions(**opts)  # type: ignore[arg-type]
        return ingest_sources(st, [lambda f=f: RobomimicSource(f, o) for f in files],
                              command="ingest robomimic", args={}).as_dict()


def test_numeric_demo_order() -> None:
    assert demo_keys_sorted(["demo_10", "demo_2", "demo_1", "mask", "demo_x"]) == ["demo_1", "demo_2", "demo_10"]


@pytest.mark.parametrize("first,skip", [(0, ()), (1, ()), (0, (1, 3))])
def test_every_demo_read_back_equal(make_robomimic: MakeFile, store_path: Path, first: int, skip: tuple) -> None:
    path = make_robomimic(n_demos=4, length=[5, 11, 7, 9], first_index=first, skip=skip)
    summary = ingest(store_path, path)
    assert summary["added"] == 4 and summary["steps_added"] == 5 + 11 + 7 + 9 + 4
    st = Store.open(store_path)
    with h5py.File(path) as f:
        names = demo_keys_sorted(list(f["data"]))
        assert [r.source_key for r in st.episodes()] == [f"data/{n}" for n in names]
        for rec, name in zip(st.episodes(), names, strict=True):
            g = f["data"][name]
            n = g["actions"].shape[0]
            assert rec.length == n + 1 and rec.terminal_obs
            got = st.read_episode(rec.id)
            for key in g["obs"]:
                want = np.concatenate([g["obs"][key][()], g["next_obs"][key][-1:]])
                np.testing.assert_array_equal(got[f"obs/{key}"], want.astype(got[f"obs/{key}"].dtype))
            np.testing.assert_allclose(got["action"][:n], g["actions"][()], rtol=1e-6)
            assert np.isnan(got["action"][n]).all() and got["action_valid"].tolist() == [True] * n + [False]
            np.testing.assert_array_equal(got["state"][:n], g["states"][()])
            np.testing.assert_array_equal(got["reward"][:n], g["rewards"][()])
            np.testing.assert_array_equal(got["done"][:n], g["dones"][()].astype(bool))
            assert st.episode_attrs(rec.id)["model_file"] == g.attrs["model_file"]
            assert st.episode_attrs(rec.id)["file"]["env_args"]["env_name"] == "Lift"
            # one canonical name per task (rollouts say 'lift' too); the file's spelling is kept
            assert rec.task == "lift" and st.episode_attrs(rec.id)["source_task"] == "Lift"
            assert rec.optimal is True and rec.has_actions


def test_masks_become_tags_and_quality(make_robomimic: MakeFile, store_path: Path) -> None:
    masks = {"better": [0], "okay": [1], "worse": [2, 3], "train": [0, 1, 2], "valid": [3],
             "worse_operator_1": [2], "worse_operator_2": [3], "okay_better": [0, 1]}
    path = make_robomimic(n_demos=4, masks=masks)
    ingest(store_path, path)
    st = Store.open(store_path)
    recs = st.episodes()
    assert [r.quality for r in recs] == ["better", "okay", "worse", "worse"]
    assert recs[0].tags == ["better", "okay_better", "train"]
    assert recs[3].tags == ["valid", "worse", "worse_operator_2"]
    assert st.episode_attrs(2)["operator"] == "worse_1" and st.episode_attrs(3)["operator"] == "worse_2"
    assert [r.id for r in st.episodes("tag:worse*")] == [2, 3]
    assert [r.id for r in st.episodes("quality=okay")] == [1]


def test_same_file_twice_adds_nothing(make_robomimic: MakeFile, store_path: Path) -> None:
    path = make_robomimic(n_demos=3)
    ingest(store_path, path)
    before = store_fingerprint(store_path)
    again = ingest(store_path, path)
    assert again["added"] == 0 and again["duplicates"] == 3
    assert store_fingerprint(store_path) == before


def test_obs_keys_image_size_and_flip(make_robomimic: MakeFile, store_path: Path) -> None:
    path = make_robomimic(n_demos=2, image_size=84)
    ingest(store_path, path, obs_keys=["agentview_image", "robot0_eef_pos"], image_size=(64, 64), flip_images=True)
    st = Store.open(store_path)
    assert sorted(s for s in st.stream_names if s.startswith("obs/")) == ["obs/agentview_image", "obs/robot0_eef_pos"]
    spec = st.stream_specs["obs/agentview_image"]
    assert spec.shape == [64, 64, 3] and spec.resize == "area 84x84->64x64"
    with h5py.File(path) as f:
        src = f["data/demo_0/obs/agentview_image"][()]
    want = resize_images(np.ascontiguousarray(src[:, ::-1]), (64, 64))
    np.testing.assert_array_equal(st.read_episode(0)["obs/agentview_image"][:-1], want)


def test_resize_is_area_average() -> None:
    frames = np.zeros((1, 4, 4, 3), np.uint8)
    frames[0, :2, :2] = 200  # top-left 2x2 block bright
    out = resize_images(frames, (2, 2))
    assert out[0, 0, 0, 0] == 200 and out[0, 1, 1, 0] == 0


def test_flags_options(make_robomimic: MakeFile, store_path: Path) -> None:
    rollouts = make_robomimic("rollouts.hdf5", n_demos=4, success=[True, False, False, True], seed=5)
    ingest(store_path, rollouts, optimality="from-success")
    demos = make_robomimic("demos.hdf5", n_demos=2, seed=9)
    ingest(store_path, demos, no_actions=True)
    st = Store.open(store_path)
    assert [(r.success, r.optimal) for r in st.episodes("key=data/demo_* and source=robomimic")][:4] == [
        (True, True), (False, False), (False, False), (True, True)]
    af = st.episodes("uri=*demos.hdf5")
    assert all(r.has_actions is False and r.actions_stripped and r.optimal for r in af)
    assert not st.read_episode(af[0].id)["action_valid"].any()
    assert st.read_episode(af[0].id, include_stripped=True)["action_valid"][:-1].all()


def test_from_success_without_recorded_success_is_an_error(make_robomimic: MakeFile, store_path: Path) -> None:
    path = make_robomimic(n_demos=2)
    with pytest.raises(SourceFieldError, match=r"demo_0: success: .*records no success"):
        ingest(store_path, path, optimality="from-success")
    ingest(store_path, path, optimality="from-success", success_from="rewards")
    assert all(r.success is True for r in Store.open(store_path).episodes())


# -- bad inputs: one line naming file / demo / field, store unchanged --------------------------

def _corrupt(kind: str, path: Path) -> tuple[str, ...]:
    """Damage a good file in one way; return the pieces the error line must name."""
    if kind == "not-hdf5":
        path.write_text("this is not an HDF5 file\n")
        return (path.name, "not an HDF5 file")
    if kind == "empty":
        path.write_bytes(b"")
        return (path.name, "empty file")
    if kind == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 3])
        return (path.name,)
    with h5py.File(path, "r+") as f:
        g = f["data/demo_1"]
        if kind == "length-mismatch":
            obs = g["obs/robot0_eef_pos"][()]
            del g["obs/robot0_eef_pos"]
            g["obs/robot0_eef_pos"] = obs[:-2]
            return (path.name, "demo_1", "obs/robot0_eef_pos", "steps")
        if kind == "nan-actions":
            a = g["actions"][()]
            a[3, 2] = np.nan
            g["actions"][...] = a
            return (path.name, "demo_1", "actions", "NaN", "step 3")
        if kind == "missing-key":
            del g["obs/robot0_gripper_qpos"]
            return (path.name, "demo_1", "obs/robot0_gripper_qpos", "missing")
        if kind == "image-dtype":
            img = g["obs/agentview_image"][()].astype(np.float32)
            del g["obs/agentview_image"]
            g["obs/agentview_image"] = img
            return (path.name, "demo_1", "obs/agentview_image", "uint8")
        if kind == "no-demos":
            for k in list(f["data"]):
                del f["data"][k]
            return (path.name, "no data/demo_*")
    raise ValueError(kind)


BAD = ["not-hdf5", "empty", "truncated", "length-mismatch", "nan-actions", "missing-key", "image-dtype", "no-demos"]


@pytest.mark.parametrize("kind", BAD)
def test_bad_input_library(make_robomimic: MakeFile, store_path: Path, kind: str) -> None:
    good = make_robomimic("good.hdf5", n_demos=2, seed=1)
    ingest(store_path, good)
    before = store_fingerprint(store_path)
    bad = make_robomimic("bad.hdf5", n_demos=3, seed=2)
    needles = _corrupt(kind, bad)
    with pytest.raises(SourceError) as err:
        ingest(store_path, bad)
    msg = str(err.value)
    assert "\n" not in msg
    for n in needles:
        assert n in msg, (n, msg)
    assert store_fingerprint(store_path) == before


@pytest.mark.parametrize("kind", ["not-hdf5", "truncated", "nan-actions", "image-dtype"])
def test_bad_input_cli_one_line(make_robomimic: MakeFile, store_path: Path, kind: str) -> None:
    good = make_robomimic("good.hdf5", n_demos=2, seed=1)
    run_cli("ingest", "robomimic", str(good), "--store", str(store_path), check=True)
    before = store_fingerprint(store_path)
    bad = make_robomimic("bad.hdf5", n_demos=3, seed=2)
    needles = _corrupt(kind, bad)
    proc = run_cli("ingest", "robomimic", str(good), str(bad), "--store", str(store_path))
    line = assert_one_line_error(proc, *needles)
    assert line.startswith("Source")
    assert store_fingerprint(store_path) == before


def test_file_level_env_args_are_kept(make_robomimic: MakeFile, store_path: Path) -> None:
    path = make_robomimic(n_demos=1)
    ingest(store_path, path)
    attrs = Store.open(store_path).episode_attrs(0)
    with h5py.File(path) as f:
        assert attrs["file"]["env_args"] == json.loads(f["data"].attrs["env_args"])
        assert attrs["num_samples"] == f["data/demo_0"].attrs["num_samples"]


def test_gzip_chunks_inflated_on_threads_read_as_h5py_reads_them(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``read_dataset`` reads a gzip-only dataset chunked along time as raw chunks inflated on a
    thread pool: the same values, dtype and shape as ``ds[()]`` for one- and multi-frame chunks
    (a partial last chunk), and h5py's own read for every layout it does not take."""
    import h5py

    from ldp_data.sources import robomimic

    monkeypatch.setattr(robomimic, "_INFLATE_MIN_BYTES", 0)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (10, 6, 5, 3), dtype=np.uint8)
    floats = rng.standard_normal((10, 7))
    cases = {"gzip1": dict(chunks=(1, 6, 5, 3), compression="gzip"),
             "gzip4": dict(chunks=(4, 6, 5, 3), compression="gzip", compression_opts=9),
             "shuffle": dict(chunks=(2, 6, 5, 3), compression="gzip", shuffle=True),
             "split": dict(chunks=(1, 3, 5, 3), compression="gzip"),
             "lzf": dict(chunks=(1, 6, 5, 3), compression="lzf"),
             "plain": {}}
    seen = []
    real = robomimic.decode_pool
    monkeypatch.setattr(robomimic, "decode_pool", lambda: (seen.append(1), real())[1])
    with h5py.File(tmp_path / "f.hdf5", "w") as f:
        for name, kw in cases.items():
            f.create_dataset(name, data=frames, **kw)
        f.create_dataset("floats", data=floats, chunks=(3, 7), compression="gzip")
        f.create_dataset("empty_chunks", shape=(8, 6, 5, 3), dtype=np.uint8, chunks=(1, 6, 5, 3), compression="gzip")
    with h5py.File(tmp_path / "f.hdf5", "r") as f:
        for name in [*cases, "floats", "empty_chunks"]:
            seen.clear()
            got, want = robomimic.read_dataset(f[name]), f[name][()]
            np.testing.assert_array_equal(got, want)
            assert got.dtype == want.dtype and got.shape == want.shape and got.flags.writeable, name
            assert bool(seen) == (name in ("gzip1", "gzip4", "floats")), name  # which took the threaded path


def test_gzip_chunks_read_with_a_tail_row_out_of_order_and_without_a_file_descriptor(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``read_dataset(ds, tail)`` is ``ds[()]`` with ``tail``'s last row after it, whichever way
    the raw chunks are read: one read of chunks stored back to back, one read per chunk where
    they were written out of order, ``read_direct_chunk`` where the file has no descriptor
    (HDF5's in-memory driver); a tail of another dtype is joined as numpy would."""
    import h5py

    from ldp_data.sources import robomimic

    monkeypatch.setattr(robomimic, "_INFLATE_MIN_BYTES", 0)
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (9, 6, 5, 3), dtype=np.uint8)
    nxt = rng.integers(0, 256, (9, 6, 5, 3), dtype=np.uint8)
    path = tmp_path / "f.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("in_order", data=frames, chunks=(1, 6, 5, 3), compression="gzip")
        f.create_dataset("in_threes", data=frames, chunks=(3, 6, 5, 3), compression="gzip")
        backwards = f.create_dataset("backwards", shape=frames.shape, dtype=np.uint8, chunks=(2, 6, 5, 3),
                                     compression="gzip")
        for t in reversed(range(frames.shape[0])):
            backwards[t] = frames[t]
        f.create_dataset("next", data=nxt, chunks=(1, 6, 5, 3), compression="gzip")
        f.create_dataset("next_wide", data=nxt.astype(np.int16))
    runs: list[int] = []
    real_pread = robomimic.os.pread
    monkeypatch.setattr(robomimic.os, "pread", lambda fd, n, off: (runs.append(n), real_pread(fd, n, off))[1])
    for driver in ("sec2", "core"):
        with h5py.File(path, "r", driver=driver) as f:
            for name in ("in_order", "in_threes", "backwards"):
                runs.clear()
                for tail, want in ((None, frames), (f["next"], np.concatenate([frames, nxt[-1:]])),
                                   (f["next_wide"], np.concatenate([frames, nxt[-1:].astype(np.int16)]))):
                    got = robomimic.read_dataset(f[name], tail)
                    np.testing.assert_array_equal(got, want)
                    assert got.dtype == want.dtype and got.shape == want.shape and got.flags.writeable, (driver, name)
                if driver == "core":
                    assert not runs, name  # no descriptor: read_direct_chunk
                elif name == "backwards":
                    assert len(runs) == 2 * 5, runs  # five chunks, each stored apart (two threaded reads)
                else:
                    assert len(runs) == 2, runs  # the whole dataset in one read, twice
    # a user block before the HDF5 data: chunk_iter's offsets are from the file's start
    with h5py.File(tmp_path / "ub.hdf5", "w", userblock_size=1024) as f:
        f.create_dataset("x", data=frames, chunks=(1, 6, 5, 3), compression="gzip")
    runs.clear()
    with h5py.File(tmp_path / "ub.hdf5", "r") as f:
        np.testing.assert_array_equal(robomimic.read_dataset(f["x"]), frames)
        raw = robomimic._raw_chunks(f["x"], frames.shape[0], 1)
        assert raw is not None and [bytes(c) for c in raw] == [f["x"].id.read_direct_chunk((t, 0, 0, 0))[1]
                                                               for t in range(frames.shape[0])]
    assert len(runs) == 2, runs


def test_demo_members_answer_as_h5py_and_open_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``_Opened`` (a demo's members for the check and the read) says what h5py says of every
    path — nested, missing, below a dataset, a dangling soft link — and the check and the read
    of a file with nested observations each open a member at most once, with the same episodes
    as h5py's own reads."""
    from ldp_data.sources import robomimic

    path = tmp_path / "nested.hdf5"
    rng = np.random.default_rng(3)
    with h5py.File(path, "w") as f:
        for d in ("demo_0", "demo_1"):
            g = f.create_group(f"data/{d}")
            g.create_dataset("actions", data=rng.standard_normal((6, 2)))
            for grp in ("obs", "next_obs"):
                g.create_dataset(f"{grp}/eef", data=rng.standard_normal((6, 3)).astype(np.float32))
                g.create_dataset(f"{grp}/arm/joints", data=rng.standard_normal((6, 4)).astype(np.float32))
            g["obs/gone"] = h5py.SoftLink("/nowhere")
            g.attrs["num_samples"] = 6
    with h5py.File(path, "r") as f:
        g = f["data/demo_0"]
        o = robomimic._Opened(g)
        for p in ("actions", "obs", "obs/eef", "obs/arm", "obs/arm/joints", "obs/arm/nope", "obs/nope/x",
                  "actions/x", "obs/gone", "nope", "next_obs/arm/joints"):
            assert o.has(p) == (p in g), p
        flat = o.flat("obs")
        assert [k for k, _ in flat] == ["arm/joints", "eef"]  # the dangling link left out
        assert [ds.name for _, ds in flat] == ["/data/demo_0/obs/arm/joints", "/data/demo_0/obs/eef"]

    opened: list[tuple[str, str]] = []
    real = robomimic.child
    monkeypatch.setattr(robomimic, "child", lambda g, name: (opened.append((g.name, name)), real(g, name))[1])
    src = RobomimicSource(path, RobomimicOptions(obs_keys=("eef", "arm/joints")))
    src.validate()
    assert len(opened) == len(set(opened)) and ("/data/demo_1", "next_obs/arm/joints") in opened
    opened.clear()
    episodes = list(src.iter_episodes())
    assert len(opened) == len(set(opened))
    with h5py.File(path, "r") as f:
        for ep, d in zip(episodes, ("demo_0", "demo_1"), strict=True):
            g = f["data"][d]
            for key in ("eef", "arm/joints"):
                want = np.concatenate([g[f"obs/{key}"][()], g[f"next_obs/{key}"][-1:]])
                np.testing.assert_array_equal(ep.streams[f"obs/{key}"], want)
            np.testing.assert_array_equal(ep.streams["action"][:-1], g["actions"][()].astype(np.float32))
    src.close()
    with RobomimicSource(path) as every:  # the keys found by the walk: the dangling link is left out
        every.validate()
        assert {k for k in next(every.iter_episodes()).streams if k.startswith("obs/")} == {"obs/eef", "obs/arm/joints"}


def test_small_reads_as_h5py_reads_them(tmp_path: Path) -> None:
    """``read_whole`` (one low-level read) gives what ``ds[()]`` gives — values, dtype, shape —
    for floats, ints, bools, big-endian, scalar, empty and string datasets; ``_last_row_into``
    gives ``ds[-1]`` from the raw last chunk, full or partial, and declines (leaving the row as
    it was) for other filters, a chunk stored unfiltered, a contiguous dataset or another dtype."""
    from ldp_data.sources import robomimic

    rng = np.random.default_rng(4)
    frames = rng.integers(0, 256, (7, 6, 5, 3), dtype=np.uint8)
    with h5py.File(tmp_path / "f.hdf5", "w") as f:
        f["f32"] = rng.standard_normal((5, 3)).astype(np.float32)
        f["i64"] = rng.integers(-9, 9, (4,))
        f["bool"] = np.array([True, False, True])
        f["be"] = rng.standard_normal((3, 2)).astype(">f8")
        f["scalar"] = 2.5
        f["empty"] = np.zeros((0, 3), np.float32)
        f["text"] = np.array([b"a", b"bc"])
        for rows in (1, 4):
            f.create_dataset(f"gzip{rows}", data=frames, chunks=(rows, 6, 5, 3), compression="gzip")
        f.create_dataset("lzf", data=frames, chunks=(1, 6, 5, 3), compression="lzf")
        f.create_dataset("plain", data=frames)
        raw = f.create_dataset("unfiltered", shape=frames.shape, dtype=np.uint8, chunks=(1, 6, 5, 3), compression="gzip")
        for t in range(frames.shape[0]):
            raw.id.write_direct_chunk((t, 0, 0, 0), frames[t].tobytes(), filter_mask=1)
    with h5py.File(tmp_path / "f.hdf5", "r") as f:
        for name in ("f32", "i64", "bool", "be", "scalar", "empty", "text"):
            got, want = robomimic.read_whole(f[name]), f[name][()]
            np.testing.assert_array_equal(got, want)
            assert np.asarray(got).dtype == np.asarray(want).dtype and np.shape(got) == np.shape(want), name
        for name, takes in (("gzip1", True), ("gzip4", True), ("lzf", False), ("plain", False), ("unfiltered", False)):
            row = np.full((6, 5, 3), 7, np.uint8)
            assert robomimic._last_row_into(f[name], row) == takes, name
            np.testing.assert_array_equal(row, frames[-1] if takes else np.full((6, 5, 3), 7, np.uint8))
            np.testing.assert_array_equal(f["unfiltered"][-1], frames[-1])
        assert not robomimic._last_row_into(f["gzip1"], np.zeros((6, 5, 3), np.int16))


def test_a_short_camera_is_inflated_on_the_raw_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A 40-frame 84x84 camera (847 KB, as a quarter of the demos in real Lift renders are) is
    read from its raw chunks, not left to h5py (its zlib: ~2.6x slower a frame there); a
    one-frame dataset is left to h5py."""
    from ldp_data.sources import robomimic

    rng = np.random.default_rng(5)
    frames = rng.integers(0, 256, (40, 84, 84, 3), dtype=np.uint8)
    with h5py.File(tmp_path / "f.hdf5", "w") as f:
        f.create_dataset("short", data=frames, chunks=(1, 84, 84, 3), compression="gzip")
        f.create_dataset("one", data=frames[:1], chunks=(1, 84, 84, 3), compression="gzip")
    calls: list[str] = []
    real = robomimic._raw_chunks
    monkeypatch.setattr(robomimic, "_raw_chunks", lambda ds, *a: (calls.append(ds.name), real(ds, *a))[1])
    with h5py.File(tmp_path / "f.hdf5", "r") as f:
        np.testing.assert_array_equal(robomimic.read_dataset(f["short"]), frames)
        np.testing.assert_array_equal(robomimic.read_dataset(f["one"]), frames[:1])
    assert calls == ["/short"]
