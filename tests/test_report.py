"""Coverage reports (``ldp-data inspect --report``): numbers on a store with known contents,
planted outliers, bad inputs, ``--compare``, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ldp_data.episode import Episode
from ldp_data.report import ReportConfig, build_report
from ldp_data.store import Store
from tests.helpers import assert_one_line_error, run_cli

T = 50  # steps of a regular episode


def _episode(kind: str, i: int, *, length: int = T, x0: float, optimal: bool, hidden: bool = False,
             source: str = "sim", success: bool | None = True) -> Episode:
    """eef moves along x from ``x0`` by 0.02 (0.001-ish a step); y = 0.3, z = 0.8 constant."""
    t = length
    x = x0 + np.linspace(0.0, 0.02, t)
    eef = np.stack([x, np.full(t, 0.3), np.full(t, 0.8)], axis=1)
    joints = np.tile(np.arange(4, dtype=np.float64), (t, 1)) + np.linspace(0, 1, t)[:, None] * [1, 2, 3, 4]
    act = np.stack([np.linspace(-0.5, 0.5, t), np.where(np.arange(t) < t // 2, -1.0, 1.0)], axis=1)
    obj = np.tile([x0 + 0.01, 0.3, 0.75, 0, 0, 0, 1], (t, 1))
    img = np.zeros((t, 8, 8, 3), dtype=np.uint8)
    img[:, 0, 0, 0] = np.arange(t) % 256  # every frame differs from the one before
    img[:, 0, 1, 0] = i
    img[:, 1:, :, :] = 40 + 10 * i  # mean brightness differs per episode
    return Episode(streams={"obs/robot0_eef_pos": eef.astype(np.float32), "obs/robot0_joint_pos": joints.astype(np.float32),
                            "obs/object": obj.astype(np.float32), "obs/agentview_image": img,
                            "action": act.astype(np.float32)},
                   source_kind=source, source_uri="test", source_key=f"{kind}/{i}", task="Lift",
                   optimal=optimal, success=success, actions_hidden=hidden, tags=[kind])


def write_known_store(path: Path) -> dict[str, int]:
    """Seven episodes: 2 expert (x≈0), 2 action-free (x≈0.9), 3 suboptimal (x≈0.5) with
    planted outliers. Returns name -> episode id."""
    eps = {}
    e0 = _episode("expert", 0, x0=0.0, optimal=True)
    # still scene at the end: eef and picture constant for 20 steps -> NOT frozen
    e0.streams["obs/robot0_eef_pos"][30:] = e0.streams["obs/robot0_eef_pos"][30]
    e0.streams["obs/agentview_image"][30:] = e0.streams["obs/agentview_image"][30]
    e1 = _episode("expert", 1, x0=0.0, optimal=True)
    e1.streams["obs/robot0_eef_pos"][25:, 0] += 0.08  # a jump of 0.08 at step 25
    a0 = _episode("action-free", 2, x0=0.9, optimal=True, hidden=True)
    a1 = _episode("action-free", 3, x0=0.9, optimal=True, hidden=True)
    a1.streams["obs/robot0_joint_pos"][5, 2] = np.nan  # a NaN at step 5
    s0 = _episode("suboptimal", 4, x0=0.5, optimal=False, source="rollout", success=False)
    s0.streams["obs/agentview_image"][5:45] = s0.streams["obs/agentview_image"][5]  # camera stalls 40 frames
    s1 = _episode("suboptimal", 5, x0=0.5, optimal=False, source="rollout", success=False)
    s1.streams["action"][10:13, 0] = 1.5  # 3 rows out of [-1, 1]
    s2 = _episode("suboptimal", 6, length=300, x0=0.5, optimal=False, source="rollout", success=False)
    with Store.create(path) as st, st.operation("test"):
        for name, ep in (("e0", e0), ("e1", e1), ("a0", a0), ("a1", a1), ("s0", s0), ("s1", s1), ("s2", s2)):
            eps[name] = st.append_episode(ep).id
    return eps


@pytest.fixture(scope="module")
def known(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int], dict]:
    root = tmp_path_factory.mktemp("report")
    ids = write_known_store(root / "store.zarr")
    # the suboptimal episode's eef moves 0.016 while its camera stalls: 80 % of that episode's own
    # motion (0.02), 1.7 % of the store-wide eef span
    res = build_report(root / "store.zarr", root / "out", config=ReportConfig(cells=5))  # default thresholds
    return root, ids, res.numbers


def test_files_written(known):
    root, _, numbers = known
    out = root / "out"
    assert (out / "report.html").stat().st_size > 10_000
    assert json.loads((out / "report.json").read_text()) == numbers
    for name in numbers["figures"]:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
    expected = {"composition.png", "eef_top.png", "eef_side.png", "coverage_cells.png", "object_init.png",
                "joint_ranges.png", "joint_pca.png", "actions.png", "episodes.png",
                "frames_obs_agentview_image.png", "brightness.png"}
    assert expected <= set(numbers["figures"])
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(numbers["figures"])
    assert "src='http" not in html and 'src="http' not in html  # opens offline


def test_composition_counts(known):
    _, _, numbers = known
    c = numbers["sides"][0]["composition"]
    assert c["episodes"] == 7 and c["frames"] == 6 * T + 300
    assert c["by_role"] == {"expert": {"episodes": 2, "frames": 100}, "action-free": {"episodes": 2, "frames": 100},
                            "suboptimal": {"episodes": 3, "frames": 400}}
    rr = c["recipe_roles"]["(no split)"]
    assert rr["vae"] == {"episodes": 7, "frames": 400 + 200}
    assert rr["planner"] == {"episodes": 4, "frames": 200}
    assert rr["idm_optimal"] == {"episodes": 2, "frames": 100}
    assert rr["idm_suboptimal"] == {"episodes": 3, "frames": 400}
    tags = {(g["tag"], g["role"]): g["episodes"] for g in c["by_tag"]}
    assert tags == {("expert", "expert"): 2, ("action-free", "action-free"): 2, ("suboptimal", "suboptimal"): 3}


def test_coverage_ranges_and_cells(known):
    _, _, numbers = known
    cov = numbers["sides"][0]["coverage"]
    assert cov["eef_key"] == "obs/robot0_eef_pos" and cov["joint_key"] == "obs/robot0_joint_pos"
    er = cov["eef_by_role"]
    assert er["expert"]["steps"] == 100
    assert er["expert"]["min"][0] == pytest.approx(0.0, abs=1e-6)
    assert er["expert"]["max"][0] == pytest.approx(0.1, abs=1e-5)  # 0.02 + the 0.08 jump
    assert er["action-free"]["min"][0] == pytest.approx(0.9, abs=1e-6)
    assert er["suboptimal"]["max"][0] == pytest.approx(0.52, abs=1e-5)
    assert er["suboptimal"]["min"][1] == pytest.approx(0.3) and er["suboptimal"]["max"][2] == pytest.approx(0.8)
    cells = cov["cells"]
    # x spans [0, 0.92] in 5 cells; y and z are constant (the middle cell): 3 cells reached
    assert cells["total_cells"] == 125 and cells["occupied"] == 3
    assert cells["only_suboptimal"] == 1 and cells["only_action_free"] == 1 and cells["without_expert"] == 2
    by_cell = {tuple(r["cell"]): r for r in cells["cells"]}
    assert by_cell[(0, 2, 2)]["roles"] == ["expert"] and by_cell[(0, 2, 2)]["steps"] == {"expert": 100}
    assert by_cell[(2, 2, 2)]["flag"] == "only suboptimal" and by_cell[(2, 2, 2)]["steps"] == {"suboptimal": 400}
    assert by_cell[(4, 2, 2)]["flag"] == "only action-free" and by_cell[(4, 2, 2)]["steps"] == {"action-free": 100}
    assert cells["cells_by_role"] == {"expert": 1, "action-free": 1, "suboptimal": 1}
    # joints: joint 0 goes from 0 to 1 in every episode; NaN rows are left out of the ranges
    jr = cov["joint_by_role"]
    assert jr["expert"]["min"][0] == pytest.approx(0.0) and jr["expert"]["max"][3] == pytest.approx(7.0)
    assert jr["action-free"]["steps"] == 99
    assert len(cov["joint_pca_explained"]) == 2 and cov["joint_pca_explained"][0] > 0.9
    inits = {o["id"]: o for o in cov["object_init"]}
    assert len(inits) == 7 and inits[2]["xyz"] == pytest.approx([0.91, 0.3, 0.75]) and inits[2]["role"] == "action-free"


def test_actions(known):
    _, _, numbers = known
    a = numbers["sides"][0]["actions"]
    assert a["valid_steps"] == 400 + 100
    assert a["action_free_steps"] == {"action-free": 100}
    assert a["by_role"]["expert"]["min"] == pytest.approx([-0.5, -1.0])
    assert a["by_role"]["expert"]["max"] == pytest.approx([0.5, 1.0])
    assert a["by_role"]["suboptimal"]["max"][0] == pytest.approx(1.5)
    assert "action-free" not in a["by_role"]  # hidden actions are not counted
    assert a["limits"] == {"min": [-1.0, -1.0], "max": [1.0, 1.0], "from": "configured"}
    # dim 1 is always at ±1; dim 0 only where the planted 1.5 rows are
    assert a["at_limit_fraction"]["expert"] == pytest.approx([0.0, 1.0])
    assert a["at_limit_fraction"]["suboptimal"][0] == pytest.approx(3 / 400)


def test_episodes_and_outliers(known):
    _, ids, numbers = known
    side = numbers["sides"][0]
    e = side["episodes"]
    assert e["lengths_by_role"]["suboptimal"]["values"] == [50, 50, 300]
    assert e["success_by_source"] == {"rollout": {"true": 0, "false": 3, "unknown": 0, "rate": 0.0},
                                      "sim": {"true": 4, "false": 0, "unknown": 0, "rate": 1.0}}
    found = {(o["id"], o["kind"]) for o in side["outliers"]}
    assert found == {(ids["s2"], "length"), (ids["e1"], "jump"), (ids["a1"], "nan"), (ids["s0"], "frozen"),
                     (ids["s1"], "action-range")}, side["outliers"]
    reasons = {o["kind"]: o["reason"] for o in side["outliers"]}
    assert "step 25" in reasons["jump"]
    assert "obs/robot0_joint_pos: 1 step" in reasons["nan"]
    assert "40 identical frames from step 5" in reasons["frozen"]
    assert "3 action row(s)" in reasons["action-range"]
    assert "length 300" in reasons["length"]


def test_images(known):
    _, _, numbers = known
    b = numbers["sides"][0]["images"]["obs/agentview_image"]["brightness_by_role"]
    assert b["expert"]["frames"] == 100 and b["suboptimal"]["frames"] == 400
    # rows 1-7 (56 of 64 pixels) are grey 40 + 10 i (experts: i = 0, 1); row 0 holds the red
    # counters t and i (luma 0.299 R). Episode 0's frames 30-49 repeat frame 30.
    t_mean = (sum(range(30)) + 20 * 30 + sum(range(50))) / 100
    assert b["expert"]["mean"] == pytest.approx((56 * 45 + 0.299 * (t_mean + 0.5)) / 64, rel=1e-5)
    assert b["action-free"]["min"] < b["action-free"]["max"]


def test_empty_store(tmp_path):
    with Store.create(tmp_path / "s.zarr"):
        pass
    res = build_report(tmp_path / "s.zarr", tmp_path / "out")
    side = res.numbers["sides"][0]
    assert side["composition"]["episodes"] == 0 and side["outliers"] == []
    assert any("eef stream" in n for n in side["notes"])
    html = res.html.read_text()
    assert "No episodes: the store (or the selection) is empty." in html
    assert "The store has no action stream." in html


def test_only_action_free(tmp_path):
    with Store.create(tmp_path / "s.zarr") as st, st.operation("test"):
        for i in range(3):
            st.append_episode(_episode("action-free", i, x0=0.1 * i, optimal=True, hidden=True))
    res = build_report(tmp_path / "s.zarr", tmp_path / "out")
    side = res.numbers["sides"][0]
    assert side["actions"]["valid_steps"] == 0
    assert side["actions"]["action_free_steps"] == {"action-free": 150}
    assert side["coverage"]["cells"]["only_action_free"] == side["coverage"]["cells"]["occupied"] > 0
    assert "actions.png" not in res.numbers["figures"]
    assert "No action-labelled steps in this selection" in res.html.read_text()


def test_missing_configured_key(tmp_path, known):
    root, _, _ = known
    res = build_report(root / "store.zarr", tmp_path / "out", config=ReportConfig(eef_key="obs/nope", joint_key=None))
    side = res.numbers["sides"][0]
    assert any("eef stream 'obs/nope' is not in the store" in n for n in side["notes"])
    assert side["coverage"]["eef_key"] is None and "cells" not in side["coverage"]
    assert "eef_top.png" not in res.numbers["figures"] and "joint_pca.png" not in res.numbers["figures"]
    assert "obs/nope" in res.html.read_text()
    # no position stream: the stalled camera is still reported, with the caveat
    frozen = [o for o in side["outliers"] if o["kind"] == "frozen"]
    assert frozen and "no position stream" in frozen[0]["reason"]


def test_compare_split_and_store(tmp_path, known):
    root, _, _ = known
    res = build_report(root / "store.zarr", tmp_path / "q", compare="optimal=false")
    a, b = res.numbers["sides"]
    assert (a["label"], b["label"]) == ("A", "B")
    assert b["composition"]["by_role"] == {"suboptimal": {"episodes": 3, "frames": 400}}
    assert a["composition"]["episodes"] == 7
    other = tmp_path / "other.zarr"
    with Store.create(other) as st, st.operation("test"):
        st.append_episode(_episode("expert", 0, x0=2.0, optimal=True))
    res = build_report(root / "store.zarr", tmp_path / "s", compare=str(other))
    b = res.numbers["sides"][1]
    assert b["composition"]["episodes"] == 1 and b["store"] == str(other)
    # shared axes: the cells span both stores (x from 0 to 2.02, 4 cells), so A's three regions
    # (x ≈ 0, 0.5, 0.9) fall in 2 cells and B's in the last one
    ca, cb = res.numbers["sides"][0]["coverage"]["cells"], b["coverage"]["cells"]
    assert ca["edges"] == cb["edges"] and ca["edges"][0][0] < 0 < 2.02 < ca["edges"][0][-1]
    assert sorted(c["cell"][0] for c in ca["cells"]) == [0, 1] and [c["cell"][0] for c in cb["cells"]] == [3]
    assert "A: store.zarr vs B: other.zarr" in res.html.read_text()


def test_cli(tmp_path, known):
    root, _, _ = known
    proc = run_cli("inspect", str(root / "store.zarr"), "--report", str(tmp_path / "r"), "--compare",
                   "split:none=val", "--eef-key", "obs/missing", "--json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["sides"][0]["episodes"] == 7 and d["sides"][1]["episodes"] == 0
    assert any("obs/missing" in n for n in d["sides"][0]["notes"])
    assert (tmp_path / "r" / "report.html").exists()
    assert_one_line_error(run_cli("inspect", str(root / "store.zarr"), "--compare", "optimal=true"), "--compare needs --report")
    assert_one_line_error(run_cli("inspect", str(root / "store.zarr"), "--report", str(tmp_path / "x"),
                                  "--compare", "no/such/store"), "no/such/store")
    assert_one_line_error(run_cli("inspect", str(root / "store.zarr"), "--report", str(tmp_path / "x"),
                                  "--cells", "0"), "--cells")
    # without --report the summary is unchanged
    plain = json.loads(run_cli("inspect", str(root / "store.zarr"), "--json", check=True).stdout)
    assert plain["episodes"] == 7 and "by_role" in plain
