"""``ldp-data train``: run a recipe end to end (VAE → latents → planner + IDM)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ldp_data.cli._common import console, print_json


def _parse_sets(items: list[str] | None) -> dict[str, Any]:
    import yaml

    from ldp_data.errors import ConfigError

    out: dict[str, Any] = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ConfigError(f"--set: expected KEY=VALUE (e.g. train.steps=100), got '{item}'")
        out[key.strip()] = yaml.safe_load(value)
    return out


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @app.command("train")
    def train_cmd(
        recipe: Annotated[Path, typer.Argument(help="Recipe YAML (see recipes/).")],
        run_dir: Annotated[Path | None, typer.Option("--run-dir", help="Run directory (default: runs/<recipe name>).")] = None,
        store: Annotated[str | None, typer.Option("--store", "-s", help="Override the recipe's store.")] = None,
        sets: Annotated[list[str] | None, typer.Option("--set", help="Override a field: KEY=VALUE (repeatable).")] = None,
        device: Annotated[str, typer.Option("--device", help="auto | cpu | cuda | cuda:N")] = "auto",
        threads: Annotated[int | None, typer.Option("--threads", help="torch CPU threads (default: torch's).")] = None,
        check: Annotated[bool, typer.Option("--check", help="Validate the recipe against the store and stop.")] = False,
        json_out: Annotated[bool, typer.Option("--json", help="Print the run summary as JSON.")] = False,
    ) -> None:
        """Train LDP from a recipe: VAE, latents into the store, planner + IDM; resumable.

        Example: ldp-data train recipes/lift/tiny/ldp_subopt.yaml --store lift.zarr --run-dir runs/lift-tiny
        """
        from ldp_data.recipes import Recipe, resolve
        from ldp_data.store import Store

        overrides = _parse_sets(sets)
        if store:
            overrides["store"] = store
        r = Recipe.load(recipe, overrides)
        with Store.open(r.store) as st:
            data = resolve(r, st)
        if check:
            if json_out:
                print_json({"recipe": r.name, "counts": data.counts()})
            else:
                console.print(f"recipe {r.name}: OK  " + ", ".join(f"{k}: {v}" for k, v in data.counts().items()))
            return
        import torch
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from ldp_models.training.pipeline import train

        if threads:
            torch.set_num_threads(threads)
        out = run_dir or Path("runs") / r.name
        tasks: dict[str, Any] = {}
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console, transient=False) as bar:
            def progress(stage: str, step: int, total: int) -> None:
                if stage not in tasks:
                    tasks[stage] = bar.add_task(stage, total=total)
                bar.update(tasks[stage], completed=step)

            result = train(r, out, progress=progress, device=device)
        summary = {"run_dir": str(result.run_dir), "counts": result.counts, "timings_s": result.timings,
                   "metrics": result.metrics}
        if json_out:
            print_json(summary)
        else:
            console.print(f"run {result.run_dir}: " + ", ".join(f"{k} {v:.4g}" for k, v in result.metrics.items()))
