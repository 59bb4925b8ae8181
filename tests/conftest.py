"""Shared fixtures: small robomimic-format files and stores generated per test."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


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
