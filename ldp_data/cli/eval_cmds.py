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
        env: Annotated[str | None, typer.Option("--env", help="Environment: a robosuite env or aloha-transfer-cube (default: the recipe's eval.env).")] = None,
        episodes: Annotated[int | None, typer.Option("--episodes", "-n", help="Episodes (default: the recipe's).")] = None,
        horizon: Annotated[int | None, typer.Option("--horizon", help="Steps per episode (default: the recipe's).")] = None,
        seed: Annotated[int | None, typer.Option("--seed", help="First seed (episode i uses seed + i).")] = None,
        workers: Annotated[int, typer.Option("--workers", help="Parallel env processes.")] = 1,
        store: Annotated[Path | None, typer.Option("--store", "-s", help="Write episodes back into this store.")] = None,
        keep: Annotated[str, typer.Option("--keep", help="With --store: failures | successes | all.")] = "failures",
        video: Annotated[Path | None, typer.Option("--video", help="Save a GIF per episode here.")] = None,
        plans: Annotated[Path | None, typer.Option("--plans", help="Save decoded plan strips (LDP) here.")] = None,
        parallel: Annotated[int, typer.Option("--parallel", help="Envs stepped in lockstep with one batched policy call per chunk (>1: the fast path; no --video/--plans).")] = 1,
        sampler: Annotated[str | None, typer.Option("--sampler", help="ddpm | ddim (default: the recipe's eval.sampler; implies the batched path).")] = None,
        ddim_steps: Annotated[int | None, typer.Option("--ddim-steps", help="DDIM steps (default: the recipe's).")] = None,
        eta: Annotated[float | None, typer.Option("--eta", help="DDIM noise 0..1 (default: the recipe's eval.ddim_eta).")] = None,
        threads: Annotated[int | None, typer.Option("--threads", help="torch CPU threads (1 is fastest on a loaded machine).")] = None,
        json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    ) -> None:
        """Evaluate a trained policy in simulation: success rate with a 95% CI, steps to success.

        Examples:
          ldp-data eval runs/lift-ldp-tiny --env Lift --episodes 20 --store lift.zarr --keep failures
          ldp-data eval runs/lift-afs-state --episodes 50 --seed 100000 --parallel 25 --sampler ddpm
          ldp-data eval runs/aloha-dp-state --env aloha-transfer-cube --episodes 10 --parallel 10
        """
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from ldp_data.errors import ConfigError
        from ldp_data.store import Store
        from ldp_models.evaluation import SamplerChoice, evaluate, evaluate_batched, run_dir_of

        if keep not in ("failures", "successes", "all"):
            raise ConfigError(f"--keep: expected failures, successes or all, got '{keep}'")
        if threads:
            import torch

            torch.set_num_threads(threads)
        st = Store.open_or_create(store, command="eval") if store else None
        try:
            with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                          TextColumn("{task.fields[rate]}"), console=console) as bar:
                task = bar.add_task("eval", total=episodes, rate="")
                wins = [0, 0]

                def count(success: bool) -> None:
                    wins[0] += bool(success)
                    wins[1] += 1
                    bar.update(task, advance=1, rate=f"success {wins[0]}/{wins[1]}")

                def on_attempt(att: object) -> None:
                    count(bool(getattr(att, "success", False)))

                if parallel > 1 or sampler or ddim_steps or eta is not None:
                    if video or plans:
                        raise ConfigError("--video/--plans need the one-env-per-episode path: drop --parallel "
                                          "and the sampler options")
                    from ldp_models.training.pipeline import read_run_recipe

                    ev = read_run_recipe(run_dir_of(run)).eval
                    choice = SamplerChoice(sampler or ev.sampler, ddim_steps or ev.ddim_steps,
                                           ev.ddim_eta if eta is None else eta)
                    n = episodes or ev.episodes
                    first = ev.seed if seed is None else seed
                    bar.update(task, total=n)
                    result = evaluate_batched(run, seeds=list(range(first, first + n)), env=env, horizon=horizon,
                                              sampler=choice, parallel=parallel, store=st, keep=keep,
                                              on_episode=lambda d: count(d["success"]))
                    out_dir = run_dir_of(run) / "eval"
                    out_dir.mkdir(exist_ok=True)
                    import json as _json

                    (out_dir / f"{result.env}_seed{first}_n{n}_{choice.label}.json").write_text(
                        _json.dumps(result.as_dict(), indent=1))
                else:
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
            if d["training_seeds"]:  # (--json carries them as training_seeds)
                seen = d["training_seeds"]
                console.print(f"[yellow]warning: {len(seen)} of the {d['episodes']} eval seeds ({seen[0]}..{seen[-1]}) are "
                              "initial states of rollouts in the run's store: not held-out episodes; evaluate "
                              "past them with --seed (the recipes' default eval.seed is 100000)[/yellow]")

    @app.command("diagnose")
    def diagnose_cmd(
        run: Annotated[Path, typer.Argument(help="A finished LDP run directory.")],
        windows: Annotated[int, typer.Option("--windows", help="Windows sampled per split.")] = 256,
        json_out: Annotated[bool, typer.Option("--json", help="Print every figure as JSON.")] = False,
    ) -> None:
        """Why a planner does (not) learn: per-dimension statistics, epsilon error by noise level,
        each sampler's forecast beside the repeat-the-current-state baseline.

        Example: ldp-data diagnose runs/lift-afs-tiny
        """
        from ldp_models.diagnose import diagnose, render

        d = diagnose(run, n=windows)
        if json_out:
            print_json(d)
        else:
            console.print(render(d), highlight=False, markup=False)

