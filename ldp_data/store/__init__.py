"""The episode store (zarr v3): :class:`Store`, :class:`Query` and the records they return.

The names below are imported when first asked for (``from ldp_data.store import Store``), not
with the package: an ingest worker that needs only ``ldp_data.store._prepare`` then starts
without zarr. Asking for any of them registers the image codec with zarr first.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ldp_data.models import EpisodeRecord, ProvenanceRecord, StoreInfo, StreamSpec
    from ldp_data.store.collection import Collection
    from ldp_data.store.query import Query
    from ldp_data.store.store import AppendResult, Store

_WHERE = {
    "AppendResult": "ldp_data.store.store",
    "Collection": "ldp_data.store.collection",
    "EpisodeRecord": "ldp_data.models",
    "ProvenanceRecord": "ldp_data.models",
    "Query": "ldp_data.store.query",
    "Store": "ldp_data.store.store",
    "StoreInfo": "ldp_data.models",
    "StreamSpec": "ldp_data.models",
}
__all__ = ["AppendResult", "Collection", "EpisodeRecord", "ProvenanceRecord", "Query", "Store", "StoreInfo", "StreamSpec"]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'ldp_data.store' has no attribute {name!r}")
    importlib.import_module("ldp_data.store.zstd_dict")  # registers the image codec with zarr
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
