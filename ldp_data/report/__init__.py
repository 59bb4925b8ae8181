"""Coverage reports: ``ldp-data inspect STORE --report OUT``.

What the data covers, as pictures and numbers: composition by source × flags × split × tag,
end-effector / object / joint-space coverage coloured by LDP role, actions, episode lengths,
success and outliers, image grids and brightness, latent projections — one self-contained HTML
file (PNGs embedded), the same PNGs, and ``report.json``. See ``docs/report.md``.
"""

from ldp_data.report.build import REPORT_VERSION, ReportResult, build_report
from ldp_data.report.config import PRESETS, ReportConfig
from ldp_data.report.scan import ROLE_COLORS, ROLES

__all__ = ["PRESETS", "REPORT_VERSION", "ROLES", "ROLE_COLORS", "ReportConfig", "ReportResult", "build_report"]
