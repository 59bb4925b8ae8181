"""Shared set-up of the viewer's tests: a small store and a real server on a free port."""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from ldp_data.report.example import write_example_store
from ldp_data.view import make_config, start_in_thread

ROOT = Path(__file__).resolve().parents[1]


def small_store(path: Path, image_size: int = 32) -> Path:
    """9 episodes (3 expert, 3 action-free, 3 suboptimal) of about 20 steps, one camera."""
    return write_example_store(path, expert=3, action_free=3, suboptimal=3, length=20, image_size=image_size,
                               latent_dim=0)


def start(store: Path, **kw: Any):  # noqa: ANN201
    host = kw.pop("host", "127.0.0.1")
    return start_in_thread(make_config(str(store), host=host, **kw), host=host, port=0)


def request(running: Any, method: str, path: str, body: Any = None, *, headers: dict[str, str] | None = None,
            raw: bytes | None = None, host_header: str | None = None) -> tuple[int, dict[str, str], bytes]:
    """One HTTP request to the running server (no redirects followed)."""
    conn = http.client.HTTPConnection("127.0.0.1", running.port, timeout=30)
    hdrs = dict(headers or {})
    data = raw
    if body is not None:
        data = json.dumps(body).encode()
        hdrs.setdefault("Content-Type", "application/json")
    if host_header is not None:
        hdrs["Host"] = host_header
    conn.request(method, path, body=data, headers=hdrs)
    resp = conn.getresponse()
    out = resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
    conn.close()
    return out


def get_json(running: Any, path: str) -> tuple[int, Any]:
    status, _, body = request(running, "GET", path)
    return status, json.loads(body)


def tree_digest(path: Path) -> str:
    """Every file under the store (name, size, bytes) except the lock file: equal = nothing written."""
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")):
        if p.is_file() and p.name != ".ldp-lock":
            h.update(str(p.relative_to(path)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


class LockHolder:
    """Another process that holds the store's writer lock until stopped."""

    def __init__(self, store: Path) -> None:
        code = ("import sys,time\nfrom ldp_data.store import Store\n"
                f"st = Store.open({str(store)!r}, mode='a', command='other writer')\n"
                "print('held', flush=True)\nsys.stdin.read()\nst.close()\n")
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env=env)
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if line.strip() != "held":
            self.proc.kill()
            raise RuntimeError("the lock holder did not start")

    def release(self) -> None:
        if self.proc.poll() is None and self.proc.stdin:
            self.proc.stdin.close()
            self.proc.wait(timeout=30)

    def __enter__(self) -> LockHolder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def wait_for(cond: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.05)
