"""``ldp-data view`` in a real headless Chromium (Debian's ``chromium``, driven by Playwright's
Python package; no browser is downloaded): the list loads and filters, an episode plays, a
label set with the keyboard lands in the store and the log, a held lock shows as a refusal.

Screenshots go to ``$LDP_VIEW_SHOTS`` when set (to look at them), else to the test's tmp dir.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from ldp_data.store import Store
from tests.helpers import run_cli
from tests.view_fixtures import LockHolder, small_store, start, tree_digest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (scripts/bootstrap installs it)")
sync_api = pytest.importorskip("playwright.sync_api")

# Flags Chromium needs here (as in test_report_html.py): root in a container, no GPU.
ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-extensions"]


def shots_dir(tmp_path: Path) -> Path:
    d = Path(os.environ.get("LDP_VIEW_SHOTS") or tmp_path / "shots")
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture
def page(browser):
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    expected = ("status of 400", "status of 409")  # the refusals the tests provoke

    def console(m) -> None:  # noqa: ANN001
        if m.type == "error" and not any(e in m.text for e in expected):
            errors.append(m.text)

    pg.on("console", console)
    pg.errors = errors  # type: ignore[attr-defined]
    yield pg
    ctx.close()


def loaded(pg) -> None:  # noqa: ANN001
    pg.wait_for_selector("body[data-loaded='1']", timeout=15000)


def test_list_loads_and_filters(tmp_path, page):
    store = small_store(tmp_path / "s.zarr")
    srv = start(store)
    try:
        page.goto(srv.url)
        loaded(page)
        assert page.locator("#eps tbody tr").count() == 9
        assert "9 episodes match" in page.inner_text("#summary")
        assert "optimal=false 3" in page.inner_text("#counts")
        page.wait_for_function("Array.from(document.querySelectorAll('img.thumb')).every(i => i.complete && i.naturalWidth > 0)")
        page.screenshot(path=str(shots_dir(tmp_path) / "list.png"), full_page=True)
        page.fill("#where", "optimal=false and length>=15")
        page.press("#where", "Enter")
        page.wait_for_url("**where=*")
        loaded(page)
        with Store.open(store) as st:
            want = [r.id for r in st.episodes("optimal=false and length>=15")]
        ids = [int(x) for x in page.locator("#eps tbody tr").evaluate_all("rs => rs.map(r => r.dataset.id)")]
        assert ids == want and 0 < len(ids) < 9
        page.click("th[data-key='length']")  # sort by length
        page.wait_for_url("**sort=length*")
        loaded(page)
        page.fill("#where", "colour=red")
        page.press("#where", "Enter")
        page.wait_for_selector("#status.error")
        assert "unknown field 'colour'" in page.inner_text("#status")
        page.screenshot(path=str(shots_dir(tmp_path) / "list-bad-query.png"))
        assert not page.errors, page.errors
    finally:
        srv.stop()


def test_episode_plays_with_the_scrubber(tmp_path, page):
    store = small_store(tmp_path / "s.zarr", image_size=84)
    srv = start(store)
    try:
        page.goto(srv.url.rstrip("/") + "/episode/0")
        loaded(page)
        cam = page.locator("canvas[data-camera]")
        page.wait_for_function("document.querySelector('canvas[data-camera]').dataset.shown === '0'")
        first = cam.screenshot()
        length = Store.open(store).episode(0).length
        # drag the scrubber to near its end, as a user would
        box = page.locator("#scrub").bounding_box()
        page.mouse.click(box["x"] + box["width"] * 0.9, box["y"] + box["height"] / 2)
        page.wait_for_function("parseInt(document.querySelector('canvas[data-camera]').dataset.shown) > 5")
        shown = int(cam.get_attribute("data-shown"))
        assert shown == int(page.input_value("#scrub")) and shown > length // 2
        later = cam.screenshot()
        assert first != later
        a = np.frombuffer(first, np.uint8)
        assert a.size > 0
        # the time plots mark the scrubber's time
        markers = page.locator(".plots canvas").evaluate_all("cs => cs.map(c => c.dataset.marker)")
        assert len(markers) >= 3 and set(markers) == {str(shown)}
        # frame stepping with the keyboard
        page.keyboard.press("ArrowLeft")
        page.wait_for_function(f"document.querySelector('canvas[data-camera]').dataset.shown === '{shown - 1}'")
        page.screenshot(path=str(shots_dir(tmp_path) / "episode.png"), full_page=True)
        # play runs to the end
        page.keyboard.press("Home")
        page.click("#play")
        page.wait_for_function(f"document.querySelector('canvas[data-camera]').dataset.shown === '{length - 1}'",
                               timeout=20000)
        assert not page.errors, page.errors
    finally:
        srv.stop()


def test_keyboard_label_reaches_store_and_log(tmp_path, page):
    store = small_store(tmp_path / "s.zarr")
    srv = start(store, allow_label=True)
    try:
        page.goto(srv.url.rstrip("/") + "/episode/1?where=optimal%3Dtrue")
        loaded(page)
        page.wait_for_selector("#labels:not([hidden])")
        page.keyboard.press("2")  # suboptimal
        page.wait_for_function("document.body.dataset.labelStatus === '200'")
        assert "saved" in page.inner_text("#status")
        assert page.inner_text("dd[data-field='optimal']") == "false"
        page.screenshot(path=str(shots_dir(tmp_path) / "labelled.png"), full_page=True)
        with Store.open(store) as st:
            assert st.episode(1).optimal is False
        log = json.loads(run_cli("log", str(store), "--json", check=True).stdout)
        assert log[-1]["command"] == "label" and log[-1]["summary"]["ids"] == "1"
        assert log[-1]["args"]["optimal"] is False
        # j: the next episode within the filter the page came from (optimal=true: 0..5, now without 1)
        page.keyboard.press("j")
        page.wait_for_url("**/episode/2?where=*")
        loaded(page)
        page.keyboard.press("3")  # unknown
        page.wait_for_function("document.body.dataset.labelStatus === '200'")
        with Store.open(store) as st:
            assert st.episode(2).optimal is None
        assert not page.errors, page.errors
    finally:
        srv.stop()


def test_refused_lock_is_shown_and_store_unchanged(tmp_path, page):
    store = small_store(tmp_path / "s.zarr")
    srv = start(store, allow_label=True)
    try:
        page.goto(srv.url.rstrip("/") + "/episode/4")
        loaded(page)
        page.wait_for_selector("#labels:not([hidden])")
        with LockHolder(store):
            before = tree_digest(store)
            page.keyboard.press("2")
            page.wait_for_function("document.body.dataset.labelStatus === '409'")
            text = page.inner_text("#status")
            assert "refused (409)" in text and "another writer holds the store" in text and "other writer" in text
            assert page.is_visible("#retry")
            assert page.inner_text("dd[data-field='optimal']") == "true"
            page.screenshot(path=str(shots_dir(tmp_path) / "refused.png"), full_page=True)
            assert tree_digest(store) == before
        with Store.open(store) as st:
            assert st.episode(4).optimal is True
        page.click("#retry")  # the kept change goes through once the other writer is done
        page.wait_for_function("document.body.dataset.labelStatus === '200'")
        with Store.open(store) as st:
            assert st.episode(4).optimal is False
    finally:
        srv.stop()


def test_hostile_text_is_shown_as_text(tmp_path, page):
    """Source keys, tasks and attributes come from files: they are shown, never run as HTML."""
    from ldp_data.episode import Episode

    store = tmp_path / "s.zarr"
    evil = "</script><script>window.__pwned=1</script><img src=x onerror=window.__pwned=2>"
    rng = np.random.default_rng(0)
    with Store.create(store) as st, st.operation("test"):
        st.append_episode(Episode(
            streams={"obs/q": rng.normal(size=(6, 2)).astype(np.float32),
                     "action": rng.uniform(-1, 1, (6, 2)).astype(np.float32)},
            source_kind="x", source_uri=evil, source_key=evil, task=evil, optimal=True, attrs={"note": evil}))
    srv = start(store)
    try:
        for path in ("/", "/episode/0"):
            page.goto(srv.url.rstrip("/") + path)
            loaded(page)
            assert page.evaluate("window.__pwned === undefined")
        assert evil in page.inner_text("#attrs") and evil in page.inner_text("#title")
        assert not page.errors, page.errors
    finally:
        srv.stop()
