"""``ldp-data view --rerun``: the recording Rerun's SDK writes (``rr.save``) holds the expected
entities with one row per step, read back with Rerun's own .rrd reader."""

from __future__ import annotations

import json

import pytest

from ldp_data.store import Store
from tests.helpers import run_cli
from tests.view_fixtures import small_store

pytest.importorskip("rerun")


def test_rerun_recording_holds_episodes(tmp_path):
    from ldp_data.view.rerun_log import read_rrd_counts, send_to_rerun

    store = small_store(tmp_path / "s.zarr", image_size=16)
    rrd = tmp_path / "rec.rrd"
    with Store.open(store) as st:
        summary = send_to_rerun(st, "optimal=false", save=rrd)
        recs = st.episodes("optimal=false")
    assert summary.episodes == 3 and summary.eef_key == "obs/robot0_eef_pos"
    assert summary.joint_key == "obs/robot0_joint_pos"
    temporal, static = read_rrd_counts(rrd)
    for rec in recs:
        base = f"/episode/{rec.id}"
        for ent in ("camera/obs/agentview_image", "eef/position", "joints", "action"):
            assert temporal.get(f"{base}/{ent}") == rec.length, (ent, temporal)
        assert static.get(f"{base}/eef/path") == 1 and static.get(f"{base}/info") == 1
    assert not any(k.startswith(("/episode/0", "/episode/1/")) for k in temporal)


def test_rerun_cli_limit_and_stripped_actions(tmp_path):
    store = small_store(tmp_path / "s.zarr", image_size=0)
    rrd = tmp_path / "af.rrd"
    r = run_cli("view", str(store), "--rerun", "--where", "tag:action-free", "--limit", "2", "--save", str(rrd), "--json",
                check=True)
    d = json.loads(r.stdout)
    assert (d["episodes"], d["matched"], d["skipped"]) == (2, 3, 1)
    from ldp_data.view.rerun_log import read_rrd_counts

    temporal, _ = read_rrd_counts(rrd)
    with Store.open(store) as st:
        ids = [rec.id for rec in st.episodes("tag:action-free")][:2]
        length = st.episode(ids[0]).length
    assert temporal[f"/episode/{ids[0]}/joints"] == length
    # stripped actions are not sent: the viewer shows what training sees
    assert not any(k.endswith("/action") for k in temporal)
    assert not any("/camera/" in k for k in temporal)  # this store has no camera
