"""Benchmark: ``ldp-data view`` on a 1,000-episode store, in headless Chromium.

    .venv/bin/python bench/bench_view.py                         # writes the stores in a temp dir
    .venv/bin/python bench/bench_view.py --store big.zarr --small small.zarr   # reuse stores

Figures (goals from the issue):

* list page: navigation to the list drawn (``/`` → 200 rows, counts over all episodes) — < 1 s;
* first frame: navigation to an episode page until its first camera frame is on the canvas
  (episodes not seen before) — < 300 ms;
* scrubbing: frames drawn per second while stepping through a fresh episode frame by frame,
  each step waiting until its frame is on the canvas (84×84) — ≥ 30 frames/s; also the server
  alone (sequential frame requests);
* memory: the server process's RSS after the same work on a 100- and a 1,000-episode store
  (flat in store size: only the episode table, one row per episode, is held).

The server is the real CLI (``ldp-data view --port 0``) in its own process; the browser is
Debian's ``chromium`` driven by Playwright.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make_store(path: Path, episodes: int, length: int, size: int) -> None:
    from ldp_data.report.example import write_example_store

    if (path / "zarr.json").exists():
        return
    t0 = time.perf_counter()
    a = episodes // 3
    write_example_store(path, expert=episodes - 2 * a, action_free=a, suboptimal=a, length=length, image_size=size,
                        latent_dim=0)
    print(f"wrote {path} ({episodes} episodes) in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


def start_server(store: Path) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([sys.executable, "-m", "ldp_data", "view", str(store), "--port", "0", "--no-open", "--json"],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    buf = ""
    while not buf.rstrip().endswith("}"):
        line = proc.stdout.readline() if proc.stdout else ""
        if not line:
            raise RuntimeError("the viewer did not start")
        buf += line
    return proc, json.loads(buf)["url"]


def measure(store: Path, browser, n_pages: int) -> dict[str, float]:  # noqa: ANN001
    proc, url = start_server(store)
    base = url.rstrip("/")
    try:
        rss0 = psutil.Process(proc.pid).memory_info().rss
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        # list page: warm once (the browser's own first start), then timed
        page.goto(url)
        page.wait_for_selector("body[data-loaded='1']")
        list_times = []
        for q in ["", "?where=optimal%3Dfalse", "?sort=length&desc=1", ""]:
            t0 = time.perf_counter()
            page.goto(url + q, wait_until="commit")
            page.wait_for_selector("body[data-loaded='1']")
            list_times.append(time.perf_counter() - t0)
        rows = page.locator("#eps tbody tr").count()
        total = json.loads(urllib.request.urlopen(base + "/api/info").read())["episodes"]
        t0 = time.perf_counter()
        urllib.request.urlopen(base + "/api/episodes?limit=5000").read()
        api_all = time.perf_counter() - t0
        # first frame of episodes not seen before
        first, in_page, html_ms = [], [], []
        ids = [int(i * (total - 1) / max(1, n_pages - 1)) for i in range(n_pages)]
        for ep in ids:
            t0 = time.perf_counter()
            page.goto(f"{base}/episode/{ep}", wait_until="commit")
            page.wait_for_function("(() => { const c = document.querySelector('canvas[data-camera]');"
                                   " return c && c.dataset.shown === '0'; })()", polling="raf")
            first.append(time.perf_counter() - t0)
            in_page.append(page.evaluate("window.__firstFrameMs"))
            html_ms.append(page.evaluate("performance.getEntriesByType('navigation')[0].responseEnd"))
        # scrubbing a fresh episode frame by frame, waiting for each frame to be drawn
        page.goto(f"{base}/episode/{(ids[0] + 1) % total}")
        page.wait_for_function("document.querySelector('canvas[data-camera]')?.dataset.shown === '0'")
        fps = page.evaluate("""async () => {
            const c = document.querySelector('canvas[data-camera]');
            const n = parseInt(document.getElementById('scrub').max, 10) + 1;
            const t0 = performance.now();
            for (let i = 1; i < n; i++) {
                const s = document.getElementById('scrub'); s.value = String(i);
                s.dispatchEvent(new Event('input'));
                while (c.dataset.shown !== String(i)) await new Promise(r => requestAnimationFrame(r));
            }
            return (n - 1) / ((performance.now() - t0) / 1000);
        }""")
        # the server alone: sequential frame requests of another fresh episode
        ep = (ids[0] + 2) % total
        info = json.loads(urllib.request.urlopen(f"{base}/api/episodes/{ep}").read())
        cam = info["cameras"][0]["name"]
        n = info["record"]["length"]
        t0 = time.perf_counter()
        for t in range(n):
            urllib.request.urlopen(f"{base}/api/episodes/{ep}/frames/{t}?camera={cam}").read()
        server_fps = n / (time.perf_counter() - t0)
        page.close()
        rss1 = psutil.Process(proc.pid).memory_info().rss
        return {"episodes": total, "rows_shown": rows,
                "list_page_s_median": statistics.median(list_times[1:]), "list_page_s_max": max(list_times),
                "api_all_rows_s": api_all,
                "first_frame_ms_median": 1000 * statistics.median(first), "first_frame_ms_max": 1000 * max(first),
                "first_frame_ms_in_page_median": statistics.median(in_page), "first_frame_ms_in_page_max": max(in_page),
                "page_html_received_ms_median": statistics.median(html_ms),
                "scrub_fps_browser": fps, "frame_requests_per_s": server_fps,
                "server_rss_mb_start": rss0 / 2**20, "server_rss_mb_after": rss1 / 2**20}
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, help="the big store (written when missing)")
    ap.add_argument("--small", type=Path, help="the small store for the memory comparison (written when missing)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--length", type=int, default=40)
    ap.add_argument("--image-size", type=int, default=84)
    ap.add_argument("--pages", type=int, default=10, help="episode pages opened for the first-frame figure")
    ap.add_argument("--smoke", action="store_true", help="seconds: 20 short 32x32 episodes, 2 pages")
    args = ap.parse_args()
    if args.smoke:
        args.episodes, args.length, args.image_size, args.pages = 20, 10, 32, 2

    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit("chromium is not installed")
    tmp = Path(tempfile.mkdtemp(prefix="bench-view-"))
    big = args.store or tmp / "big.zarr"
    small = args.small or tmp / "small.zarr"
    make_store(small, max(10, args.episodes // 10), args.length, args.image_size)
    make_store(big, args.episodes, args.length, args.image_size)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
        out = {"small": measure(small, browser, args.pages), "big": measure(big, browser, args.pages)}
        browser.close()
    print(json.dumps(out, indent=2))
    if not (args.store and args.small):
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
