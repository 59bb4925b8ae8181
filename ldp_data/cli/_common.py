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
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        raise


def fail(message: str) -> None:
    """Print a one-line error and exit 1 (for option errors found in the CLI layer)."""
    print(f"Error: {message}", file=sys.stderr)
    raise typer.Exit(1)


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")
