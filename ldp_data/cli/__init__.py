"""The ``ldp-data`` command line: a thin layer over the library.

Each command module defines ``register(app, ingest_app)``, adding its commands; a command parses
options, calls one library function and lets :func:`run` turn an :class:`LdpError` into a one-line
message and exit code 1.
"""

from __future__ import annotations

import importlib

import typer

from ldp_data.cli._common import run

app = typer.Typer(
    name="ldp-data",
    help="Data toolkit and training recipes for Latent Diffusion Planning.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
ingest_app = typer.Typer(help="Bring episodes from a source format into a store.", no_args_is_help=True)
app.add_typer(ingest_app, name="ingest")

# One module per group of commands; each adds its commands with register(app, ingest_app).
COMMAND_MODULES = [
    "ldp_data.cli.store_cmds",
    "ldp_data.cli.train_cmds",
    "ldp_data.cli.eval_cmds",
    "ldp_data.cli.study_cmds",
    "ldp_data.cli.aloha",
    "ldp_data.cli.teleop",
    "ldp_data.cli.sim",
    "ldp_data.cli.interop",
    "ldp_data.cli.view_cmd",
    "ldp_data.cli.score_cmds",
    "ldp_data.cli.collection_cmds",
]

for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app, ingest_app)


def _default_policy_plugins() -> None:
    """Let ``--policy run:DIR`` find the models package's plugin even where the installed
    metadata predates its entry point: name it (not import it) in LDP_DATA_POLICY_PLUGINS."""
    import importlib.util
    import os

    from ldp_data.sim.policy import PLUGIN_ENV

    if importlib.util.find_spec("ldp_models") is not None:
        mods = [m for m in os.environ.get(PLUGIN_ENV, "").split(",") if m]
        if "ldp_models.evaluation" not in mods:
            os.environ[PLUGIN_ENV] = ",".join([*mods, "ldp_models.evaluation"])


def main() -> None:
    _default_policy_plugins()
    run(app)


__all__ = ["app", "main"]
