"""The episode store (zarr v3): :class:`Store`, :class:`Query` and the records they return."""

from ldp_data.models import EpisodeRecord, ProvenanceRecord, StoreInfo, StreamSpec
from ldp_data.store import zstd_dict as _zstd_dict  # noqa: F401 - registers the image codec with zarr
from ldp_data.store.collection import Collection
from ldp_data.store.query import Query
from ldp_data.store.store import AppendResult, Store

__all__ = ["AppendResult", "Collection", "EpisodeRecord", "ProvenanceRecord", "Query", "Store", "StoreInfo", "StreamSpec"]
