"""``ldp-data ingest mcap|rosbag`` end to end, optimality rules, and --describe."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from ldp_data.sources.teleop import ingest_recording, parse_mapping
from tests.helpers import run_cli, store_fingerprint
from tests.teleop_fixtures import TeleopSpec, base_mapping, write_mcap, write_rosbag1


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("cli")
    spec = TeleopSpec(metadata={"episode": {"success": "true", "operator": "ada"}})
    out = {
        "success": write_mcap(d / "run_success_01.mcap", spec),
        "fail": write_mcap(d / "run_fail_02.mcap", TeleopSpec(seed=2, metadata={"episode": {"success": "false"}})),
        "bag": write_rosbag1(d / "run.bag", TeleopSpec(seed=4, command=False)),
    }
    (d / "map.yaml").write_text(yaml.safe_dump(base_mapping(optimal={"rule": "path", "pattern": "success",
                                                                      "otherwise": False})))
    out["mapping"] = d / "map.yaml"
    return out


def test_optimality_rules(files: dict[str, Path], tmp_path: Path) -> None:
    def opt(path: Path, rule: dict, **kw) -> bool | None:
        return ingest_recording(path, parse_mapping(base_mapping(optimal=rule)), **kw)[0].optimal

    assert opt(files["success"], {"rule": "path", "pattern": "success"}) is True
    assert opt(files["fail"], {"rule": "path", "pattern": "success"}) is None
    assert opt(files["fail"], {"rule": "path", "pattern": "success", "otherwise": False}) is False
    assert opt(files["success"], {"rule": "metadata", "key": "success"}) is True
    assert opt(files["fail"], {"rule": "metadata", "key": "success", "metadata_name": "episode"}) is False
    side = tmp_path / "rec.mcap"
    side.write_bytes(files["fail"].read_bytes())
    assert opt(side, {"rule": "sidecar"}) is None  # absent sidecar: unknown
    (tmp_path / "rec.json").write_text(json.dumps({"optimal": True}))
    assert opt(side, {"rule": "sidecar"}) is True
    assert opt(side, {"rule": "flag"}) is None
    assert opt(side, {"rule": "sidecar"}, optimal=False, optimal_given=True) is False  # the CLI flag wins
    ep = ingest_recording(files["success"], parse_mapping(base_mapping()))[0]
    assert ep.success is True and ep.attrs["metadata"]["episode"]["operator"] == "ada"


def test_cli_ingest_mcap_and_rosbag(files: dict[str, Path], tmp_path: Path) -> None:
    from ldp_data.store import Store

    store = tmp_path / "t.zarr"
    r = run_cli("ingest", "mcap", str(files["success"]), str(files["fail"]), "--mapping", str(files["mapping"]),
                "--store", str(store), "--json", check=True)
    out = json.loads(r.stdout)
    assert out["added"] == 2 and all(e["has_actions"] for e in out["episodes"])
    m_free = tmp_path / "free.yaml"
    m_free.write_text(yaml.safe_dump(base_mapping(action={"source": "none"})))
    r = run_cli("ingest", "rosbag", str(files["bag"]), "--mapping", str(m_free), "--store", str(store),
                "--optimal", "true", check=True)
    assert "added 1 episodes" in r.stderr
    with Store.open(store) as st:
        recs = st.episodes()
        assert [(e.optimal, e.has_actions) for e in recs] == [(True, True), (False, True), (True, False)]
        assert st.episodes("has_actions=false")[0].source_kind == "rosbag1"
        spec = st.stream_specs["obs/joint_pos"]
        assert spec.units == "rad" and spec.source == "/joint_states:position" and spec.names[0] == "panda_joint1"
        rep = st.episode_report(recs[0].id)
        assert rep["steps"]["kept"] == recs[0].length and rep["streams"]["obs/joint_pos"]["staleness"]["max_s"] > 0
        data = st.read_episode(recs[2].id)
        assert not data["action_valid"].any()
    # a failing file: one-line error, exit 1, store unchanged
    before = store_fingerprint(store)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap at all" * 10)
    r = run_cli("ingest", "mcap", str(files["success"]), str(bad), "--mapping", str(files["mapping"]),
                "--store", str(store))
    assert r.returncode == 1
    assert r.stderr.strip().splitlines()[-1] == f"SourceError: {bad}: not an MCAP file (bad magic)"
    assert store_fingerprint(store) == before


def test_cli_describe_emits_usable_mapping(files: dict[str, Path], tmp_path: Path) -> None:
    starter = tmp_path / "starter.yaml"
    r = run_cli("ingest", "mcap", "--describe", str(files["success"]), "--emit-mapping", str(starter), check=True)
    assert "/joint_states" in r.stdout and "sensor_msgs/msg/JointState" in r.stdout
    r = run_cli("ingest", "mcap", "--describe", str(files["success"]), "--json", check=True)
    d = json.loads(r.stdout)
    row = next(t for t in d["topics"] if t["topic"] == "/joint_states")
    assert row["messages"] == row["stated"] == 277 and 85 < row["rate_hz"] < 105
    assert 0.004 < row["log_minus_header_s"] < 0.007
    m = yaml.safe_load(starter.read_text())
    assert m["action"]["stream"]["topic"] == "/leader/joint_states"
    eps = ingest_recording(files["success"], parse_mapping(m))
    assert eps and eps[0].has_actions and eps[0].streams["obs/camera_wrist_image"].shape[1:] == (64, 64, 3)
    r = run_cli("ingest", "mcap", str(files["success"]), "--store", str(tmp_path / "x.zarr"))
    assert r.returncode == 1 and "--mapping is required" in r.stderr


def test_schema_registered() -> None:
    from ldp_data.schemas import SCHEMA_MODELS
    from ldp_data.sources.teleop.mapping import TeleopMapping

    assert SCHEMA_MODELS["teleop-mapping"] is TeleopMapping
