"""bench/gpu.sh and bench/bench_gpu.py: the CPU path, and the offline wheel install logic.

No GPU is needed: the CPU path runs the same code at smoke sizes; gpu.sh is checked for what it
refuses, what --dry-run says, and (where wheels for this Python were downloaded) a real offline
install into a Python that sees only the standard library and torch's own stack.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT

GPU_SH = ROOT / "bench" / "gpu.sh"
TAG = f"cp{sys.version_info[0]}{sys.version_info[1]}"


def _sh(*args: str, env: dict[str, str] | None = None, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(GPU_SH), *args], capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, **(env or {})), cwd=ROOT)


@pytest.mark.slow
def test_bench_gpu_cpu_smoke_writes_every_figure(tmp_path: Path) -> None:
    out = tmp_path / "gpu.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_gpu.py"), "--device", "cpu", "--smoke",
                           "--json", str(out)], capture_output=True, text=True, env=env, timeout=900, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["environment"]["device"] == "cpu" and res["smoke"] is True and res["complete"] is True
    train = {(r["model"], r["variant"]): r for r in res["train"]}
    for model in ("vae", "planner", "idm"):
        assert train[(model, "fp32")]["speedup_vs_fp32"] == 1.0
        assert train[(model, "bf16")]["bf16"] and train[(model, "bf16")]["steps_per_s"] > 0
    assert train[("vae", "bf16+cl")]["channels_last"]
    assert not any(r.get("compile") for r in res["train"])  # compile is a CUDA default only
    samp = {(r["model"], r["mode"]): r for r in res["sampler"]}
    for model in ("vae", "planner", "idm"):
        for mode in ("main process", "DataLoader 1 workers"):
            r = samp[(model, mode)]
            assert r["batches_per_s"] > 0 and r["sampler_over_model"] > 0
    lat = {r["sampler"]: r for r in res["latency"]}
    assert set(lat) == {"DDPM-100", "DDIM-10"}
    assert lat["DDPM-100"]["chunk_s"] > lat["DDIM-10"]["chunk_s"] > 0  # 100 denoising steps cost more than 10
    assert not list(tmp_path.glob("bench_gpu_*")), "the sampler store was left behind"


def _fake_wheels(d: Path, tag: str) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for name in (f"numpy-2.4.6-{tag}-{tag}-manylinux_2_28_x86_64.whl", "zarr-3.1.6-py3-none-any.whl",
                 "torch-9.9.9-py3-none-any.whl"):
        (d / name).write_bytes(b"")  # names only: --dry-run and the checks never open them
    return d


def test_gpu_sh_refuses_clearly_and_dry_run_changes_nothing(tmp_path: Path) -> None:
    py = sys.executable
    proc = _sh("--dry-run", "--python", py, "--wheels", str(tmp_path / "none"))
    assert proc.returncode == 2 and "no wheels in" in proc.stderr and "gpu_wheels.sh" in proc.stderr
    other = "cp39" if TAG != "cp39" else "cp38"
    proc = _sh("--dry-run", "--python", py, "--wheels", str(_fake_wheels(tmp_path / "other", other)))
    assert proc.returncode == 2 and f"are for {other}" in proc.stderr and "--python-version" in proc.stderr
    proc = _sh("--dry-run", "--python", str(tmp_path / "no-such-python"), "--wheels", str(tmp_path))
    assert proc.returncode == 2 and "no Python interpreter" in proc.stderr
    target = tmp_path / "site"
    proc = _sh("--dry-run", "--python", py, "--wheels", str(_fake_wheels(tmp_path / "mine", TAG)), "--target", str(target))
    assert proc.returncode == 0, proc.stderr
    assert "pip install --no-index --no-deps --target" in proc.stdout and "bench/bench_gpu.py" in proc.stdout
    assert "torch " in proc.stdout  # it checked the machine's torch
    assert not target.exists()  # a dry run installs nothing


def _torch_only_python(tmp_path: Path) -> Path:
    """A Python that sees the standard library, torch's own stack and PYTHONPATH only (``-S``):
    what a GPU machine with PyTorch and none of this project's packages looks like."""
    import torch

    site = Path(torch.__file__).resolve().parents[1]
    only = tmp_path / "torch-site"
    only.mkdir()
    keep = ["torch", "torchgen", "functorch", "filelock", "typing_extensions.py", "setuptools", "_distutils_hack",
            "sympy", "mpmath", "networkx", "jinja2", "markupsafe", "fsspec", "pip"]
    for name in keep + [p.name for p in site.glob("torch-*.dist-info")]:
        if (site / name).exists():
            (only / name).symlink_to(site / name)
    wrapper = tmp_path / "python"
    wrapper.write_text(f'#!/usr/bin/env bash\nexport PYTHONPATH="${{PYTHONPATH:+$PYTHONPATH:}}{only}"\n'
                       f'exec {sys.executable} -S "$@"\n')
    wrapper.chmod(0o755)
    check = subprocess.run([str(wrapper), "-c", "import numpy"], capture_output=True, text=True, cwd=tmp_path)
    assert check.returncode != 0, "the torch-only Python still sees numpy: not isolated"
    return wrapper


def _wheels_for_this_python() -> Path | None:
    for d in (os.environ.get("LDP_GPU_TEST_WHEELS"), str(ROOT / "bench" / ".gpu-wheels")):
        if d and any(TAG in p.name for p in Path(d).glob("*.whl")):
            return Path(d)
    return None


@pytest.mark.slow
@pytest.mark.peer
def test_gpu_sh_installs_offline_into_a_torch_only_python(tmp_path: Path) -> None:
    """The real wheels (bench/gpu_wheels.sh --python-version of this Python, or LDP_GPU_TEST_WHEELS)
    installed with --no-index into an empty target; the project's store, samplers and models import."""
    wheels = _wheels_for_this_python()
    if wheels is None:
        pytest.skip(f"no {TAG} wheels: run bench/gpu_wheels.sh --dest DIR --python-version "
                    f"{sys.version_info[0]}.{sys.version_info[1]} and set LDP_GPU_TEST_WHEELS=DIR")
    py = _torch_only_python(tmp_path)
    target = tmp_path / "site"
    proc = _sh("--install-only", "--python", str(py), "--wheels", str(wheels), "--target", str(target),
               env={"PYTHONPATH": ""})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "imports ok" in proc.stdout
    assert (target / "zarr").is_dir() and (target / "pydantic_core").is_dir() and (target / ".installed-from").exists()
    again = _sh("--install-only", "--python", str(py), "--wheels", str(wheels), "--target", str(target),
                env={"PYTHONPATH": ""})
    assert again.returncode == 0 and "already installed" in again.stdout
