"""ALOHA commands: ``ingest aloha`` (ACT-format HDF5) and ``generate aloha-transfer-cube``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ldp_data.cli._common import console, print_json, print_warnings
from ldp_data.models import DEFAULT_IMAGE_CODEC

StoreOpt = Annotated[Path, typer.Option("--store", "-s", help="Store directory (created if missing).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]


def _progress() -> Progress:
    return Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=True,
    )


def _generate_group(app: typer.Typer) -> typer.Typer:
    """The ``generate`` sub-app, shared with other command modules if one already made it."""
    for group in app.registered_groups:
        if group.name == "generate" and group.typer_instance is not None:
            return group.typer_instance
    gen = typer.Typer(help="Make episodes with a simulator and a scripted policy.", no_args_is_help=True)
    app.add_typer(gen, name="generate")
    return gen


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @ingest_app.command("aloha")
    def ingest_aloha(
        paths: Annotated[list[Path], typer.Argument(help="ACT/ALOHA episode files, or directories of them.")],
        store: StoreOpt,
        cameras: Annotated[
            str | None, typer.Option("--cameras", help="Comma-separated cameras to keep (default: all RGB cameras).")
        ] = None,
        image_size: Annotated[
            str | None, typer.Option("--image-size", help="Resize frames to N or HxW (area filter when shrinking).")
        ] = None,
        optimal: Annotated[
            bool | None,
            typer.Option(
                "--optimal/--suboptimal",
                help="Flag every episode optimal or suboptimal (default: from recorded success, else unknown).",
            ),
        ] = None,
        no_actions: Annotated[
            bool, typer.Option("--no-actions", help="Flag the episodes action-free (actions kept, reversible).")
        ] = False,
        jpeg_channels: Annotated[
            str,
            typer.Option(
                "--jpeg-channels",
                help="as-recorded (what cv2.imdecode returns, ACT's loader) | rgb (the JPEG's own colour order).",
            ),
        ] = "as-recorded",
        task: Annotated[str | None, typer.Option("--task", help="Task name (default: the file's 'task' attr).")] = None,
        tag: Annotated[
            list[str] | None, typer.Option("--tag", help="Extra tag for every episode (repeatable).")
        ] = None,
        image_codec: Annotated[
            str, typer.Option("--image-codec", help="For a new store: zstd-dict:N (default) | zstd:N (zarr core "
                              "codecs) | blosc-lz4:N.")
        ] = DEFAULT_IMAGE_CODEC,
        workers: Annotated[int, typer.Option(
            "--workers", "-j", help="Read, decode (JPEG), resize and hash episodes on: 0 this thread, 1 one reader "
            "thread, N>=2 N processes, one file each, which also compress the frames (episodes are still appended in "
            "file order).")] = 1,
        json_out: JsonOpt = False,
    ) -> None:
        """Ingest ACT/ALOHA episode_N.hdf5 files (sim, or real with JPEG-compressed cameras).

        Every file is checked before anything is written; on any error the store is left as it was.

        Example: ldp-data ingest aloha data/sim_transfer_cube_scripted --store aloha.zarr --cameras top --image-size 64
        Example: ldp-data ingest aloha data/real_episodes --store aloha.zarr --workers 2
        """
        import functools

        from ldp_data.sources.aloha import AlohaOptions, AlohaSource, episode_files
        from ldp_data.sources.base import ingest_sources, iter_factories, parse_image_size
        from ldp_data.store import Store

        opts = AlohaOptions(
            cameras=[c.strip() for c in cameras.split(",") if c.strip()] if cameras else None,
            image_size=parse_image_size(image_size),
            optimality="auto" if optimal is None else ("optimal" if optimal else "suboptimal"),
            no_actions=no_actions,
            task=task,
            jpeg_channels=jpeg_channels,  # type: ignore[arg-type]
            extra_tags=tuple(tag or ()),
        )
        files = episode_files(paths)
        args = {"paths": [str(p) for p in paths], "files": len(files), "options": dict(vars(opts))}
        with Store.open_or_create(store, command="ingest aloha", image_codec=image_codec) as st:
            with _progress() as bar:
                tid = bar.add_task("ingest aloha", total=len(files))
                summary = ingest_sources(
                    st,
                    iter_factories(files, functools.partial(AlohaSource, options=opts)),
                    command="ingest aloha",
                    args=args,
                    on_episode=lambda ep: bar.advance(tid),
                    workers=workers,
                )
        d = summary.as_dict()
        print_warnings(d)
        if json_out:
            print_json(d)
        else:
            console.print(
                f"added {d['added']} episodes ({d['steps_added']} steps) from {d['files']} file(s); "
                f"{d['duplicates']} already in the store"
            )

    gen = _generate_group(app)

    @gen.command("aloha-transfer-cube")
    def generate_aloha(
        episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes to generate.")] = 50,
        seed: Annotated[int, typer.Option("--seed", help="Base seed; episode i uses (seed, i).")] = 0,
        start: Annotated[int, typer.Option("--start", help="Index of the first episode (to extend a run).")] = 0,
        noise: Annotated[
            str | None,
            typer.Option(
                "--noise",
                help="Failure-inducing noise, e.g. 'box_xy_std=0.02,action_std=0.05' "
                "(box_xy_std m, ee_xyz m, action_std rad).",
            ),
        ] = None,
        cameras: Annotated[
            str,
            typer.Option("--cameras", help="Comma-separated cameras to render (top, left_wrist, right_wrist, ...)."),
        ] = "right_wrist",
        image_size: Annotated[str, typer.Option("--image-size", help="Render size N or HxW (480x640 = ACT's).")] = "64",
        horizon: Annotated[int, typer.Option("--horizon", help="Steps per episode.")] = 400,
        out: Annotated[Path | None, typer.Option("--out", help="Write ACT-format episode_<i>.hdf5 files here.")] = None,
        store: Annotated[Path | None, typer.Option("--store", "-s", help="Append the episodes to this store.")] = None,
        drop_failures: Annotated[
            bool, typer.Option("--drop-failures", help="Keep only successful episodes (max reward 4).")
        ] = False,
        workers: Annotated[int, typer.Option("--workers", "-j", help="Simulate in this many processes.")] = 1,
        json_out: JsonOpt = False,
    ) -> None:
        """Generate ALOHA sim transfer-cube episodes with the scripted policy (EE waypoints, joint replay).

        Success (max reward 4) is recorded per episode; noisy runs make failures (suboptimal data).

        Example: ldp-data generate aloha-transfer-cube --episodes 50 --seed 0 --out data/aloha_scripted
        Example: ldp-data generate aloha-transfer-cube -n 100 --noise action_std=0.05 --store aloha.zarr
        """
        from ldp_data.errors import ConfigError
        from ldp_data.sim.aloha import GeneratorConfig, NoiseConfig
        from ldp_data.sim.aloha.generate import run_generation
        from ldp_data.sources.base import parse_image_size
        from ldp_data.store import Store

        if out is None and store is None:
            raise ConfigError("give --out DIR (ACT files), --store PATH, or both")
        size = parse_image_size(image_size)
        if size is None:
            raise ConfigError("--image-size: give N or HxW")
        try:
            cfg = GeneratorConfig(
                episodes=episodes,
                seed=seed,
                cameras=[c.strip() for c in cameras.split(",") if c.strip()],
                image_height=size[0],
                image_width=size[1],
                horizon=horizon,
                noise=NoiseConfig.parse(noise),
            )
        except ValueError as exc:  # pydantic ValidationError: one line
            if isinstance(exc, ConfigError):
                raise
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            raise ConfigError(" ".join(lines[1:3]) if len(lines) > 2 else lines[0]) from None

        def go(st: Store | None) -> dict:
            with _progress() as bar:
                tid = bar.add_task("aloha transfer-cube", total=episodes)
                summary = run_generation(
                    cfg, out_dir=out, store=st, start=start, drop_failures=drop_failures, workers=workers,
                    on_episode=lambda ep: bar.advance(tid),
                )  # fmt: skip
            return summary.as_dict()

        if store is not None:
            with Store.open_or_create(store, command="generate aloha-transfer-cube") as st:
                d = go(st)
        else:
            d = go(None)
        if json_out:
            print_json(d)
        else:
            where = " and ".join(x for x in (str(out) if out else "", f"store {store}" if store else "") if x)
            console.print(
                f"generated {d['episodes']} episodes, {d['successes']} successful "
                f"({100 * d['success_rate']:.0f}%), kept {d['kept']} -> {where}; {d['steps_per_s']} steps/s"
            )
