"""Helpers shared by the command modules: error handling, consoles, JSON output."""

from __future__ import annotations

import json
import sys
import warnings
from typing import Any

import typer
from rich.console import Console

from ldp_data.errors import LdpError, LdpWarning

console = Console(stderr=True)
out = Console()


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: Any = None, line: str | None = None) -> None:
    if issubclass(category, LdpWarning):
        print(f"{category.__name__}: {message}", file=sys.stderr)  # one line, no source location
    else:
        _default_showwarning(message, category, filename, lineno, file, line)


_default_showwarning = warnings.showwarning


def run(app: typer.Typer) -> None:
    """Run the Typer app, printing ``ErrorName: message`` for deliberate errors and warnings."""
    warnings.showwarning = _show_warning
    try:
        app(standalone_mode=False)
    except LdpError as exc:
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        print("aborted", file=sys.stderr)
        sys.exit(1)
    except Exception as exc:  # click usage errors carry their own exit codes
        if _is_usage_error(exc):
            exc.show()  # type: ignore[attr-defined]
            sys.exit(exc.exit_code)  # type: ignore[attr-defined]
        raise


def _is_usage_error(exc: BaseException) -> bool:
    """A click usage error, from click itself or from the copy newer typer releases vendor."""
    classes = []
    try:
        import click

        classes.append(click.ClickException)
    except ImportError:  # pragma: no cover - typer without click
        pass
    try:
        from typer._click import exceptions as vendored  # typer >= 0.2x ships its own click

        classes.append(vendored.ClickException)
    except ImportError:
        pass
    return isinstance(exc, tuple(classes)) if classes else False


def fail(message: str) -> None:
    """Print a one-line error and exit 1 (for option errors found in the CLI layer)."""
    print(f"Error: {message}", file=sys.stderr)
    raise typer.Exit(1)


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")


def print_warnings(summary: dict[str, Any]) -> None:
    """Print an ingest summary's named warnings, one line each, on the console (stderr)."""
    for w in summary.get("warnings") or ():
        console.print(f"[yellow]warning:[/yellow] {w}", highlight=False, soft_wrap=True)
