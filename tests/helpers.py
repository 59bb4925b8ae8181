"""Test helpers: run the CLI in a subprocess, fingerprint a store."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args: str, check: bool = False, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run ``ldp-data ARGS`` as a user would (a fresh process)."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), COLUMNS="200")
    proc = subprocess.run([sys.executable, "-m", "ldp_data", *args], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"ldp-data {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


def store_fingerprint(path: Path) -> str:
    """A digest of what a reader sees: commit counts, stream specs, episode rows and every
    committed step of every stream. Equal digests = the store's contents are unchanged."""
    import numpy as np

    from ldp_data.store import Store

    h = hashlib.sha256()
    with Store.open(path) as st:
        h.update(repr((st.n_episodes, st.n_steps)).encode())
        h.update(repr(sorted((k, v.model_dump_json()) for k, v in st.stream_specs.items())).encode())
        for rec in st.episodes():
            h.update(rec.model_dump_json().encode())
            h.update(repr(st.episode_attrs(rec.id)).encode())
        for name in st.stream_specs:
            data = st.array(name)[: st.n_steps]
            h.update(np.ascontiguousarray(data).tobytes())
    return h.hexdigest()


def assert_one_line_error(proc: subprocess.CompletedProcess[str], *needles: str) -> str:
    assert proc.returncode == 1, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]
