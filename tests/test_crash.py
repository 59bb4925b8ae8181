"""Crash safety where it is hardest: a SIGKILL *inside* a file write (temporary file written,
rename not done), then a different episode appended and the store compared with a clean build.

The killing writer is ``tests/crash_child.py``; each test checks that it really was killed at
the planned write (exit by SIGKILL), so a change that moves or removes that write fails here
instead of passing unnoticed.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ldp_data.curation import LabelChange, label, split_fractions
from ldp_data.episode import Episode
from ldp_data.store import Store

from .helpers import ROOT, store_fingerprint
from .test_store import make_episode


def small_episode(i: int, *, key: str = "s") -> Episode:
    """A two-step episode (many of them stay fast)."""
    return make_episode(2, seed=i, image=4, key=key)


def kill_child(store: Path, scenario: str, *extra: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "tests.crash_child", str(store), scenario, *extra],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == -9, (proc.returncode, proc.stdout, proc.stderr)  # killed where planned


def other_episodes() -> list[Episode]:
    """Different from what the killed writer was writing: shorter, one without images, one
    without actions, so leftovers of the killed write would show wherever they were not trimmed."""
    no_image = make_episode(4, seed=31, key="o")
    del no_image.streams["obs/agentview_image"]
    return [make_episode(3, seed=30, key="o"), no_image, make_episode(5, seed=32, actions=False, key="o")]


def arrays_on_disk(path: Path) -> dict[str, tuple[int, ...]]:
    """Every array under ``data/`` as plain zarr sees it (name -> shape)."""
    import zarr

    from ldp_data.store.store import _iter_arrays

    return {name: arr.shape for name, arr in _iter_arrays(zarr.open_group(str(path / "data"), mode="r"))}


def build(path: Path, episodes: list[Episode], **create: str) -> str:
    with Store.create(path, **create) as st, st.operation("test"):
        for e in episodes:
            assert not st.append_episode(e).duplicate
    return store_fingerprint(path)


@pytest.mark.parametrize("codec", ["zstd:3", "blosc-lz4:5"])  # the direct writer; zarr's own writer
def test_kill_inside_the_commit_write(tmp_path: Path, codec: str) -> None:
    """Killed with the 3rd episode's new root ``zarr.json`` written to a temporary file but not
    renamed: the store is the 2-episode one; an append of other episodes then gives exactly the
    store a clean build of those episodes gives (leftover rows of the killed episode trimmed or
    overwritten with fill, its new stream dropped)."""
    store = tmp_path / "killed.zarr"
    kill_child(store, "commit", codec)
    kept = [make_episode(7, seed=i) for i in range(2)]
    assert store_fingerprint(store) == build(tmp_path / "clean2.zarr", kept, image_codec=codec)
    with Store.open(store, mode="a") as st, st.operation("rerun"):
        for e in other_episodes():
            assert not st.append_episode(e).duplicate
    assert store_fingerprint(store) == build(tmp_path / "clean.zarr", kept + other_episodes(), image_codec=codec)
    assert arrays_on_disk(store) == arrays_on_disk(tmp_path / "clean.zarr")  # obs/extra is gone
    with Store.open(store) as st:  # the data rows of the killed episode are gone, not just hidden
        assert st.array("obs/agentview_image").shape[0] == st.n_steps == 14 + 12
        rows = st.array("obs/agentview_image")[17:21]  # episode 3 has no images: fill, not leftovers
        np.testing.assert_array_equal(rows, np.zeros((4, 16, 16, 3), np.uint8))


@pytest.mark.parametrize(("when", "kept"), [("inside", 3), ("after", 6)])
def test_kill_with_grouped_commits(tmp_path: Path, when: str, kept: int) -> None:
    """Appends committed in groups of 3: killed inside the 2nd group's root write, the store is
    the 1st group's (the files the killed commit counted on were written, but its commit point
    was not); killed after 8 appends, it is the first 2 groups' 6 episodes. A rerun of all 8 in
    groups skips the committed ones and gives the clean build of all 8."""
    store = tmp_path / "killed.zarr"
    kill_child(store, "group", when)
    eps = [make_episode(7, seed=i) for i in range(8)]
    assert store_fingerprint(store) == build(tmp_path / "clean_kept.zarr", eps[:kept])
    with Store.open(store, mode="a") as st, st.operation("rerun"), st.grouped_commits(1e9, 3):
        results = [st.append_episode(e) for e in eps]
    assert [r.duplicate for r in results] == [True] * kept + [False] * (8 - kept)
    assert store_fingerprint(store) == build(tmp_path / "clean.zarr", eps)


def test_kill_during_the_batched_table_row_copy(tmp_path: Path) -> None:
    """> 64 episodes: the append that moves the 64 pending table rows into the column arrays is
    killed part-way through those column writes. Every committed row survives intact."""
    store = tmp_path / "killed.zarr"
    kill_child(store, "rowcopy")
    kept = [small_episode(i) for i in range(63)]
    assert store_fingerprint(store) == build(tmp_path / "clean63.zarr", kept)
    more = [small_episode(i, key="m") for i in range(100, 110)]  # crosses the next copy at 64
    with Store.open(store, mode="a") as st, st.operation("rerun"):
        for e in more:
            assert not st.append_episode(e).duplicate
        assert st.info.commit.table_rows == 64 and len(st.info.pending_rows) == 9
    assert store_fingerprint(store) == build(tmp_path / "clean73.zarr", kept + more)
    with Store.open(store) as st:
        assert [r.source_key for r in st.episodes()] == [e.source_key for e in kept + more]


def _journal_case(tmp_path: Path, scenario: str, apply) -> None:  # type: ignore[no-untyped-def]
    store, clean = tmp_path / "killed.zarr", tmp_path / "clean.zarr"
    build(store, [make_episode(4, seed=i) for i in range(10)])
    shutil.copytree(store, clean)
    before = store_fingerprint(store)
    with Store.open(clean, mode="a") as st:
        apply(st)
    want = store_fingerprint(clean)
    assert want != before
    kill_child(store, scenario)
    import zarr

    assert zarr.open_group(str(store), mode="r")["meta"].attrs.get("pending_update")  # killed mid-way
    # a reader before any writer comes sees the edit whole (the journal is the edit's commit)
    assert store_fingerprint(store) == want
    Store.open(store, mode="a").close()  # a writer re-applies the journal on disk
    assert "pending_update" not in zarr.open_group(str(store), mode="r")["meta"].attrs
    assert store_fingerprint(store) == want


def test_label_killed_mid_way_is_recovered(tmp_path: Path) -> None:
    _journal_case(tmp_path, "label",
                  lambda st: label(st, None, LabelChange(optimal=False, quality="bad", add_tags=["crash"])))


def test_split_killed_mid_way_is_recovered(tmp_path: Path) -> None:
    _journal_case(tmp_path, "split", lambda st: split_fractions(st, "s", val=0.3, seed=0))


def test_zarr_floor_has_atomic_writes() -> None:
    """The commit point is one file replace; zarr-python writes files atomically (temporary
    file + rename) only from 3.1.3 on, so that is the floor the project declares."""
    text = (ROOT / "pyproject.toml").read_text()
    m = re.search(r'"zarr>=([0-9.]+)', text)
    assert m, "pyproject.toml declares no zarr floor"
    floor = tuple(int(x) for x in m.group(1).split("."))
    assert floor >= (3, 1, 3), f"zarr>={m.group(1)} allows versions whose writes are not atomic"
    from importlib.metadata import version

    installed = tuple(int(x) for x in re.findall(r"\d+", version("zarr"))[:3])
    assert installed >= (3, 1, 3)


@pytest.mark.parametrize("n", [1, 63, 64, 65, 130])
def test_episode_table_rows_across_copies(tmp_path: Path, n: int) -> None:
    """Rows read back the same whether they sit in the commit record or the column arrays, on
    either side of each batched copy, and after reopening."""
    eps = [small_episode(i) for i in range(n)]
    path = tmp_path / "s.zarr"
    with Store.create(path) as st, st.operation("t"):
        for e in eps:
            st.append_episode(e)
        live = [r.model_dump() for r in st.episodes()]
        assert st.info.commit.table_rows == 64 * (n // 64)
    with Store.open(path) as st:
        assert [r.model_dump() for r in st.episodes()] == live
        assert [r.source_key for r in st.episodes()] == [e.source_key for e in eps]
        assert [r.start for r in st.episodes()] == [2 * i for i in range(n)]
        assert st.info.commit.table_rows == n  # close() copied the rest
