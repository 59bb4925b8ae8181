"""``ldp-data eval``: a trained run, closed loop in simulation; failures back into the store."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ldp_data.cli._common import console, print_json


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @app.command("eval")
    def eval_cmd(
        run: Annotated[Path, typer.Argument(help="Run directory written by 'ldp-data train' (or its ldp/latest.pt).")],
        env: Annotated[str | None, typer.Option("--env", help="Environment (default: the recipe's eval.env).")] = None,
        episodes: Annotated[int | None, typer.Option("--episodes", "-n", help="Episodes (default: the recipe's).")] = None,
        horizon: Annotated[int | None, typer.Option("--horizon", help="Steps per episode (default: the recipe's).")] = None,
        seed: Annotated[int | None, typer.Option("--seed", help="First seed (episode i uses seed + i).")] = None,
        workers: Annotated[int, typer.Option("--workers", help="Parallel env processes.")] = 1,
        store: Annotated[Path | None, typer.Option("--store", "-s", help="Write episodes back into this store.")] = None,
        keep: Annotated[str, typer.Option("--keep", help="With --store: failures | successes | all.")] = "failures",
        video: Annotated[Path | None, typer.Option("--video", help="Save a GIF per episode here.")] = None,
        plans: Annotated[Path | None, typer.Option("--plans", help="Save decoded plan strips (LDP) here.")] = None,
        json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    ) -> None:
        """Evaluate a trained policy in simulation: success rate with a 95% CI, steps to success.

        Example: ldp-data eval runs/lift-ldp-tiny --env Lift --episodes 20 --store lift.zarr --keep failures
        """
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from ldp_data.errors import ConfigError
        from ldp_data.store import Store
        from ldp_models.evaluation import evaluate

        if keep not in ("failures", "successes", "all"):
            raise ConfigError(f"--keep: expected failures, successes or all, got '{keep}'")
        st = Store.open_or_create(store, command="eval") if store else None
        try:
            with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                          TextColumn("{task.fields[rate]}"), console=console) as bar:
                task = bar.add_task("eval", total=episodes, rate="")
                wins = [0, 0]

                def on_attempt(att: object) -> None:
                    wins[0] += bool(getattr(att, "success", False))
                    wins[1] += 1
                    bar.update(task, advance=1, rate=f"success {wins[0]}/{wins[1]}")

                result = evaluate(run, env=env, episodes=episodes, horizon=horizon, seed=seed, workers=workers,
                                  store=st, keep=keep, video_dir=video, plan_dir=plans, on_attempt=on_attempt)
        finally:
            if st is not None:
                st.close()
        d = result.as_dict()
        if json_out:
            print_json(d)
        else:
            lo, hi = d["ci95"]
            console.print(f"{d['env']}: {d['successes']}/{d['episodes']} successes "
                          f"({100 * d['success_rate']:.0f}%, 95% CI {100 * lo:.0f}-{100 * hi:.0f}%), "
                          f"steps to success {d['steps_to_success']}, {d['written_to_store']} episodes written")
