"""Interop with other dataset formats: Hugging Face ``datasets``, LeRobot (v3.0 export; v3.0 and
v2.1 import) and Diffusion Policy's zarr replay buffer (export).

Every export selects episodes the same way (:func:`~ldp_data.interop.common.select_for_export`)
and writes into a temporary folder beside the output that is renamed into place at the end, so
a failed export leaves nothing half-written.
"""

from ldp_data.interop.common import ExportResult, ExportSelection, select_for_export

__all__ = ["ExportResult", "ExportSelection", "select_for_export"]
