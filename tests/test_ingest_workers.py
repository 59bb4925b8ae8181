"""Ingest with workers (``ingest robomimic --workers N``): the store is the same as a serial
ingest — the same episodes in the same order with the same content hashes and bytes — and a bad
file still fails the whole command with one line naming file, episode and field."""

from __future__ import annotations

import functools
from pathlib import Path

import h5py
import numpy as np
import pytest

from ldp_data.errors import SourceFieldError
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


def _ingest(files: list[Path], store: Path, workers: int, fpc: int = 4) -> dict:
    factories = iter_factories([str(f) for f in files], functools.partial(RobomimicSource, options=RobomimicOptions()))
    with Store.create(store, frames_per_chunk=fpc) as st:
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
    with h5py.File(bad, "a") as f:  # a corrupt compressed image chunk: validation reads no frames, the worker does
        frames = f["data/demo_2/obs/agentview_image"][()]
        del f["data/demo_2/obs/agentview_image"]
        ds = f.create_dataset("data/demo_2/obs/agentview_image", data=frames, compression="gzip", chunks=frames.shape)
        info = ds.id.get_chunk_info(0)
    with open(bad, "r+b") as fh:
        fh.seek(info.byte_offset + 8)
        fh.write(b"\xff" * 64)
    for workers in (1, 2):
        with pytest.raises(SourceFieldError, match=r"bad\.hdf5: data/demo_2|bad\.hdf5: demo_2: data: cannot be read"):
            _ingest([files[1], bad], tmp_path / f"w{workers}.zarr", workers)
        assert not (tmp_path / f"w{workers}.zarr").exists()  # a failed first ingest leaves nothing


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
