"""schemas/*.json are generated from the pydantic models; fail when they drift."""

from __future__ import annotations

import json

import pytest

from ldp_data.schemas import SCHEMA_DIR, SCHEMA_MODELS, render


@pytest.mark.parametrize("stem", sorted(SCHEMA_MODELS))
def test_checked_in_schema_matches_model(stem: str) -> None:
    path = SCHEMA_DIR / f"{stem}.schema.json"
    assert path.exists(), f"{path.name} missing: run python -m ldp_data.schemas"
    assert path.read_text() == render(SCHEMA_MODELS[stem]), (
        f"{path.name} is out of date with its model: run python -m ldp_data.schemas"
    )


def test_no_stale_schema_files() -> None:
    stems = {p.name.removesuffix(".schema.json") for p in SCHEMA_DIR.glob("*.schema.json")}
    assert stems == set(SCHEMA_MODELS), stems ^ set(SCHEMA_MODELS)


def test_store_metadata_validates_against_schema(tmp_path) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    from ldp_data.store import Store

    with Store.create(tmp_path / "s.zarr") as st:
        info = st.info.model_dump(mode="json")
    schema = json.loads((SCHEMA_DIR / "store-info.schema.json").read_text())
    jsonschema.validate(info, schema)
