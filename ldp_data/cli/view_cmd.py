"""``ldp-data view``: the episode viewer (browser) and ``--rerun`` (the Rerun viewer)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ldp_data.cli._common import console, print_json


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @app.command("view")
    def view_cmd(
        store: Annotated[Path, typer.Argument(help="Store directory.")],
        host: Annotated[str, typer.Option(
            "--host", help="Address to listen on. Anything but loopback needs the token printed at start.")] = "127.0.0.1",
        port: Annotated[int, typer.Option("--port", help="Port (0: any free port).")] = 8765,
        allow_label: Annotated[bool, typer.Option(
            "--allow-label", help="Allow labelling from the page (each change is logged and takes the writer lock).")] = False,
        open_browser: Annotated[bool, typer.Option("--open/--no-open", help="Open the page in the browser.")] = True,
        rerun: Annotated[bool, typer.Option("--rerun", help="Send episodes to the Rerun viewer instead of serving pages.")] = False,
        where: Annotated[str | None, typer.Option("--where", "-w", help="With --rerun: the episodes to send.")] = None,
        limit: Annotated[int, typer.Option("--limit", help="With --rerun: send at most this many episodes.")] = 50,
        save: Annotated[Path | None, typer.Option("--save", help="With --rerun: write a .rrd recording instead of spawning the viewer.")] = None,
        json_out: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout (start-up address / rerun summary).")] = False,
    ) -> None:
        """Look at the episodes in the browser (list, playback, plots), and label them by eye.

        Examples:
          ldp-data view lift.zarr                       # read-only, http://127.0.0.1:8765/
          ldp-data view lift.zarr --allow-label         # keys 1/2/3 optimal/suboptimal/unknown, j/k next/previous
          ldp-data view lift.zarr --rerun --where "optimal=false" --save failures.rrd
        """
        from ldp_data.errors import ConfigError
        from ldp_data.store import Store

        if not rerun and (where is not None or save is not None):
            raise ConfigError("--where and --save go with --rerun (the page has its own filter box)")
        if rerun:
            from ldp_data.view.rerun_log import send_to_rerun

            if limit < 1:
                raise ConfigError("--limit: must be at least 1")
            with Store.open(store) as st:
                summary = send_to_rerun(st, where, save=save, spawn=save is None, limit=limit)
            d = summary.as_dict()
            if json_out:
                print_json(d)
            else:
                dest = f"saved to {save}" if save else "sent to the Rerun viewer"
                console.print(f"{d['episodes']} of {d['matched']} matching episodes {dest} "
                              f"({d['entities']} entities, {d['rows']} rows)"
                              + (f"; {d['skipped']} left out by --limit {limit}" if d["skipped"] else ""))
                if not summary.eef_key:
                    console.print("no end-effector stream found: no 3-D path (the report's eef keys: --eef-key)")
            return

        from ldp_data.view.server import make_config, serve

        if not 0 <= port <= 65535:
            raise ConfigError(f"--port: {port} is not a port number")
        Store.open(store).close()  # a clear error now, not on the first page load
        cfg = make_config(str(store), host=host, allow_label=allow_label)

        def ready(running) -> None:  # noqa: ANN001
            if json_out:
                print_json({"url": running.url, "host": running.host, "port": running.port,
                            "allow_label": allow_label, "token": running.token is not None})
            else:
                console.print(f"ldp-data view: {running.url}  ({'labelling on' if allow_label else 'read-only'}; "
                              "Ctrl-C stops)")
                if running.token:
                    console.print(f"token: {running.token}  (needed because --host {host} is not loopback)")
            import sys

            sys.stdout.flush()
            if open_browser:
                import webbrowser

                webbrowser.open(running.url)

        serve(cfg, host, port, ready)
