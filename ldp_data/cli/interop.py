"""Interop commands: ``export --to hf|lerobot|dp-zarr|robomimic``, ``ingest hf``, ``ingest lerobot``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ldp_data.cli._common import console, print_json, print_warnings

JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]
StoreOpt = Annotated[Path, typer.Option("--store", "-s", help="Store directory (created if missing).")]


class ExportFormat(str, Enum):
    hf = "hf"
    lerobot = "lerobot"
    dp_zarr = "dp-zarr"
    robomimic = "robomimic"


def _progress() -> Progress:
    return Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=console, transient=True)


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @app.command("export")
    def export_cmd(
        store: Annotated[Path, typer.Argument(help="Store directory.")],
        out: Annotated[Path, typer.Argument(help="Output folder (robomimic: an .hdf5 file); must not exist unless --overwrite.")],
        to: Annotated[ExportFormat, typer.Option("--to", help="hf | lerobot | dp-zarr | robomimic.")],
        where: Annotated[str | None, typer.Option("--where", "-w", help="Query selecting episodes (default: all).")] = None,
        split: Annotated[str | None, typer.Option("--split", help="Only episodes in NAME=PART, e.g. default=train.")] = None,
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace OUT if it exists.")] = False,
        drop_action_free: Annotated[bool, typer.Option(
            "--drop-action-free", help="lerobot / dp-zarr / robomimic need actions: leave action-free episodes out instead of refusing.")] = False,
        fps: Annotated[float | None, typer.Option("--fps", help="lerobot: frames per second (default: the streams' rate, else 20).")] = None,
        video: Annotated[bool, typer.Option("--video", help="lerobot: cameras as mp4 video features (needs PyAV).")] = False,
        video_codec: Annotated[str, typer.Option("--video-codec", help="lerobot --video: FFmpeg encoder (libsvtav1, libx264).")] = "libsvtav1",
        state_keys: Annotated[str | None, typer.Option(
            "--state-keys", help="lerobot: streams concatenated into observation.state, in this order, comma-separated "
            "(obs/ may be left off; default every low-dim obs/* stream; 'none' for no state feature).")] = None,
        flip_images: Annotated[bool, typer.Option(
            "--flip-images", help="robomimic: store frames flipped vertically (robosuite's orientation) instead of upright.")] = False,
        json_out: JsonOpt = False,
    ) -> None:
        """Write the selected episodes in another format (flags travel as columns / metadata).

        Examples:
          ldp-data export lift.zarr lift_hf --to hf
          ldp-data export lift.zarr lift_lerobot --to lerobot --where "has_actions=true" --split default=train
          ldp-data export lift.zarr lift_dp.zarr --to dp-zarr --where "optimal=true" --drop-action-free
          ldp-data export lift.zarr lift_lr --to lerobot --state-keys robot0_eef_pos,robot0_gripper_qpos
          ldp-data export lift.zarr lift_export.hdf5 --to robomimic --where "optimal=true"
        """
        from ldp_data.errors import ConfigError
        from ldp_data.store import Store

        if to is not ExportFormat.lerobot and (fps is not None or video or state_keys is not None):
            raise ConfigError("--fps, --video and --state-keys apply to --to lerobot only")
        if to is not ExportFormat.robomimic and flip_images:
            raise ConfigError("--flip-images applies to --to robomimic only")
        keys = None
        if state_keys is not None:
            keys = [] if state_keys.strip().lower() == "none" else [k for k in state_keys.split(",") if k.strip()]
        with Store.open(store) as st, _progress() as bar:
            task = bar.add_task(f"export {to.value}", total=None)
            kw = dict(where=where, split=split, overwrite=overwrite, drop_action_free=drop_action_free,
                      on_total=lambda n: bar.update(task, total=n), on_episode=lambda n: bar.advance(task))
            if to is ExportFormat.hf:
                from ldp_data.interop.hf import export_hf

                res = export_hf(st, out, **kw)  # type: ignore[arg-type]
            elif to is ExportFormat.lerobot:
                from ldp_data.interop.lerobot import export_lerobot

                res = export_lerobot(st, out, fps=fps, video=video, video_codec=video_codec, state_keys=keys,
                                     **kw)  # type: ignore[arg-type]
            elif to is ExportFormat.robomimic:
                from ldp_data.interop.robomimic import export_robomimic

                res = export_robomimic(st, out, flip_images=flip_images, **kw)  # type: ignore[arg-type]
            else:
                from ldp_data.interop.dp_zarr import export_dp_zarr

                res = export_dp_zarr(st, out, **kw)  # type: ignore[arg-type]
        d = res.as_dict()
        if json_out:
            print_json(d)
        else:
            dropped = f"; left out {d['dropped_action_free']} action-free episodes" if d["dropped_action_free"] else ""
            console.print(f"exported {d['episodes']} episodes ({d['frames']} frames) to {out} as {to.value} "
                          f"in {d['seconds']:.1f} s{dropped}")

    def _ingest(kind: str, path: Path, store: Path, json_out: bool) -> None:
        from ldp_data.interop.common import ingest_with_splits
        from ldp_data.store import Store

        splits: dict[int, dict[str, str]] = {}
        if kind == "hf":
            from ldp_data.interop.hf import HFSource

            factory = lambda: HFSource(path, splits)  # noqa: E731
        else:
            from ldp_data.interop.lerobot import LeRobotSource

            factory = lambda: LeRobotSource(path, splits)  # noqa: E731
        command = f"ingest {kind}"
        with Store.open_or_create(store, command=command) as st, _progress() as bar:
            task = bar.add_task(command, total=None)
            d = ingest_with_splits(st, [factory], splits, command=command, args={"path": str(path)},
                                   on_total=lambda n: bar.update(task, total=n),
                                   on_episode=lambda ep: bar.advance(task))
        print_warnings(d)
        if json_out:
            print_json(d)
        else:
            console.print(f"added {d['added']} episodes ({d['steps_added']} steps) from {path}; "
                          f"{d['duplicates']} already in the store")

    @ingest_app.command("hf")
    def ingest_hf(
        path: Annotated[Path, typer.Argument(help="A datasets.save_to_disk folder (e.g. from export --to hf).")],
        store: StoreOpt,
        json_out: JsonOpt = False,
    ) -> None:
        """Ingest a Hugging Face dataset saved with save_to_disk (one row per step, episode_index column).

        An ldp-data export (with its ldp_data.json) comes back exactly: pixels, actions, flags,
        tags, splits and source. Other datasets come in with unknown flags.

        Example: ldp-data ingest hf lift_hf --store lift_copy.zarr
        """
        _ingest("hf", path, store, json_out)

    @ingest_app.command("lerobot")
    def ingest_lerobot(
        path: Annotated[Path, typer.Argument(help="A local LeRobot dataset folder (v3.0 or v2.1).")],
        store: StoreOpt,
        json_out: JsonOpt = False,
    ) -> None:
        """Ingest a local LeRobot dataset (v3.0 or v2.1: meta/info.json + parquet; videos need PyAV).

        Example: ldp-data ingest lerobot ~/.cache/huggingface/lerobot/lerobot/pusht --store pusht.zarr
        """
        _ingest("lerobot", path, store, json_out)
