"""Store commands: ``ingest robomimic``, ``label``, ``split``, ``inspect``, ``log``, ``migrate``, ``quickstart``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ldp_data.cli._common import console, print_json, print_warnings
from ldp_data.models import DEFAULT_IMAGE_CODEC

StoreArg = Annotated[Path, typer.Option("--store", "-s", help="Store directory (created if missing).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]


ShardIndexOpt = Annotated[int | None, typer.Option(
    "--shard-index", help="Array job: this task's shard (default: JOB_COMPLETION_INDEX or SLURM_ARRAY_TASK_ID).")]
NumShardsOpt = Annotated[int | None, typer.Option(
    "--num-shards", help="Array job: tasks in all; file k of the sorted list goes to shard k mod N "
                         "(default: SLURM_ARRAY_TASK_COUNT). --store must contain {index}.")]


def pick_shard(files: list[Path], store: Path, index: int | None,
               count: int | None) -> tuple[list[Path], Path, dict[str, int] | None]:
    """The files and store of this array task, and ``{index, count}`` (all files, the store itself
    and None when not sharding: no option given and no ``{index}`` in the store path)."""
    from ldp_data.store.collection import PLACEHOLDER, files_for_shard, shard_store_path, shard_task

    if index is None and count is None and PLACEHOLDER not in str(store):
        return files, store, None
    index, count = shard_task(index, count)
    mine = files_for_shard([str(f) for f in files], index, count)
    out = shard_store_path(store, index)
    if not mine:
        console.print(f"shard {index} of {count}: no files ({len(set(map(str, files)))} files in all); nothing to do")
    return [Path(f) for f in mine], out, {"index": index, "count": count}


def progress() -> Progress:
    return Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=console, transient=True)


def _tri(value: str | None, option: str) -> Any:
    from ldp_data.curation import _UNSET
    from ldp_data.errors import ConfigError

    if value is None:
        return _UNSET
    v = value.lower()
    if v in ("true", "yes", "1"):
        return True
    if v in ("false", "no", "0"):
        return False
    if v in ("unknown", "none", "null"):
        return None
    raise ConfigError(f"{option}: expected true, false or unknown, got '{value}'")


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @ingest_app.command("robomimic")
    def ingest_robomimic(
        files: Annotated[list[Path], typer.Argument(help="robomimic HDF5 files (with obs/).")],
        store: StoreArg,
        obs_keys: Annotated[str | None, typer.Option("--obs-keys", help="Comma-separated obs keys (default: all).")] = None,
        image_size: Annotated[str | None, typer.Option("--image-size", help="Resize images to N or HxW (area filter).")] = None,
        flip_images: Annotated[bool, typer.Option("--flip-images", help="Flip images vertically on ingest.")] = False,
        optimality: Annotated[str, typer.Option(
            "--optimality", help="optimal | suboptimal | unknown | from-success (uses recorded success).")] = "optimal",
        suboptimal: Annotated[bool, typer.Option("--suboptimal", help="Shorthand for --optimality suboptimal.")] = False,
        success_from: Annotated[str, typer.Option(
            "--success-from", help="Where success is recorded: auto (demo attr) | attr | rewards | dones | none.")] = "auto",
        no_actions: Annotated[bool, typer.Option(
            "--no-actions", help="Flag the episodes action-free (actions kept, hidden; reversible with label).")] = False,
        no_final_obs: Annotated[bool, typer.Option("--no-final-obs", help="Do not append next_obs[-1] as a final row.")] = False,
        task: Annotated[str | None, typer.Option("--task", help="Task name (default: env_args.env_name).")] = None,
        tag: Annotated[list[str] | None, typer.Option("--tag", help="Extra tag for every episode (repeatable).")] = None,
        image_codec: Annotated[str, typer.Option(
            "--image-codec", help="For a new store: zstd-dict:N (the default: zstd with a dictionary per camera, "
            "smallest at one frame per chunk; zarr-python reads it with ldp-data installed) | zstd:N (zarr core codecs "
            "only: any zarr v3 reader) | none (raw frames): docs/store-format.md.")] = DEFAULT_IMAGE_CODEC,
        frames_per_chunk: Annotated[int, typer.Option(
            "--frames-per-chunk", help="For a new store: consecutive frames per compressed image chunk (1: fastest random "
            "frames; with zstd:3, 4 is 0.74x PNG instead of 1.16x, random frames 2-3.5x slower).")] = 1,
        state_only: Annotated[bool, typer.Option(
            "--state-only", help="Accept files without obs/ (states and actions only); default: refuse them.")] = False,
        shard_index: ShardIndexOpt = None,
        num_shards: NumShardsOpt = None,
        workers: Annotated[int | None, typer.Option(
            "--workers", "-j", help="Read, decode, resize and hash episodes on: 0 this thread, 1 one reader thread, "
            "N>=2 N processes, which also compress the frames (episodes are still appended in file order: the store "
            "is the same). Default: one process per CPU (at most 4) for 40 demos or more, else one reader thread.",
            show_default=False)] = None,
        json_out: JsonOpt = False,
    ) -> None:
        """Ingest robomimic HDF5 files (demos, or rollouts in robomimic format).

        Example: ldp-data ingest robomimic lift_image.hdf5 --store lift.zarr --image-size 64
        Example: ldp-data ingest robomimic part_*.hdf5 --store lift.zarr --workers 2

        Array job (docs/cluster.md): each task ingests its share of the files into its own shard:
          ldp-data ingest robomimic data/*.hdf5 --store shards/part-{index}.zarr --num-shards 8
        """
        import functools

        files, store, shard = pick_shard(files, store, shard_index, num_shards)
        if not files:
            if json_out:
                print_json({"added": 0, "files": 0, "shard": shard})
            return
        from ldp_data.sources.base import ingest_sources, iter_factories, parse_image_size, start_early
        from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource

        opts = RobomimicOptions(
            obs_keys=[k.strip() for k in obs_keys.split(",") if k.strip()] if obs_keys else None,
            image_size=parse_image_size(image_size),
            flip_images=flip_images,
            optimality="suboptimal" if suboptimal else optimality,  # type: ignore[arg-type]
            success_from=success_from,  # type: ignore[arg-type]
            no_actions=no_actions,
            final_obs=not no_final_obs,
            task=task,
            extra_tags=tuple(tag or ()),
            state_only=state_only,
        )
        args = {"files": [str(f) for f in files], "options": {k: v for k, v in vars(opts).items()}}
        factories = iter_factories([str(f) for f in files], functools.partial(RobomimicSource, options=opts))
        from ldp_data.store import Store

        start_early(factories, workers)  # forks the workers now, before the store (and zarr's I/O thread) starts

        with Store.open_or_create(store, command="ingest robomimic", image_codec=image_codec,
                                  frames_per_chunk=frames_per_chunk, steps_per_shard=max(256, frames_per_chunk)) as st:
            with progress() as bar:
                task_id = bar.add_task("ingest robomimic", total=None)
                summary = ingest_sources(
                    st, factories, command="ingest robomimic", args=args,
                    on_total=lambda n: bar.update(task_id, total=n),
                    on_episode=lambda ep: bar.advance(task_id), workers=workers,
                )
        d = summary.as_dict()
        print_warnings(d)
        if json_out:
            print_json(d)
        else:
            console.print(f"added {d['added']} episodes ({d['steps_added']} steps) from {d['files']} file(s); "
                          f"{d['duplicates']} already in the store")

    @app.command("label")
    def label_cmd(
        store: Annotated[Path, typer.Argument(help="Store directory.")],
        where: Annotated[str | None, typer.Option("--where", "-w", help="Query selecting episodes (default: all).")] = None,
        optimal: Annotated[str | None, typer.Option("--optimal", help="Set optimal: true | false | unknown.")] = None,
        success: Annotated[str | None, typer.Option("--success", help="Set success: true | false | unknown.")] = None,
        quality: Annotated[str | None, typer.Option("--quality", help="Set the quality label ('' clears it).")] = None,
        task: Annotated[str | None, typer.Option("--task", help="Set the task name.")] = None,
        tag: Annotated[list[str] | None, typer.Option("--tag", help="Add a tag (repeatable).")] = None,
        untag: Annotated[list[str] | None, typer.Option("--untag", help="Remove a tag (repeatable).")] = None,
        strip_actions: Annotated[bool, typer.Option("--strip-actions", help="Make episodes action-free (reversible).")] = False,
        restore_actions: Annotated[bool, typer.Option("--restore-actions", help="Undo --strip-actions.")] = False,
        dry_run: Annotated[bool, typer.Option("--dry-run", help="Show how many episodes would change; write nothing.")] = False,
        json_out: JsonOpt = False,
    ) -> None:
        """Set flags, tags or quality on the episodes a query selects (recorded in the log).

        Example: ldp-data label lift.zarr --where "id in 3..102" --strip-actions --tag action_free
        """
        from ldp_data.curation import LabelChange, label
        from ldp_data.errors import ConfigError
        from ldp_data.store import Store

        if strip_actions and restore_actions:
            raise ConfigError("--strip-actions and --restore-actions exclude each other")
        change = LabelChange(
            optimal=_tri(optimal, "--optimal"), success=_tri(success, "--success"),
            quality=(quality or None) if quality is not None else _tri(None, ""),
            task=task if task is not None else _tri(None, ""),
            add_tags=tuple(tag or ()), remove_tags=tuple(untag or ()),
            strip_actions=True if strip_actions else (False if restore_actions else None),
        )
        with Store.open(store, mode="r" if dry_run else "a", command="label") as st:
            res = label(st, where, change, dry_run=dry_run)
        d = res.as_dict()
        if json_out:
            print_json(d)
        else:
            verb = "would change" if dry_run else "changed"
            console.print(f"{res.matched} episodes match; {verb} {res.changed}: {d['change']}"
                          + (f"  ids {d['ids']}" if d["ids"] else ""))
            if res.skipped_no_actions:
                console.print(f"{len(res.skipped_no_actions)} matched episodes have no actions to strip")

    @app.command("split")
    def split_cmd(
        store: Annotated[Path, typer.Argument(help="Store directory.")],
        name: Annotated[str, typer.Option("--name", "-n", help="Split name.")] = "default",
        val: Annotated[float | None, typer.Option("--val", help="Validation fraction (fraction form).")] = None,
        test: Annotated[float, typer.Option("--test", help="Test fraction (fraction form).")] = 0.0,
        expert: Annotated[int | None, typer.Option("--expert", help="Paper protocol: expert episodes (optimal, actions).")] = None,
        action_free: Annotated[int, typer.Option("--action-free", help="Paper protocol: action-free optimal episodes.")] = 0,
        suboptimal: Annotated[int, typer.Option("--suboptimal", help="Paper protocol: suboptimal episodes with actions.")] = 0,
        val_count: Annotated[int, typer.Option("--val-count", help="Paper protocol: held-out optimal episodes.")] = 0,
        strip: Annotated[bool, typer.Option("--strip-action-free", help="Paper protocol: also strip the action-free part's actions.")] = False,
        seed: Annotated[int, typer.Option("--seed", help="Random seed.")] = 0,
        pick: Annotated[str, typer.Option("--pick", help="Paper protocol: random (seeded) | first (lowest ids, as the original's train_n_episode_overfit).")] = "random",
        where: Annotated[str | None, typer.Option("--where", "-w", help="Only split episodes matching this query.")] = None,
        stratify: Annotated[str, typer.Option("--stratify", help="Comma-separated fields to stratify by.")] = "optimal,has_actions",
        dry_run: Annotated[bool, typer.Option("--dry-run", help="Show the counts; write nothing.")] = False,
        json_out: JsonOpt = False,
    ) -> None:
        """Make a named, seeded split: train/val fractions, or the paper's counts per role.

        Examples:
          ldp-data split lift.zarr --name default --val 0.1 --seed 0
          ldp-data split lift.zarr --name paper --expert 3 --action-free 100 --suboptimal 500 --strip-action-free
          ldp-data split lift.zarr --name first3 --expert 3 --action-free 100 --pick first --strip-action-free
        """
        from ldp_data.curation import LabelChange, label, split_fractions, split_paper
        from ldp_data.errors import ConfigError
        from ldp_data.store import Store

        if expert is not None and val is not None:
            raise ConfigError("give either --val (fraction form) or --expert/--action-free/--suboptimal (paper form)")
        with Store.open(store, mode="r" if dry_run else "a", command="split") as st:
            if expert is not None:
                res = split_paper(st, name, expert=expert, action_free=action_free, suboptimal=suboptimal,
                                  val=val_count, seed=seed, query=where, dry_run=dry_run, pick=pick)
                if strip and not dry_run and res.parts.get("action_free"):
                    label(st, f"split:{name}=action_free", LabelChange(strip_actions=True))
            else:
                res = split_fractions(st, name, val=0.1 if val is None else val, test=test, seed=seed, query=where,
                                      stratify=[s.strip() for s in stratify.split(",") if s.strip()], dry_run=dry_run)
        if json_out:
            print_json(res.as_dict())
        else:
            counts = ", ".join(f"{p}: {n}" for p, n in res.counts().items())
            console.print(f"split '{name}'{' (dry run)' if dry_run else ''}: {counts}")

    @app.command("inspect")
    def inspect_cmd(
        store: Annotated[str, typer.Argument(help="Store directory or fsspec URL.")],
        where: Annotated[str | None, typer.Option("--where", "-w", help="Summarise only matching episodes.")] = None,
        report: Annotated[Path | None, typer.Option(
            "--report", help="Write a coverage report into this directory: report.html (self-contained), PNGs, report.json.")] = None,
        compare: Annotated[str | None, typer.Option(
            "--compare", help="With --report: another store, or a query on this one (e.g. 'split:default=val'), drawn side by side.")] = None,
        preset: Annotated[str, typer.Option("--preset", help="With --report: key defaults: auto | robomimic | aloha | teleop.")] = "auto",
        eef_key: Annotated[str, typer.Option("--eef-key", help="End-effector position stream (auto | none | NAME).")] = "auto",
        object_key: Annotated[str, typer.Option("--object-key", help="Object stream, first 3 values = position (auto | none | NAME).")] = "auto",
        joint_key: Annotated[str, typer.Option("--joint-key", help="Joint-position stream (auto | none | NAME).")] = "auto",
        image_keys: Annotated[str | None, typer.Option("--image-keys", help="Comma-separated cameras (default: every image stream).")] = None,
        latent_keys: Annotated[str | None, typer.Option("--latent-keys", help="Comma-separated latent streams (default: every latent/*).")] = None,
        cells: Annotated[int, typer.Option("--cells", help="Coverage cells per axis of the end-effector box.")] = 4,
        action_limit: Annotated[str, typer.Option(
            "--action-limit", help="Actions expected in [-L, L] (default 1; 'none': the observed range; aloha preset: none).")] = "default",
        json_out: JsonOpt = False,
    ) -> None:
        """Summarise a store: episodes and frames by source × flags × split, streams, actions, tags.

        With --report OUT: a coverage report of what the data covers, by LDP role.

        Examples:
          ldp-data inspect lift.zarr --json
          ldp-data inspect lift.zarr --report lift-report/ --compare split:default=val
        """
        from ldp_data.inspect import render_summary, summarize
        from ldp_data.store import Store

        if report is None:
            if compare is not None:
                from ldp_data.errors import ConfigError

                raise ConfigError("--compare needs --report OUT")
            with Store.open(store) as st:
                summary = summarize(st, where)
            if json_out:
                print_json(summary)
            else:
                render_summary(summary)
            return

        from ldp_data.errors import ConfigError
        from ldp_data.report import ReportConfig, build_report
        from ldp_data.report.config import parse_keys

        def key(v: str) -> str | None:
            return None if v.lower() == "none" else v

        kw: dict[str, Any] = {"preset": preset, "eef_key": key(eef_key), "object_key": key(object_key),
                              "joint_key": key(joint_key), "image_keys": parse_keys(image_keys),
                              "latent_keys": parse_keys(latent_keys), "cells": cells}
        if action_limit != "default":
            try:
                kw["action_limit"] = None if action_limit.lower() == "none" else float(action_limit)
            except ValueError:
                raise ConfigError(f"--action-limit: expected a number or 'none', got '{action_limit}'") from None
        try:
            cfg = ReportConfig(**kw)
        except ValueError as exc:
            err = exc.errors()[0] if hasattr(exc, "errors") else {"loc": ["?"], "msg": str(exc)}
            raise ConfigError(f"--{str(err['loc'][0]).replace('_', '-')}: {err['msg']}") from None
        with progress() as bar:
            task_id = bar.add_task("report", total=None)
            res = build_report(store, report, where=where, compare=compare, config=cfg,
                               progress=lambda stage, done, total: bar.update(
                                   task_id, description=stage, completed=done, total=total))
        sides = res.numbers["sides"]
        d = {"html": str(res.html), "json": str(res.json), "pngs": [str(p) for p in res.pngs],
             "seconds": round(res.seconds, 2),
             "sides": [{"label": s["label"], "episodes": s["composition"]["episodes"],
                        "frames": s["composition"]["frames"], "outliers": len(s["outliers"]), "notes": s["notes"]}
                       for s in sides]}
        if json_out:
            print_json(d)
        else:
            for s in d["sides"]:
                console.print(f"{s['label']}: {s['episodes']} episodes, {s['frames']} frames, {s['outliers']} outliers"
                              + "".join(f"\n  note: {n}" for n in s["notes"]))
            console.print(f"report written to {res.html} ({len(res.pngs)} figures, numbers in {res.json.name}) "
                          f"in {res.seconds:.1f} s")

    @app.command("log")
    def log_cmd(
        store: Annotated[str, typer.Argument(help="Store directory or fsspec URL.")],
        json_out: JsonOpt = False,
    ) -> None:
        """Show the store's provenance log: every ingest, label and split.

        Example: ldp-data log lift.zarr
        """
        from ldp_data.store import Store

        with Store.open(store) as st:
            records = st.provenance()
        if json_out:
            print_json([r.model_dump(mode="json") for r in records])
            return
        for r in records:
            console.print(f"#{r.index} {r.started} {r.status:6} {r.command}  {r.summary}")

    @app.command("migrate")
    def migrate_cmd(
        store: Annotated[Path, typer.Argument(help="Store directory (local).")],
        json_out: JsonOpt = False,
    ) -> None:
        """Upgrade a store to the current format version, in place and crash-safe.

        Version 1 kept text columns in zarr-python's own 'string' type, which other zarr v3
        readers (tensorstore, Rust, JavaScript) cannot open; version 2 keeps every array in core
        types. Killed at any moment, the store still opens (old or new version); run it again
        to finish. A store already current is left as it is.

        Example: ldp-data migrate lift.zarr
        """
        from ldp_data.store.migrate import migrate

        with console.status(f"migrating {store}"):
            res = migrate(store)
        if json_out:
            print_json(res.as_dict())
        elif res.migrated:
            console.print(f"{res.path}: format version {res.from_version} -> {res.to_version}: {res.n_episodes} "
                          f"episodes, {res.text_columns} text arrays rewritten, {res.provenance_records} provenance "
                          f"records, in {res.seconds:.1f} s")
        else:
            console.print(f"{res.path}: already format version {res.to_version}; nothing to do")

    @app.command("quickstart")
    def quickstart(
        workdir: Annotated[Path, typer.Argument(help="Directory for the example files.")] = Path("example"),
        demos: Annotated[int, typer.Option("--demos", help="Demos in the generated file.")] = 12,
        json_out: JsonOpt = False,
    ) -> None:
        """Run the main job on a built-in example: generate a robomimic file, ingest, label, split, inspect.

        Example: ldp-data quickstart example/
        """
        import shutil

        from ldp_data.curation import LabelChange, label, split_paper
        from ldp_data.inspect import render_summary, summarize
        from ldp_data.sources.base import ingest_sources
        from ldp_data.sources.robomimic import RobomimicOptions, RobomimicSource
        from ldp_data.store import Store
        from ldp_data.testing.synthetic import write_robomimic

        workdir.mkdir(parents=True, exist_ok=True)
        demo_file = write_robomimic(workdir / "lift_demos.hdf5", n_demos=demos, length=40, image_size=84,
                                    masks={"better": range(0, demos, 3), "okay": range(1, demos, 3),
                                           "worse": range(2, demos, 3)})
        fail_file = write_robomimic(workdir / "lift_failures.hdf5", n_demos=max(2, demos // 2), length=40, seed=7,
                                    success=[False] * max(2, demos // 2))
        store_path = workdir / "store.zarr"
        if store_path.exists():
            shutil.rmtree(store_path)
        with Store.create(store_path) as st:
            ingest_sources(st, [lambda: RobomimicSource(str(demo_file), RobomimicOptions(image_size=(64, 64)))],
                           command="ingest robomimic", args={"files": [demo_file.name]})
            ingest_sources(st, [lambda: RobomimicSource(str(fail_file), RobomimicOptions(
                image_size=(64, 64), optimality="from-success"))], command="ingest robomimic",
                args={"files": [fail_file.name], "optimality": "from-success"})
            n_expert = max(1, demos // 4)
            split_paper(st, "paper", expert=n_expert, action_free=demos - n_expert - 1, val=1,
                        suboptimal=max(2, demos // 2))
            label(st, "split:paper=action_free", LabelChange(strip_actions=True))
            summary = summarize(st)
        if json_out:
            print_json(summary)
        else:
            render_summary(summary)
            console.print(f"store written to {store_path}")
