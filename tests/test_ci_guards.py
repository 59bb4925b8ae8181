"""CI's guards: with LDP_DATA_REQUIRE_ALL=1 a skip is a failure (except GPU and LeRobot tests),
and every benchmark script still runs at its --smoke size."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from .helpers import ROOT

INNER = '''
import pytest

def test_missing_codec():
    pytest.skip("this PyAV has no libsvtav1 encoder")

@pytest.mark.gpu
def test_on_gpu():
    pytest.skip("needs a CUDA GPU")

@pytest.mark.lerobot
def test_lerobot():
    pytest.skip("lerobot is not importable here")

def test_fine():
    assert True
'''


def _inner_pytest(tmp_path: Path, require_all: str, module: str = INNER) -> subprocess.CompletedProcess[str]:
    (tmp_path / "conftest.py").write_text((ROOT / "tests" / "conftest.py").read_text())
    (tmp_path / "test_inner.py").write_text(module)
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n  gpu: g\n  lerobot: l\n")
    env = dict(os.environ, LDP_DATA_REQUIRE_ALL=require_all)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider", str(tmp_path)],
                          capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)


def test_require_all_turns_skips_into_failures(tmp_path: Path) -> None:
    proc = _inner_pytest(tmp_path, "1")
    assert proc.returncode == 1, proc.stdout
    assert "FAILED test_inner.py::test_missing_codec" in proc.stdout
    assert "LDP_DATA_REQUIRE_ALL=1 forbids it: this PyAV has no libsvtav1 encoder" in proc.stdout
    assert "SKIPPED" in proc.stdout and "1 failed, 1 passed, 2 skipped" in proc.stdout  # gpu, lerobot


def test_without_require_all_skips_stay_skips(tmp_path: Path) -> None:
    proc = _inner_pytest(tmp_path, "")
    assert proc.returncode == 0, proc.stdout
    assert "1 passed, 3 skipped" in proc.stdout


def test_require_all_fails_a_module_level_importorskip(tmp_path: Path) -> None:
    proc = _inner_pytest(tmp_path, "1", "import pytest\npytest.importorskip('no_such_module_xyz')\n\ndef test_x():\n    pass\n")
    assert proc.returncode != 0 and "forbids it" in proc.stdout and "no_such_module_xyz" in proc.stdout


def test_ci_sets_require_all() -> None:
    assert "LDP_DATA_REQUIRE_ALL=1" in (ROOT / ".ci" / "run").read_text()


BENCHES = sorted(p.name for p in (ROOT / "bench").glob("bench_*.py"))


def test_every_benchmark_has_a_smoke_size() -> None:
    assert len(BENCHES) >= 9
    for name in BENCHES:
        assert '"--smoke"' in (ROOT / "bench" / name).read_text(), f"bench/{name} has no --smoke size"


@pytest.mark.slow
@pytest.mark.parametrize("name", BENCHES)
def test_benchmark_runs_at_smoke_size(name: str, tmp_path: Path) -> None:
    """The script runs end to end at its --smoke size (its figures are not checked)."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / name), "--smoke"], capture_output=True, text=True,
                          cwd=tmp_path, env=env, timeout=600)
    assert proc.returncode == 0, f"bench/{name} --smoke failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    assert proc.stdout.strip(), f"bench/{name} --smoke printed nothing"
    assert not list(tmp_path.iterdir()), "a benchmark left files in its working directory"


@pytest.mark.slow
def test_bench_layout_compares_with_a_baseline_tree(tmp_path: Path) -> None:
    """``bench_layout.py --baseline-tree`` ingests with that checkout's ldp-data in the same
    rounds and reports the per-round ratio (here the baseline is this tree itself)."""
    import json

    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_layout.py"), "--smoke", "--parts", "stores",
                           "--only-default", "--workers", "auto", "--reps", "2", "--baseline-tree", str(ROOT), "--json"],
                          capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    layouts = json.loads(proc.stdout)["stores"]["layouts"]
    default = next(name for name in layouts if name.startswith("default"))
    assert layouts[default]["vs_baseline"] > 0 and layouts["baseline tree, default"]["steps_per_s"] > 0
    assert "now / baseline tree, per round" in proc.stderr and not list(tmp_path.iterdir())
