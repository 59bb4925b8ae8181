"""The ``ldp-data`` command line, run as a user runs it."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from ldp_data.cli import app
from ldp_data.store import Store

from .helpers import assert_one_line_error, run_cli

MakeFile = Callable[..., Path]


def _commands(group: typer.Typer, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for cmd in group.registered_commands:
        out.append((*prefix, cmd.name or cmd.callback.__name__))  # type: ignore[union-attr]
    for sub in group.registered_groups:
        out.extend(_commands(sub.typer_instance, (*prefix, sub.name or "")))  # type: ignore[arg-type]
    return out


@pytest.mark.parametrize("command", _commands(app), ids=" ".join)
def test_every_command_has_help_with_an_example(command: tuple[str, ...]) -> None:
    res = CliRunner().invoke(app, [*command, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "Example" in res.output, f"ldp-data {' '.join(command)} --help has no example"


def test_ingest_label_split_inspect_round(make_robomimic: MakeFile, store_path: Path) -> None:
    demos = make_robomimic("demos.hdf5", n_demos=8, masks={"better": [0, 1], "worse": [2]})
    fails = make_robomimic("fails.hdf5", n_demos=5, seed=4, success=[False] * 5)
    out = run_cli("ingest", "robomimic", str(demos), "--store", str(store_path), "--image-size", "64", "--json",
                  check=True)
    assert json.loads(out.stdout)["added"] == 8
    out = run_cli("ingest", "robomimic", str(fails), "--store", str(store_path), "--image-size", "64",
                  "--optimality", "from-success", "--json", check=True)
    assert json.loads(out.stdout)["added"] == 5
    again = run_cli("ingest", "robomimic", str(demos), "--store", str(store_path), "--image-size", "64", "--json",
                    check=True)
    assert json.loads(again.stdout) | {"duplicate_of": None} == {
        "files": 1, "episodes_seen": 8, "added": 0, "duplicates": 8, "steps_added": 0, "added_ids": [],
        "duplicate_of": None, "warnings": []}

    dry = run_cli("label", str(store_path), "--where", "optimal=true and not tag:better", "--strip-actions",
                  "--dry-run", "--json", check=True)
    assert json.loads(dry.stdout)["changed"] == 6
    assert Store.open(store_path).episodes("has_actions=false") == []

    split = run_cli("split", str(store_path), "--name", "paper", "--expert", "2", "--action-free", "5",
                    "--suboptimal", "5", "--strip-action-free", "--json", check=True)
    assert json.loads(split.stdout)["counts"] == {"action_free": 5, "expert": 2, "suboptimal": 5}
    st = Store.open(store_path)
    assert {r.id for r in st.episodes("has_actions=false")} == {r.id for r in st.episodes("split:paper=action_free")}

    impossible = run_cli("split", str(store_path), "--name", "p2", "--expert", "3", "--action-free", "100")
    assert_one_line_error(impossible, "QueryError", "100 action-free", "remain")

    summary = json.loads(run_cli("inspect", str(store_path), "--json", check=True).stdout)
    assert summary["episodes"] == 13
    assert summary["by_role"] == {"action-free": {"episodes": 5, "frames": 65}, "expert": {"episodes": 3, "frames": 39},
                                  "suboptimal": {"episodes": 5, "frames": 65}}
    assert summary["splits"]["paper"]["expert"]["episodes"] == 2
    table = run_cli("inspect", str(store_path), check=True).stdout
    assert "episodes by source × flags" in table and "obs/agentview_image" in table

    log = json.loads(run_cli("log", str(store_path), "--json", check=True).stdout)
    assert [r["command"] for r in log] == ["ingest robomimic", "ingest robomimic", "ingest robomimic", "split", "label"]


def test_errors_are_one_line(tmp_path: Path, make_robomimic: MakeFile) -> None:
    proc = run_cli("inspect", str(tmp_path / "missing.zarr"))
    assert_one_line_error(proc, "StoreError", "missing.zarr", "no store here")
    path = make_robomimic(n_demos=1)
    store = tmp_path / "s.zarr"
    run_cli("ingest", "robomimic", str(path), "--store", str(store), check=True)
    proc = run_cli("label", str(store), "--where", "colour=blue", "--optimal", "true")
    assert_one_line_error(proc, "QueryError", "colour")
    proc = run_cli("label", str(store), "--optimal", "perhaps")
    assert_one_line_error(proc, "ConfigError", "--optimal", "perhaps")
    proc = run_cli("ingest", "robomimic", str(path), "--store", str(store), "--image-size", "big")
    assert_one_line_error(proc, "--image-size", "big")


def test_second_writer_cli_message(make_robomimic: MakeFile, store_path: Path) -> None:
    path = make_robomimic(n_demos=1)
    run_cli("ingest", "robomimic", str(path), "--store", str(store_path), check=True)
    with Store.open(store_path, mode="a"):
        proc = run_cli("label", str(store_path), "--tag", "x")
        assert_one_line_error(proc, "StoreLockedError", "another writer holds the store", "pid")


def test_quickstart(tmp_path: Path) -> None:
    out = run_cli("quickstart", str(tmp_path / "ex"), "--json", check=True)
    summary = json.loads(out.stdout)
    assert summary["episodes"] == 18
    assert set(summary["by_role"]) == {"expert", "action-free", "suboptimal"}
    assert summary["splits"]["paper"] == {
        "action_free": {"episodes": 8, "frames": 328}, "expert": {"episodes": 3, "frames": 123},
        "suboptimal": {"episodes": 6, "frames": 246}, "val": {"episodes": 1, "frames": 41}}


def test_usage_error_is_one_message_not_a_traceback():
    """An unknown option prints click's usage message and exits 2 (typer vendors its own click)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "ldp_data.cli", "rollout", "--no-such-option"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "No such option: --no-such-option" in r.stderr
    assert "Traceback" not in r.stderr
