"""``ldp-data view``: look at a store's episodes in the browser and label them by eye, or send
them to the Rerun viewer. See :mod:`ldp_data.view.app` for the web API."""

from __future__ import annotations

from ldp_data.view.app import ViewConfig, create_app
from ldp_data.view.server import Running, make_config, serve, start_in_thread

__all__ = ["Running", "ViewConfig", "create_app", "make_config", "serve", "start_in_thread"]
