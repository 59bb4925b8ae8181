"""The single-writer lock: an ``flock`` on ``<store>/.ldp-lock``.

The kernel drops an ``flock`` when its process dies, so a killed writer never leaves a stale
lock behind. The file's text names the holder for the second writer's error message.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path

from ldp_data.errors import StoreLockedError


class WriterLock:
    def __init__(self, root: Path) -> None:
        self.path = root / ".ldp-lock"
        self._fd: int | None = None

    def acquire(self, command: str = "") -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
            except (ValueError, OSError):
                holder = {}
            os.close(fd)
            who = f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}"
            what = f" running '{holder['command']}'" if holder.get("command") else ""
            since = f" since {holder['since']}" if holder.get("since") else ""
            raise StoreLockedError(
                f"{self.path.parent}: another writer holds the store ({who}{what}{since}); "
                "wait for it to finish, or open the store read-only"
            ) from None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
                "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None
