"""The report's HTML opens in headless Chromium (Debian's ``chromium``) without errors: a
screenshot of a sensible size with non-blank pixels, every embedded image decoded."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ldp_data.report import build_report
from ldp_data.report.example import write_example_store

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (scripts/bootstrap installs it "
                                                          "with apt-get when run as root)")

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--no-first-run",
         "--disable-extensions", "--allow-file-access-from-files", "--enable-logging=stderr", "--v=0"]

# Injected into a copy of the page (the report itself has no script): records script errors
# and images that failed to decode, in the DOM that --dump-dom prints.
PROBE = """<script>
window.__errors = [];
window.addEventListener('error', e => window.__errors.push(String(e.message || e.type)), true);
window.addEventListener('load', () => {
  const imgs = Array.from(document.images);
  const bad = imgs.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.alt);
  const d = document.createElement('pre'); d.id = 'probe';
  d.textContent = JSON.stringify({images: imgs.length, bad: bad, errors: window.__errors});
  document.body.appendChild(d);
});
</script>"""


def _chromium(args: list[str], tmp: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp / 'profile'}", *args], capture_output=True,
                          text=True, timeout=120)


def _page_errors(stderr: str) -> list[str]:
    """Console messages and failed loads from the page (not Chromium's own D-Bus chatter)."""
    return [ln for ln in stderr.splitlines()
            if ("CONSOLE" in ln and "ERROR" in ln.upper()) or "Uncaught" in ln or "net::ERR_" in ln
            or "Not allowed to load local resource" in ln]


def test_report_html_in_chromium(tmp_path):
    store = write_example_store(tmp_path / "store.zarr", expert=3, action_free=4, suboptimal=4, length=24,
                                image_size=32, latent_dim=6)
    res = build_report(store, tmp_path / "report", compare="optimal=false")
    html = res.html.read_text()
    assert "<script" not in html  # a static page

    shot = tmp_path / "shot.png"
    proc = _chromium(["--window-size=1280,2400", f"--screenshot={shot}", res.html.as_uri()], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not _page_errors(proc.stderr), _page_errors(proc.stderr)
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape == (2400, 1280, 3)
    nonwhite = (img < 245).any(axis=2).mean()
    assert nonwhite > 0.05, f"screenshot mostly blank ({nonwhite:.1%} non-white pixels)"
    colours = len(np.unique(img.reshape(-1, 3)[::7], axis=0))
    assert colours > 200, f"only {colours} colours: figures did not render"

    probed = tmp_path / "probed.html"
    probed.write_text(html.replace("</head>", PROBE + "</head>", 1))
    proc = _chromium(["--virtual-time-budget=5000", "--dump-dom", probed.as_uri()], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = re.search(r'<pre id="probe">(.*?)</pre>', proc.stdout, re.S)
    assert m, proc.stdout[-2000:]
    import json

    probe = json.loads(m.group(1).replace("&quot;", '"'))
    assert probe == {"images": len(res.numbers["figures"]), "bad": [], "errors": []}
    assert not _page_errors(proc.stderr), _page_errors(proc.stderr)
    assert "1. Composition" in proc.stdout and "Outliers" in proc.stdout
