"""Shared fixtures: small robomimic-format files and stores generated per test."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
# the small real files beside the project (../shared/data); LDP_DATA_SHARED_DATA points elsewhere
SHARED_DATA = Path(os.environ.get("LDP_DATA_SHARED_DATA") or ROOT.parent / "shared" / "data")

# CI sets LDP_DATA_REQUIRE_ALL=1 (.ci/run): then a test that would skip because a declared
# dependency, the shared data, Chromium or a video codec is missing FAILS instead, so a broken
# install cannot turn tests into skips and stay green. Only these may still skip:
MAY_SKIP_MARKERS = ("gpu", "lerobot", "peer")


def _require_all() -> bool:
    return os.environ.get("LDP_DATA_REQUIRE_ALL", "") not in ("", "0")


def _skip_reason(report: pytest.TestReport | pytest.CollectReport) -> str:
    lr = report.longrepr
    reason = str(lr[2]) if isinstance(lr, tuple) and len(lr) == 3 else str(lr)
    return reason.removeprefix("Skipped: ")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> object:
    outcome = yield
    report = outcome.get_result()
    if report.skipped and _require_all() and not hasattr(report, "wasxfail"):
        if not any(item.get_closest_marker(m) for m in MAY_SKIP_MARKERS):
            report.outcome = "failed"
            report.longrepr = f"skipped, but LDP_DATA_REQUIRE_ALL=1 forbids it: {_skip_reason(report)}"


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> object:
    outcome = yield
    report = outcome.get_result()
    if report.skipped and _require_all():  # a module-level importorskip
        report.outcome = "failed"
        report.longrepr = f"{collector.nodeid}: skipped, but LDP_DATA_REQUIRE_ALL=1 forbids it: {_skip_reason(report)}"


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip("shared sample data (../shared/data beside the project) is not present")
    return SHARED_DATA


@pytest.fixture
def make_robomimic(tmp_path: Path) -> Callable[..., Path]:
    """``make_robomimic(name, **kw)`` writes a robomimic file with synthetic scenes (see
    :func:`ldp_data.testing.synthetic.write_robomimic`)."""
    from ldp_data.testing.synthetic import write_robomimic

    def make(name: str = "demo.hdf5", **kw: object) -> Path:
        kw.setdefault("n_demos", 3)
        kw.setdefault("length", 12)
        kw.setdefault("image_size", 84)
        return write_robomimic(tmp_path / name, **kw)  # type: ignore[arg-type]

    return make


@pytest.fixture
def store_path(tmp_path: Path) -> Path:
    return tmp_path / "store.zarr"
