"""The JSON Schemas in ``schemas/`` are generated from pydantic models; this is the list.

``python -m ldp_data.schemas`` rewrites them; ``tests/test_schemas.py`` fails if they drift.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from pydantic import BaseModel

from ldp_data.interop.models import DPZarrAttrs, HFSidecar, LeRobotSidecar, RobomimicAttrs
from ldp_data.models import EpisodeRecord, ProvenanceRecord, StoreInfo, StreamSpec, TextColumnAttrs
from ldp_data.recipes import Recipe
from ldp_data.sources.teleop.mapping import TeleopMapping
from ldp_data.store.collection import CollectionManifest
from ldp_data.studies import Study

SCHEMA_MODELS: dict[str, type[BaseModel]] = {
    "store-info": StoreInfo,
    "stream-spec": StreamSpec,
    "episode-record": EpisodeRecord,
    "provenance-record": ProvenanceRecord,
    "text-column": TextColumnAttrs,
    "teleop-mapping": TeleopMapping,
    "interop-hf-sidecar": HFSidecar,
    "interop-lerobot-sidecar": LeRobotSidecar,
    "interop-dp-zarr-attrs": DPZarrAttrs,
    "interop-robomimic-attrs": RobomimicAttrs,
    "recipe": Recipe,
    "study": Study,
    "collection-manifest": CollectionManifest,
}

SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"


def render(model: type[BaseModel]) -> str:
    schema = model.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def write_all(directory: Path = SCHEMA_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for stem, model in SCHEMA_MODELS.items():
        path = directory / f"{stem}.schema.json"
        path.write_text(render(model))
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_all():
        print(p.name, file=sys.stderr)
