"""Episode scores: ``score`` (quality columns ``score.*``) and ``trim`` (hide idle heads/tails)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ldp_data.cli._common import console, print_json

JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @app.command("score")
    def score_cmd(
        store: Annotated[Path, typer.Argument(help="Store directory.")],
        method: Annotated[str, typer.Option(
            "--method", "-m", help="smoothness | idle | mi | success-classifier.")],
        where: Annotated[str | None, typer.Option("--where", "-w", help="Score only matching episodes (default: all).")] = None,
        key: Annotated[str | None, typer.Option(
            "--key", help="smoothness/idle: the path stream (default: end-effector position, else joints).")] = None,
        idle_threshold: Annotated[float, typer.Option(
            "--idle-threshold", help="idle: still below this share of the episode's 95th-percentile speed.")] = 0.05,
        embedding: Annotated[str, typer.Option(
            "--embedding", help="mi/classifier: state from lowdim (obs/* streams) or latent (latent/* streams).")] = "lowdim",
        state_keys: Annotated[str | None, typer.Option(
            "--state-keys", help="mi/classifier: comma-separated state streams (overrides --embedding).")] = None,
        pca: Annotated[int, typer.Option("--pca", help="mi/classifier: principal components of the z-scored state (0: off).")] = 8,
        k: Annotated[int, typer.Option("--k", help="mi: neighbours of the KSG estimator.")] = 5,
        action_horizon: Annotated[int, typer.Option("--action-horizon", help="mi: actions per sample (a chunk).")] = 1,
        reference: Annotated[int, typer.Option("--reference", help="mi: reference rows (bounds memory and time).")] = 10000,
        max_steps: Annotated[int, typer.Option("--max-steps", help="mi: rows scored per episode, evenly spaced (0: all).")] = 50,
        folds: Annotated[int, typer.Option("--folds", help="success-classifier: cross-validation folds.")] = 5,
        epochs: Annotated[int, typer.Option("--epochs", help="success-classifier: training epochs.")] = 60,
        seed: Annotated[int, typer.Option("--seed", help="Random seed.")] = 0,
        drop: Annotated[bool, typer.Option("--drop", help="Remove the method's score columns instead.")] = False,
        dry_run: Annotated[bool, typer.Option("--dry-run", help="Compute and print; write nothing.")] = False,
        json_out: JsonOpt = False,
    ) -> None:
        """Score episode quality into numeric episode-table columns score.<method> (rerun replaces them).

        Every main score is higher = better; use them in queries ("score.mi < q25"), label, split, inspect.

        Examples:
          ldp-data score lift.zarr --method smoothness
          ldp-data score lift.zarr --method mi --where "has_actions=true" --k 5 --pca 8
          ldp-data label lift.zarr --where "score.mi < q25" --optimal false
        """
        from ldp_data.cli.store_cmds import progress
        from ldp_data.scores import ScoreOptions, check_method, drop_scores, score_store
        from ldp_data.store import Store

        check_method(method)
        if drop:
            with Store.open(store, mode="a", command="score") as st:
                names = drop_scores(st, method)
            if json_out:
                print_json({"dropped": names})
            else:
                console.print(f"dropped {', '.join(names) or 'nothing (no such columns)'}")
            return
        opts = ScoreOptions(key=key, idle_threshold=idle_threshold, embedding=embedding,
                            state_keys=tuple(s.strip() for s in state_keys.split(",") if s.strip()) if state_keys else (),
                            pca=pca, k=k, action_horizon=action_horizon, reference=reference, max_steps=max_steps,
                            folds=folds, epochs=epochs, seed=seed)
        opts.check()
        with Store.open(store, mode="r" if dry_run else "a", command="score") as st, progress() as bar:
            tid = bar.add_task(f"score {method}", total=None)
            res = score_store(st, method, where, opts, dry_run=dry_run,
                              progress=lambda n: bar.advance(tid, n), on_total=lambda n: bar.update(tid, total=n))
        d = res.as_dict()
        if json_out:
            print_json(d)
            return
        qs = d["quantiles"]
        qtext = "  ".join(f"{k} {v:.4g}" for k, v in qs.items())
        console.print(f"{'would score' if dry_run else 'scored'} {res.scored} of {res.selected} episodes with "
                      f"{method} in {res.seconds:.1f} s: {', '.join(d['columns'])}")
        if qtext:
            console.print(f"  {d['columns'][0]}: {qtext}")
        if res.unscorable:
            console.print(f"  not scorable (no path / too short / no valid rows): {d['unscorable']}")
        extra = {k: v for k, v in res.stats.items() if k in ("cv_accuracy", "cv_auc", "mi_estimate_nats", "key")}
        if extra:
            console.print("  " + ", ".join(f"{k} {v}" for k, v in extra.items()))

    @app.command("trim")
    def trim_cmd(
        store: Annotated[Path, typer.Argument(help="Store directory.")],
        idle: Annotated[bool, typer.Option("--idle", help="Hide each episode's idle head and tail.")] = False,
        undo: Annotated[bool, typer.Option("--undo", help="Show the hidden steps again.")] = False,
        where: Annotated[str | None, typer.Option("--where", "-w", help="Only matching episodes (default: all).")] = None,
        key: Annotated[str | None, typer.Option("--key", help="Path stream (default: end-effector, else joints).")] = None,
        idle_threshold: Annotated[float, typer.Option(
            "--idle-threshold", help="Still below this share of the episode's 95th-percentile speed.")] = 0.05,
        dry_run: Annotated[bool, typer.Option("--dry-run", help="Show what would change; write nothing.")] = False,
        json_out: JsonOpt = False,
    ) -> None:
        """Cut idle heads and tails as a view (trim.head / trim.tail columns; data untouched; --undo restores).

        Examples:
          ldp-data trim teleop.zarr --idle --dry-run
          ldp-data trim teleop.zarr --undo
        """
        from ldp_data.cli.store_cmds import progress
        from ldp_data.errors import ConfigError
        from ldp_data.scores.trim import trim_idle
        from ldp_data.store import Store

        if idle == undo:
            raise ConfigError("trim: give exactly one of --idle or --undo")
        if not 0 < idle_threshold < 1:
            raise ConfigError(f"--idle-threshold: expected a share in (0, 1), got {idle_threshold}")
        with Store.open(store, mode="r" if dry_run else "a", command="trim") as st, progress() as bar:
            tid = bar.add_task("trim", total=st.n_episodes)
            res = trim_idle(st, where, undo=undo, key=key, idle_threshold=idle_threshold, dry_run=dry_run,
                            progress=lambda n: bar.advance(tid, n))
        d = res.as_dict()
        if json_out:
            print_json(d)
            return
        verb = "would change" if dry_run else "changed"
        console.print(f"{res.matched} episodes match; {verb} {len(res.changed)}; steps hidden: "
                      f"{res.steps_before} before, {res.steps_hidden} after" + (f"  ids {d['ids']}" if d["ids"] else ""))
        if res.skipped:
            console.print(f"skipped (no path stream or too short): {d['skipped']}")
