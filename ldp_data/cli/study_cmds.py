"""``ldp-data study``: the per-data-kind ablation (variants × seeds, trained and evaluated) as one command."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ldp_data.cli._common import console, print_json


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @app.command("study")
    def study_cmd(
        study_file: Annotated[Path, typer.Argument(help="Study YAML (see recipes/studies/).")],
        out: Annotated[Path | None, typer.Option("--out", help="Output directory (default: the study's out).")] = None,
        cells: Annotated[str | None, typer.Option("--cells", help="Only these cells: comma list of VARIANT or VARIANT:SEED.")] = None,
        quick: Annotated[bool, typer.Option("--quick", help="Smoke test: tiny training and 3 short episodes, into OUT-quick.")] = False,
        threads: Annotated[int | None, typer.Option("--threads", help="torch CPU threads (default: torch's).")] = None,
        check: Annotated[bool, typer.Option("--check", help="Validate the study file and list its cells; train nothing.")] = False,
        json_out: Annotated[bool, typer.Option("--json", help="Print study.json to stdout.")] = False,
    ) -> None:
        """Train and evaluate every variant x seed of a study; write study.json, study.md and study.png.

        Finished cells are skipped on a rerun (resumable); every cell is evaluated on the same
        fixed episode seeds with each listed sampler.

        Example: ldp-data study recipes/studies/lift_state.yaml --cells ldp,ldp_actionfree_subopt:1
        """
        from ldp_models.study import Study, run_study, select_cells

        study = Study.load(study_file)
        chosen = select_cells(study, cells)
        if check:
            names = [f"{v.name}:{s}" for v, s in chosen]
            if json_out:
                print_json({"study": study.name, "cells": names})
            else:
                console.print(f"study {study.name}: {len(names)} cells: {', '.join(names)}")
            return
        if threads:
            import torch

            torch.set_num_threads(threads)

        def log(msg: str) -> None:
            console.print(f"[dim]{msg}[/dim]")

        def on_cell(k: int, n: int, cid: str, eta: float | None) -> None:
            left = f", about {eta / 60:.0f} min left" if eta is not None else ""
            console.print(f"[bold]cell {k + 1}/{n}: {cid}[/bold]{left}")

        summary = run_study(study, cells=cells, quick=quick, out=out, log=log, on_cell=on_cell)
        if json_out:
            print_json(summary)
        else:
            from ldp_models.study import markdown_table

            console.print(markdown_table(summary))
