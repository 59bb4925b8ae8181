"""``ldp-data view`` over HTTP: a real server on a free port, a real store; every bad request
gets the right status and a reason, only labels are ever written, loopback by default."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import psutil
import pytest

from ldp_data.store import Store
from tests.helpers import run_cli
from tests.view_fixtures import LockHolder, get_json, request, small_store, start, tree_digest

CAM = "obs/agentview_image"


@pytest.fixture(scope="module")
def ro(tmp_path_factory):
    """A read-only server (no --allow-label) over a small store."""
    store = small_store(tmp_path_factory.mktemp("view") / "s.zarr")
    running = start(store)
    yield store, running
    running.stop()


@pytest.fixture(scope="module")
def rw_shared(tmp_path_factory):
    """A labelling server for requests that must change nothing."""
    store = small_store(tmp_path_factory.mktemp("view-rw") / "s.zarr")
    running = start(store, allow_label=True)
    yield store, running
    running.stop()


@pytest.fixture
def rw(tmp_path):
    store = small_store(tmp_path / "s.zarr")
    running = start(store, allow_label=True)
    yield store, running
    running.stop()


def test_list_filters_sorts_and_counts(ro):
    _, srv = ro
    status, d = get_json(srv, "/api/episodes")
    assert status == 200 and d["total"] == 9 and len(d["rows"]) == 9
    assert d["counts"]["flags"]["optimal=true"] == 6 and d["counts"]["flags"]["optimal=false"] == 3
    assert d["counts"]["flags"]["actions_stripped=true"] == 3
    status, d = get_json(srv, "/api/episodes?where=optimal%3Dfalse&sort=length&desc=1")
    assert status == 200 and d["total"] == 3
    assert all(r["optimal"] is False for r in d["rows"])
    lengths = [r["length"] for r in d["rows"]]
    assert lengths == sorted(lengths, reverse=True)
    status, d = get_json(srv, "/api/episodes?offset=4&limit=3")
    assert [r["id"] for r in d["rows"]] == [4, 5, 6]


def test_episode_payload_prev_next_within_filter(ro):
    _, srv = ro
    status, d = get_json(srv, "/api/episodes/7?where=optimal%3Dfalse")
    assert status == 200
    assert (d["prev"], d["next"], d["position"], d["total"]) == (6, 8, 1, 3)
    assert [c["name"] for c in d["cameras"]] == [CAM]
    names = {s["name"] for s in d["series"]}
    assert {"obs/robot0_eef_pos", "obs/robot0_joint_pos", "action"} <= names
    joints = next(s for s in d["series"] if s["name"] == "obs/robot0_joint_pos")
    assert len(joints["data"]) == 7 and len(joints["data"][0]) == d["record"]["length"]
    assert d["provenance"] and d["provenance"][0]["added_this"]


def test_frames_are_pngs_that_change(ro):
    _, srv = ro
    s0, h0, b0 = request(srv, "GET", f"/api/episodes/0/frames/0?camera={CAM}")
    s1, _, b1 = request(srv, "GET", f"/api/episodes/0/frames/15?camera={CAM}")
    assert s0 == s1 == 200 and h0["content-type"] == "image/png"
    assert b0[:8] == b"\x89PNG\r\n\x1a\n" and b0 != b1
    st, h, _ = request(srv, "GET", "/api/episodes/0/thumb")
    assert st == 200 and h["content-type"] == "image/png"


@pytest.mark.parametrize("path", [
    "/api/episodes/99", "/episode/99", "/api/episodes/99/frames/0", "/api/episodes/99/thumb",
    "/api/episodes/0/frames/999", "/api/episodes/0/frames/0?camera=nope",
    "/api/episodes/abc", "/api/episodes/-1", "/api/episodes/..%2F..%2Fzarr.json",
    "/static/..%2Fapp.py", "/static/app.py", "/static/../app.py", "/static/%2e%2e/zarr.json",
    "/static/index.html", "/zarr.json", "/data/action/zarr.json",
])
def test_not_found(ro, path):
    status, _, body = request(ro[1], "GET", path)
    assert status == 404, (path, body[:200])
    assert b"zarr_format" not in body and b"import " not in body  # nothing read from disk by that name


@pytest.mark.parametrize("query,reason", [
    ("where=optimal%3Dmaybe", "expected true or false"),
    ("where=colour%3Dred", "unknown field 'colour'"),
    ("sort=colour", "sort: unknown field"),
    ("offset=-3", "offset"),
    ("limit=abc", "expected an integer"),
])
def test_bad_list_requests(ro, query, reason):
    status, d = get_json(ro[1], f"/api/episodes?{query}")
    assert status == 400 and reason in d["error"], d


def test_foreign_host_header_refused(ro):
    """DNS rebinding: a page on another name must not reach the loopback server."""
    status, _, _ = request(ro[1], "GET", "/api/episodes", host_header="evil.example:80")
    assert status == 400


def test_read_only_server_writes_nothing_and_refuses_labels(ro):
    store, srv = ro
    before = tree_digest(store)
    for path in ["/", "/episode/3", "/api/episodes?where=tag%3Aexpert", "/api/episodes/3",
                 f"/api/episodes/3/frames/2?camera={CAM}", "/api/episodes/3/thumb", "/static/episode.js",
                 "/report"]:
        status, _, _ = request(srv, "GET", path)
        assert status == 200, path
    status, _, body = request(srv, "POST", "/api/episodes/3/label", {"optimal": False})
    assert status == 403 and b"--allow-label" in body
    assert tree_digest(store) == before


def test_report_is_served(ro):
    status, h, body = request(ro[1], "GET", "/report")
    assert status == 200 and h["content-type"].startswith("text/html") and b"<html" in body[:500].lower()


@pytest.mark.parametrize("body,reason", [
    ({"optimal": "yes"}, "'optimal' must be true, false or null"),
    ({"optimal": 1}, "'optimal' must be true, false or null"),
    ({"colour": "red"}, "unknown field(s) colour"),
    ({"add_tags": "good"}, "'add_tags' must be a list of strings"),
    ({"add_tags": ["two words"]}, "tag 'two words' is not allowed"),
    ({"remove_tags": [""]}, "is not allowed"),
    ({"quality": 3}, "'quality' must be a string or null"),
    ({"quality": "x" * 65}, "64 characters at most"),
    ({"strip_actions": "yes"}, "'strip_actions' must be true"),
    ({}, "nothing to change"),
    ([1, 2], "must be a JSON object"),
])
def test_bad_labels_are_400_with_reason(rw_shared, body, reason):
    store, srv = rw_shared
    before = tree_digest(store)
    status, _, raw = request(srv, "POST", "/api/episodes/1/label", body)
    assert status == 400, raw
    assert reason in json.loads(raw)["error"]
    assert tree_digest(store) == before


def test_bad_label_transport(rw_shared):
    store, srv = rw_shared
    before = tree_digest(store)
    s, _, raw = request(srv, "POST", "/api/episodes/1/label", raw=b"{not json", headers={"Content-Type": "application/json"})
    assert s == 400 and b"not JSON" in raw
    s, _, raw = request(srv, "POST", "/api/episodes/1/label", raw=b'{"optimal": false}',
                        headers={"Content-Type": "text/plain"})
    assert s == 400 and b"application/json" in raw  # a cross-site form cannot send JSON without a preflight
    s, _, raw = request(srv, "POST", "/api/episodes/1/label", {"optimal": False},
                        headers={"Origin": "http://evil.example"})
    assert s == 403
    s, _, _ = request(srv, "POST", "/api/episodes/42/label", {"optimal": False})
    assert s == 404
    s, _, _ = request(srv, "GET", "/api/episodes/1/label")
    assert s == 405
    assert tree_digest(store) == before


def test_label_lands_in_store_and_log(rw):
    store, srv = rw
    s, _, raw = request(srv, "POST", "/api/episodes/1/label",
                        {"optimal": False, "quality": "shaky", "add_tags": ["eyeballed"], "strip_actions": True})
    assert s == 200, raw
    d = json.loads(raw)
    assert d["row"]["optimal"] is False and d["row"]["actions_stripped"] is True
    with Store.open(store) as st:
        rec = st.episode(1)
        assert (rec.optimal, rec.quality, rec.actions_stripped) == (False, "shaky", True)
        assert "eyeballed" in rec.tags
        last = st.provenance()[-1]
    assert last.index == d["log_index"] and last.command == "label" and last.summary["ids"] == "1"
    # the server's own view follows the change
    _, e = get_json(srv, "/api/episodes/1")
    assert e["record"]["quality"] == "shaky" and any(p["command"] == "label" for p in e["provenance"])
    log = run_cli("log", str(store), "--json", check=True)
    assert any(r["command"] == "label" and r["args"]["query"] == "id=1" for r in json.loads(log.stdout))
    # restore, and clear the quality
    s, _, raw = request(srv, "POST", "/api/episodes/1/label", {"strip_actions": False, "quality": None})
    assert s == 200
    with Store.open(store) as st:
        assert st.episode(1).actions_stripped is False and st.episode(1).quality is None


def test_locked_store_is_409_and_unchanged(rw):
    store, srv = rw
    with LockHolder(store):
        before = tree_digest(store)
        s, _, raw = request(srv, "POST", "/api/episodes/2/label", {"optimal": False})
        assert s == 409, raw
        assert "another writer holds the store" in json.loads(raw)["error"]
        assert tree_digest(store) == before
    s, _, _ = request(srv, "POST", "/api/episodes/2/label", {"optimal": False})
    assert s == 200


def test_token_required_off_loopback(tmp_path):
    store = small_store(tmp_path / "s.zarr", image_size=0)
    srv = start(store, host="0.0.0.0")
    try:
        assert srv.token and f"?token={srv.token}" in srv.url
        s, _, _ = request(srv, "GET", "/api/episodes")
        assert s == 401
        s, _, _ = request(srv, "GET", "/api/episodes?token=wrong")
        assert s == 401
        s, h, _ = request(srv, "GET", f"/?token={srv.token}")
        assert s == 303 and "ldp_view_token=" in h["set-cookie"] and h["location"] == "/"
        s, _, _ = request(srv, "GET", "/api/episodes", headers={"Cookie": f"ldp_view_token={srv.token}"})
        assert s == 200
    finally:
        srv.stop()


def test_cli_binds_only_loopback_by_default(tmp_path):
    store = small_store(tmp_path / "s.zarr", image_size=0)
    proc = subprocess.Popen([sys.executable, "-m", "ldp_data", "view", str(store), "--port", "0", "--no-open", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        buf = ""
        deadline = time.monotonic() + 60
        while not buf.rstrip().endswith("}") and time.monotonic() < deadline:
            buf += proc.stdout.readline()
        info = json.loads(buf)
        assert info["host"] == "127.0.0.1" and info["token"] is False
        listening = [c for c in psutil.Process(proc.pid).net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
        assert listening and {c.laddr.ip for c in listening} == {"127.0.0.1"}
        assert {c.laddr.port for c in listening} == {info["port"]}
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_cli_errors_are_one_line(tmp_path):
    r = run_cli("view", str(tmp_path / "missing.zarr"), "--no-open")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "no store here" in r.stderr
    store = small_store(tmp_path / "s.zarr", image_size=0)
    r = run_cli("view", str(store), "--where", "optimal=true")
    assert r.returncode == 1 and "--where and --save go with --rerun" in r.stderr
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        r = run_cli("view", str(store), "--no-open", "--port", str(busy.getsockname()[1]))
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "cannot listen on 127.0.0.1" in r.stderr, r.stderr
    r = run_cli("view", "--help")
    assert r.returncode == 0 and "Example" in r.stdout


def test_score_columns_are_generic():
    """Whatever ``score.<method>`` the store's records carry is listed, shown and sortable."""
    from pydantic import create_model

    from ldp_data.models import EpisodeRecord
    from ldp_data.view.app import _sort_key, row_of, scores_of

    scored = create_model("Scored", __base__=EpisodeRecord, scores=(dict, {}))
    base = dict(start=0, length=3, source_kind="s", source_uri="u", source_key="k", content_hash="h",
                optimal=None, has_actions=True)
    recs = [scored(id=i, scores={"mi": v}, **base) for i, v in enumerate([0.5, float("nan"), 0.1])]
    assert scores_of(recs[0]) == {"score.mi": 0.5} and row_of(recs[2])["scores"] == {"score.mi": 0.1}
    assert [r.id for r in sorted(recs, key=_sort_key("score.mi"))] == [2, 0, 1]  # missing / NaN last
    plain = EpisodeRecord(id=0, **base)
    assert scores_of(plain) == {}
