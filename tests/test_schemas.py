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


def test_populated_store_validates_against_schemas(tmp_path) -> None:
    """What a real store holds on disk — the root attribute while table rows are pending and
    after they are copied, every stream spec (images, actions, a derived latent stream), every
    episode record (stripped, action-free, labelled, split) and the provenance log — validates
    against the checked-in schemas."""
    import jsonschema
    import numpy as np

    from ldp_data.curation import LabelChange, label, split_fractions
    from ldp_data.store import Store
    from tests.test_store import make_episode

    def schema(stem: str) -> dict:
        return json.loads((SCHEMA_DIR / f"{stem}.schema.json").read_text())

    def on_disk(path) -> dict:
        return json.loads((path / "zarr.json").read_text())["attributes"]["ldp_data"]

    path = tmp_path / "s.zarr"
    with Store.create(path) as st:
        with st.operation("ingest test", {"files": ["a.hdf5"]}):
            for i in range(5):
                st.append_episode(make_episode(4 + i, seed=i, actions=i != 3, optimal=i < 3))
        pending = on_disk(path)
        assert len(pending["pending_rows"]) == 5
        jsonschema.validate(pending, schema("store-info"))
        label(st, "id in 0..1", LabelChange(strip_actions=True, quality="good", add_tags=["x"]))
        split_fractions(st, "main", val=0.4, seed=0)
        blocks = [(r.start, np.zeros((r.length, 4), np.float32)) for r in st.episodes()]
        st.write_derived_stream("latent/agentview", [4], "float32", {"vae_checkpoint": "abc"}, blocks)
    info = on_disk(path)
    assert info["pending_rows"] == [] and set(info["streams"]) >= {"action", "latent/agentview", "obs/agentview_image"}
    jsonschema.validate(info, schema("store-info"))
    for spec in info["streams"].values():
        jsonschema.validate(spec, schema("stream-spec"))
    st = Store.open(path)
    recs = [r.model_dump(mode="json") for r in st.episodes()]
    assert {r["actions_stripped"] for r in recs} == {True, False} and any(r["splits"] for r in recs)
    for rec in recs:
        jsonschema.validate(rec, schema("episode-record"))
    prov = st._root["meta/provenance"]  # a text group (docs/store-format.md): bytes + [start, stop) offsets
    data, offsets = prov["bytes"][:].tobytes(), prov["offsets"][:]
    raw = [json.loads(data[a:b].decode()) for a, b in offsets if b > a]
    assert [p["command"] for p in raw] == ["ingest test", "label", "split"]
    for p in raw:
        jsonschema.validate(p, schema("provenance-record"))
