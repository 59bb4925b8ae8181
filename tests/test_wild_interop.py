"""HF and LeRobot folders damaged as they are in the wild (issue 12): a truncated or corrupt
Arrow file, a truncated parquet file, an info.json feature no parquet file has. Each is one
line naming the file (and field), and the target store is unchanged."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from ldp_data.interop.hf import export_hf
from ldp_data.interop.lerobot import export_lerobot
from ldp_data.store import Store
from tests.helpers import assert_one_line_error, run_cli, store_fingerprint
from tests.interop_fixtures import build_store


@pytest.fixture(scope="module")
def exports(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("exports")
    src = build_store(root / "src.zarr", action_free=())
    with Store.open(src) as st:
        export_hf(st, root / "hf")
        export_lerobot(st, root / "lr")
    foreign = root / "lr_foreign"
    shutil.copytree(root / "lr", foreign)
    (foreign / "meta/ldp_data.json").unlink()
    (foreign / "meta/ldp_episodes.parquet").unlink()
    return {"hf": root / "hf", "lr": root / "lr", "lr_foreign": foreign}


def _damage(kind: str, exports: dict[str, Path], tmp: Path) -> tuple[str, Path, tuple[str, ...]]:
    """Copy an export and damage it; return (ingest kind, folder, pieces the error must name)."""
    if kind.startswith("hf-"):
        d = tmp / kind
        shutil.copytree(exports["hf"], d)
        arrow = sorted(d.glob("*.arrow"))[0]
        data = bytearray(arrow.read_bytes())
        if kind == "hf-truncated-arrow":
            arrow.write_bytes(bytes(data[: len(data) // 2]))
            return "hf", d, (arrow.name, "truncated or corrupt")
        if kind == "hf-corrupt-arrow-schema":
            data[200:400] = b"\0" * 200
            arrow.write_bytes(bytes(data))
            return "hf", d, (arrow.name, "truncated or corrupt")
        if kind == "hf-not-arrow":
            arrow.write_bytes(b"PAR1 this is not arrow at all" * 10)
            return "hf", d, (arrow.name, "Arrow")
        if kind == "hf-state-json":
            (d / "state.json").write_text("{not json")
            return "hf", d, ("state.json", "not valid JSON")
    base = exports["lr_foreign" if kind.endswith("-foreign") else "lr"]
    d = tmp / kind
    shutil.copytree(base, d)
    pq_file = d / "data/chunk-000/file-000.parquet"
    if kind.startswith("lr-truncated-parquet"):
        data = pq_file.read_bytes()
        pq_file.write_bytes(data[: len(data) // 2])
        return "lerobot", d, ("file-000.parquet", "parquet", "truncated or corrupt")
    if kind == "lr-truncated-episodes":
        f = d / "meta/episodes/chunk-000/file-000.parquet"
        f.write_bytes(f.read_bytes()[:100])
        return "lerobot", d, ("meta/episodes/chunk-000/file-000.parquet", "parquet")
    if kind.startswith("lr-feature-absent"):
        info = json.loads((d / "meta/info.json").read_text())
        info["features"]["observation.extra"] = {"dtype": "float32", "shape": [3], "names": None}
        (d / "meta/info.json").write_text(json.dumps(info))
        return "lerobot", d, ("file-000.parquet", "observation.extra")
    raise ValueError(kind)


KINDS = ["hf-truncated-arrow", "hf-corrupt-arrow-schema", "hf-not-arrow", "hf-state-json",
         "lr-truncated-parquet", "lr-truncated-parquet-foreign", "lr-truncated-episodes",
         "lr-feature-absent", "lr-feature-absent-foreign"]


@pytest.mark.parametrize("kind", KINDS)
def test_damaged_folder_is_one_line_and_store_unchanged(exports: dict[str, Path], tmp_path: Path, kind: str) -> None:
    target = build_store(tmp_path / "target.zarr", n=1)
    before = store_fingerprint(target)
    how, folder, needles = _damage(kind, exports, tmp_path)
    proc = run_cli("ingest", how, str(folder), "--store", str(target))
    assert_one_line_error(proc, "SourceError" if "feature" not in kind else "SourceFieldError", *needles)
    assert store_fingerprint(target) == before
    fresh = tmp_path / "fresh.zarr"  # into a new path: nothing is left behind
    proc = run_cli("ingest", how, str(folder), "--store", str(fresh))
    assert_one_line_error(proc, *needles)
    assert not fresh.exists()


def test_undamaged_exports_still_ingest(exports: dict[str, Path], tmp_path: Path) -> None:
    for how, key in (("hf", "hf"), ("lerobot", "lr"), ("lerobot", "lr_foreign")):
        proc = run_cli("ingest", how, str(exports[key]), "--store", str(tmp_path / f"{key}.zarr"), "--json")
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout)["added"] == 5
