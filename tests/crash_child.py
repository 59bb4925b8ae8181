"""A writer that SIGKILLs itself at a chosen file write, for tests/test_crash.py.

``python -m tests.crash_child STORE SCENARIO [IMAGE_CODEC]`` (run from the project root). The kill lands
*inside* a write: after zarr (or the direct writer) has written the temporary file and before
the rename that publishes it, or — if a zarr without atomic writes writes the file in place —
half-way through writing it. Scenarios:

* ``commit``   append 5 episodes; die inside the 3rd episode's commit (the root ``zarr.json``);
  that episode brings a new stream, ``obs/extra``.
* ``group``    append 8 episodes in groups of 3 (``Store.grouped_commits``); die inside the root
  ``zarr.json`` write of the 2nd group's commit (``inside``) or after the 8th append (``after``).
* ``rowcopy``  append 70 tiny episodes; die inside the batched copy of the 64 pending table rows
  into the column arrays (at the 3rd column chunk file of that copy, not the resizes before it).
* ``label``    label every episode (optimal, quality and a tag: three columns); die after the
  journal and the first column are written, before the second column.
* ``split``    split the store; die after the journal is written, before the column.
"""

from __future__ import annotations

import os
import pathlib
import signal
import sys
from pathlib import Path

import numpy as np

STORE = Path(sys.argv[1]).absolute()
SCENARIO = sys.argv[2]
STATE = {"armed": False, "count": 0, "kill_at": 1, "under": STORE / "zarr.json"}


def die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _hit(target: object) -> bool:
    t = Path(os.path.abspath(str(target)))
    under = STATE["under"]
    if t == under:
        return True
    if under not in t.parents:  # type: ignore[operator]
        return False
    return not STATE.get("chunks_only") or "c" in t.relative_to(under).parts  # type: ignore[arg-type]


def _count_and_maybe_die(target: object) -> None:
    if STATE["armed"] and _hit(target):
        STATE["count"] += 1  # type: ignore[operator]
        if STATE["count"] == STATE["kill_at"]:
            die()


_real_replace = pathlib.Path.replace
_real_os_replace = os.replace
_real_open = pathlib.Path.open


def _replace(self: pathlib.Path, target: object) -> pathlib.Path:
    _count_and_maybe_die(target)  # the temporary file is complete; the rename has not happened
    return _real_replace(self, target)  # type: ignore[arg-type]


def _os_replace(src: object, dst: object, *a: object, **kw: object) -> None:
    _count_and_maybe_die(dst)
    _real_os_replace(src, dst, *a, **kw)  # type: ignore[arg-type]


class _HalfWriter:
    """A file written in place (no temporary file): write half of the bytes, then die."""

    def __init__(self, fh: object) -> None:
        self.fh = fh

    def write(self, data: object) -> int:
        b = bytes(memoryview(data))  # type: ignore[arg-type]
        self.fh.write(b[: len(b) // 2])  # type: ignore[attr-defined]
        self.fh.flush()  # type: ignore[attr-defined]
        die()
        return 0

    def __enter__(self) -> _HalfWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.fh.close()  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> object:
        return getattr(self.fh, name)


def _open(self: pathlib.Path, mode: str = "r", *a: object, **kw: object) -> object:
    fh = _real_open(self, mode, *a, **kw)  # type: ignore[arg-type]
    if ("w" in mode or "+" in mode) and STATE["armed"] and _hit(self):
        STATE["count"] += 1  # type: ignore[operator]
        if STATE["count"] == STATE["kill_at"]:
            return _HalfWriter(fh)
    return fh


pathlib.Path.replace = _replace  # type: ignore[method-assign]
pathlib.Path.open = _open  # type: ignore[method-assign]
os.replace = _os_replace


def main() -> None:
    from ldp_data.curation import LabelChange, label, split_fractions
    from ldp_data.store import Store
    from ldp_data.store import store as store_mod
    from tests.test_crash import small_episode
    from tests.test_store import make_episode

    real_commit = store_mod.Store._commit
    real_apply = store_mod.Store._apply_journal
    if SCENARIO == "commit":
        commits = [0]

        def commit(self: Store, info: object, **kw: object) -> None:
            commits[0] += 1
            STATE["armed"] = commits[0] == 3  # the 3rd episode's data and row are written
            real_commit(self, info, **kw)  # type: ignore[arg-type]

        store_mod.Store._commit = commit  # type: ignore[method-assign]
        codec = sys.argv[3] if len(sys.argv) > 3 else "zstd:3"
        with Store.open_or_create(STORE, image_codec=codec) as st, st.operation("test"):
            for i in range(5):
                ep = make_episode(7, seed=i)
                if i == 2:  # the killed episode also brings a new stream (created before its commit)
                    ep.streams["obs/extra"] = np.ones((7, 2), np.float32)
                st.append_episode(ep)
    elif SCENARIO == "group":  # grouped commits of 3 appends; killed inside the 2nd group's commit or after 8
        inside = sys.argv[3] == "inside"
        with Store.open_or_create(STORE) as st, st.operation("test"), st.grouped_commits(1e9, 3):
            for i in range(8):
                st.append_episode(make_episode(7, seed=i))
                STATE["armed"] = inside and i >= 3  # the next root write is the 2nd group's commit
            die()
    elif SCENARIO == "rowcopy":
        STATE.update(under=STORE / "meta" / "episodes", kill_at=3, chunks_only=True)  # not the resizes
        with Store.open_or_create(STORE) as st, st.operation("test"):
            for i in range(70):
                STATE["armed"] = st.n_episodes == 63  # this append copies the 64 pending rows
                st.append_episode(small_episode(i))
    elif SCENARIO in ("label", "split"):
        STATE.update(under=STORE / "meta" / "episodes", kill_at=2 if SCENARIO == "label" else 1, chunks_only=True)

        def apply(self: Store, journal: dict) -> None:
            STATE["armed"] = True  # the journal is on disk
            real_apply(self, journal)

        store_mod.Store._apply_journal = apply  # type: ignore[method-assign]
        with Store.open(STORE, mode="a") as st:
            if SCENARIO == "label":
                label(st, None, LabelChange(optimal=False, quality="bad", add_tags=["crash"]))
            else:
                split_fractions(st, "s", val=0.3, seed=0)
    else:
        raise SystemExit(f"unknown scenario {SCENARIO}")
    print("finished without being killed")


if __name__ == "__main__":
    main()
