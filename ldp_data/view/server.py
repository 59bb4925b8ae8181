"""Run the viewer app with uvicorn (in the foreground, or in a thread for tests and benchmarks)."""

from __future__ import annotations

import ipaddress
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from ldp_data.errors import ConfigError
from ldp_data.view.app import LOOPBACK, ViewConfig, create_app, new_token


def is_loopback(host: str) -> bool:
    if host in LOOPBACK:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def make_config(store: str, *, host: str = "127.0.0.1", allow_label: bool = False,
                token: str | None = None) -> ViewConfig:
    """Loopback: no token, only loopback ``Host`` headers. Elsewhere: a token is required."""
    if not host:
        raise ConfigError("--host: empty")
    if is_loopback(host):
        return ViewConfig(store=store, allow_label=allow_label, token=token)
    return ViewConfig(store=store, allow_label=allow_label, token=token or new_token(), allowed_hosts=["*"])


@dataclass
class Running:
    server: object
    thread: threading.Thread | None
    host: str
    port: int
    token: str | None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    def stop(self) -> None:
        self.server.should_exit = True  # type: ignore[attr-defined]
        if self.thread is not None:
            self.thread.join(timeout=10)


def _server(config: ViewConfig, host: str, port: int):  # noqa: ANN202
    import uvicorn

    app = create_app(config)
    ucfg = uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False, lifespan="on",
                          server_header=False, timeout_graceful_shutdown=2)
    return uvicorn.Server(ucfg)


def _bind(host: str, port: int) -> socket.socket:
    """Listen on ``host:port`` ourselves: a clear one-line error when that is not possible."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except OSError as exc:
        raise ConfigError(f"--host {host}: not an address here ({exc.strerror or exc})") from None
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(128)
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    sock.set_inheritable(True)
    return sock


def start_in_thread(config: ViewConfig, host: str = "127.0.0.1", port: int = 0) -> Running:
    """Start the server on a background thread; returns once it listens (``port=0``: any free port)."""
    sock = _bind(host, port)
    server = _server(config, host, port)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="ldp-view", daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive():
            raise RuntimeError(f"the viewer could not start on {host}:{port}")
        if time.monotonic() > deadline:
            raise RuntimeError("the viewer did not start within 30 s")
        time.sleep(0.02)
    return Running(server, thread, host, int(sock.getsockname()[1]), config.token)


def serve(config: ViewConfig, host: str, port: int, on_ready: Callable[[Running], None]) -> None:
    """Serve in the foreground until interrupted; ``on_ready`` gets the bound address."""
    import asyncio

    sock = _bind(host, port)
    server = _server(config, host, port)

    async def main() -> None:
        task = asyncio.create_task(server.serve(sockets=[sock]))
        while not server.started:
            if task.done():
                await task
                return
            await asyncio.sleep(0.02)
        on_ready(Running(server, None, host, int(sock.getsockname()[1]), config.token))
        await task

    asyncio.run(main())
