"""Write the committed fixture ``tests/data/store-v1/``: a store of format version 1.

Run it with the ldp-data that wrote version 1 first on the path (commit 8f16b77, the last one
before format version 2), from a checkout of that commit::

    git archive 8f16b77 ldp_data | tar -x -C OLD && PYTHONPATH=OLD python tests/data/make_store_v1.py tests/data

It holds every stream kind (images, low-dim, actions with NaN rows, an action-free episode,
stripped actions, tags, splits, reports, non-ASCII text, a latent stream), several commands'
provenance, and — like a store whose writer was killed — two episodes whose small table
columns are still pending in the commit record and arrays grown past the committed rows.
Beside it, ``store-v1.expected.json`` records what that version of ``Store`` read from it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from ldp_data.curation import LabelChange, label, split_fractions
from ldp_data.episode import Episode, StreamInfo
from ldp_data.models import SCHEMA_VERSION
from ldp_data.store import Store


def episode(n: int, seed: int, *, actions: bool = True, image: bool = True, **kw: object) -> Episode:
    rng = np.random.default_rng(seed)
    streams = {"obs/eef_pos": rng.standard_normal((n, 3)).astype(np.float32),
               "reward": rng.uniform(0, 1, n).astype(np.float32)}
    if image:
        streams["obs/agentview_image"] = rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)
    if actions:
        streams["action"] = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    kw.setdefault("source_uri", "fixture.hdf5")
    kw.setdefault("source_key", f"data/demo_{seed}")
    return Episode(streams=streams, source_kind="robomimic", task="Lift",
                   stream_info={"obs/eef_pos": StreamInfo(names=["x", "y", "z"], units="m")}, **kw)  # type: ignore[arg-type]


def digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    return hashlib.sha256(repr((a.dtype.str, a.shape)).encode() + a.tobytes()).hexdigest()


def expected(path: Path) -> dict[str, object]:
    st = Store.open(path)
    return {
        "n_episodes": st.n_episodes,
        "n_steps": st.n_steps,
        "table_rows": st.info.commit.table_rows,
        "pending_rows": len(st.info.pending_rows),
        "episode_ends": st.episode_ends.tolist(),
        "records": [r.model_dump(mode="json") for r in st.episodes()],
        "attrs": [st.episode_attrs(i) for i in range(st.n_episodes)],
        "reports": [st.episode_report(i) for i in range(st.n_episodes)],
        "provenance": [r.model_dump(mode="json") for r in st.provenance()],
        "stream_specs": {k: v.model_dump(mode="json") for k, v in st.stream_specs.items()},
        "streams": {k: digest(st.array(k)[: st.n_steps]) for k in st.stream_specs},
        "reads": [{k: digest(v) for k, v in sorted(st.read_episode(i).items())} for i in range(st.n_episodes)],
    }


def main(out_dir: Path) -> None:
    assert SCHEMA_VERSION == 1, "run with the ldp-data of store format version 1 first on the path"
    path = out_dir / "store-v1"
    shutil.rmtree(path, ignore_errors=True)
    with Store.create(path, steps_per_shard=8) as st, st.operation("ingest fixture", {"files": ["fixture.hdf5"]}):
        st.append_episode(episode(5, 0, optimal=True, success=True, quality="better", tags=["mask/train"],
                                  attrs={"model_file": "<mujoco model='lift'/>", "operator": "Zoë 😀"}))
        terminal = episode(6, 1, optimal=False, quality="worse", terminal_obs=True, source_uri="démo.hdf5",
                           tags=["mask/train", "mask/valid"])
        terminal.streams["action"][-1] = np.nan  # a final observation without an action after it
        st.append_episode(terminal)
        st.append_episode(episode(4, 2, actions=False, optimal=True, attrs={"note": "action-free video"}))
        st.append_episode(episode(7, 3, optimal=False, report={"sync": {"max_skew_ms": 3.5, "dropped": [2, 5]}}))
        st.append_episode(episode(3, 4, image=False, success=False))
    with Store.open(path, mode="a") as st:
        label(st, "id=3", LabelChange(strip_actions=True))
        label(st, "optimal=true", LabelChange(add_tags=["reviewed", "qualité"]))
        split_fractions(st, "default", val=0.34, seed=0)
        with st.operation("report"):
            st.set_episode_report(0, {"checked_by": "Łukasz", "ok": True})
        rng = np.random.default_rng(7)
        with st.operation("encode latents"):
            st.write_derived_stream("latent/vae", [4], "float32", {"vae_checkpoint": "0123abcd"},
                                    [(0, rng.standard_normal((st.n_steps, 4)).astype(np.float32))])
    # a writer that dies after two appends: their small table columns stay in pending_rows and
    # the arrays keep the capacity grown ahead of the data
    st = Store.open(path, mode="a")
    op = st.operation("ingest more")
    op.__enter__()
    st.append_episode(episode(5, 5, optimal=None, tags=["late"]))
    st.append_episode(episode(2, 6, actions=False))
    facts = expected(path)
    assert facts["pending_rows"] == 2, facts["pending_rows"]
    (out_dir / "store-v1.expected.json").write_text(json.dumps(facts, indent=1, sort_keys=True, ensure_ascii=False) + "\n")
    (path / ".ldp-lock").unlink()  # names this machine; a writer creates it again
    sys.stdout.flush()
    os._exit(0)  # no close(): nothing is flushed or trimmed, the kernel drops the lock


if __name__ == "__main__":
    main(Path(sys.argv[1]))
