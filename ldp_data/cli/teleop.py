"""Teleop commands: ``ingest mcap`` and ``ingest rosbag`` (with ``--describe``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ldp_data.cli._common import console, print_json, print_warnings

MappingOpt = Annotated[Path | None, typer.Option("--mapping", "-m", help="Topic mapping (YAML); see docs/teleop.md.")]
StoreOpt = Annotated[Path | None, typer.Option("--store", "-s", help="Store directory (created if missing).")]
DescribeOpt = Annotated[bool, typer.Option(
    "--describe", help="Only describe the recording(s): topics, types, counts, rates, clock offsets.")]
EmitOpt = Annotated[Path | None, typer.Option(
    "--emit-mapping", help="With --describe: write a starter mapping (YAML) to this file.")]
SalvageOpt = Annotated[bool, typer.Option(
    "--salvage", help="Keep the complete chunks of a truncated MCAP (episodes tagged 'truncated').")]
OptimalOpt = Annotated[str | None, typer.Option(
    "--optimal", help="true | false | unknown: overrides the mapping's optimality rule.")]
BadDataOpt = Annotated[str | None, typer.Option(
    "--bad-data", help="skip (drop the steps a malformed message would feed, and report) | fail.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]


def _tri(value: str | None) -> tuple[bool | None, bool]:
    from ldp_data.errors import ConfigError

    if value is None:
        return None, False
    v = value.lower()
    if v in ("true", "yes", "1"):
        return True, True
    if v in ("false", "no", "0"):
        return False, True
    if v in ("unknown", "none", "null"):
        return None, True
    raise ConfigError(f"--optimal: expected true, false or unknown, got '{value}'")


def _describe(paths: list[Path], kind: str, emit: Path | None, json_out: bool, salvage: bool) -> None:
    import yaml

    from ldp_data.errors import ConfigError
    from ldp_data.sources.teleop.describe import describe, render_text, starter_comments, starter_mapping
    from ldp_data.sources.teleop.ingest import open_recording

    if emit is not None and len(paths) != 1:
        raise ConfigError("--emit-mapping: describe exactly one recording")
    out = []
    for p in paths:
        with open_recording(p, kind, salvage=salvage) as rec:
            out.append(describe(rec))
    if emit is not None:
        starter = starter_mapping(out[0])
        notes = "".join(f"# {line}\n" for line in starter_comments(out[0], starter))
        emit.write_text("# Starter mapping written by ldp-data --describe: review every entry.\n" + notes
                        + yaml.safe_dump(starter, sort_keys=False))
    if json_out:
        print_json(out if len(out) > 1 else out[0])
        return
    for d in out:
        print(render_text(d))
    if emit is not None:
        console.print(f"starter mapping written to {emit}")


def _ingest(paths: list[Path], kind: str, mapping: Path | None, store: Path | None, *, salvage: bool,
            optimal: str | None, bad_data: str | None, json_out: bool) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from ldp_data.errors import ConfigError
    from ldp_data.sources.base import ingest_sources, iter_factories
    from ldp_data.sources.teleop import load_mapping
    from ldp_data.sources.teleop.ingest import TeleopSource
    from ldp_data.store import Store

    if mapping is None:
        raise ConfigError("--mapping is required (write a starter one with --describe FILE --emit-mapping M.yaml)")
    if store is None:
        raise ConfigError("--store is required")
    if bad_data is not None and bad_data not in ("skip", "fail"):
        raise ConfigError(f"--bad-data: expected skip or fail, got '{bad_data}'")
    m = load_mapping(mapping)
    opt, given = _tri(optimal)
    command = f"ingest {kind}"
    args: dict[str, Any] = {"paths": [str(p) for p in paths], "mapping": m.model_dump(mode="json"),
                            "salvage": salvage, "optimal": optimal, "bad_data": bad_data}
    built: list[Any] = []

    def factory(p: str) -> TeleopSource:
        src = TeleopSource(p, m, kind=kind, salvage=salvage, optimal=opt, optimal_given=given, bad_data=bad_data)
        built.append(src)
        return src

    progress = Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), console=console, transient=True)
    episodes: list[dict[str, Any]] = []
    with Store.open_or_create(store, command=command) as st, progress as bar:
        task_id = bar.add_task(command, total=len(paths))
        seen_files: set[str] = set()

        def on_episode(ep: Any) -> None:
            rep = ep.report or {}
            episodes.append({"source": f"{ep.source_uri}:{ep.source_key}", "length": ep.length,
                             "has_actions": ep.has_actions, "optimal": ep.optimal,
                             "kept": rep.get("steps", {}).get("kept"), "dropped": rep.get("steps", {}).get("dropped"),
                             "bad_messages": rep.get("file", {}).get("bad_messages", {}).get("count", 0)})
            if ep.source_uri not in seen_files:
                seen_files.add(ep.source_uri)
                bar.advance(task_id)

        summary = ingest_sources(st, iter_factories([str(p) for p in paths], factory), command=command, args=args,
                                 on_episode=on_episode)
    d = summary.as_dict()
    d["episodes"] = episodes
    print_warnings(d)
    if json_out:
        print_json(d)
        return
    console.print(f"added {d['added']} episodes ({d['steps_added']} steps) from {d['files']} recording(s); "
                  f"{d['duplicates']} already in the store")
    for e in episodes:
        console.print(f"  {e['source']}: {e['length']} steps ({e['dropped']} dropped), "
                      f"actions={'yes' if e['has_actions'] else 'no'}, bad messages {e['bad_messages']}",
                      markup=False, highlight=False, soft_wrap=True)


def register(app: typer.Typer, ingest_app: typer.Typer) -> None:
    @ingest_app.command("mcap")
    def ingest_mcap(
        files: Annotated[list[Path], typer.Argument(help="MCAP files (ROS 2 CDR or JSON encodings).")],
        mapping: MappingOpt = None,
        store: StoreOpt = None,
        describe: DescribeOpt = False,
        emit_mapping: EmitOpt = None,
        salvage: SalvageOpt = False,
        optimal: OptimalOpt = None,
        bad_data: BadDataOpt = None,
        json_out: JsonOpt = False,
    ) -> None:
        """Ingest teleop MCAP recordings through a topic mapping (resampled to fixed-rate episodes).

        Examples:
          ldp-data ingest mcap --describe run1.mcap --emit-mapping rig.yaml
          ldp-data ingest mcap run1.mcap run2.mcap --mapping rig.yaml --store teleop.zarr --optimal true
        """
        if describe:
            _describe(files, "mcap", emit_mapping, json_out, salvage)
            return
        _ingest(files, "mcap", mapping, store, salvage=salvage, optimal=optimal, bad_data=bad_data, json_out=json_out)

    @ingest_app.command("rosbag")
    def ingest_rosbag(
        paths: Annotated[list[Path], typer.Argument(
            help="ROS 1 .bag files or rosbag2 directories (MCAP or sqlite3 storage; split bags are read whole).")],
        mapping: MappingOpt = None,
        store: StoreOpt = None,
        describe: DescribeOpt = False,
        emit_mapping: EmitOpt = None,
        salvage: SalvageOpt = False,
        optimal: OptimalOpt = None,
        bad_data: BadDataOpt = None,
        json_out: JsonOpt = False,
    ) -> None:
        """Ingest ROS 1 bags and rosbag2 directories through a topic mapping.

        Examples:
          ldp-data ingest rosbag --describe bags/run1/ --emit-mapping rig.yaml
          ldp-data ingest rosbag bags/run1/ old_run.bag --mapping rig.yaml --store teleop.zarr
        """
        if describe:
            _describe(paths, "rosbag", emit_mapping, json_out, salvage)
            return
        _ingest(paths, "rosbag", mapping, store, salvage=salvage, optimal=optimal, bad_data=bad_data,
                json_out=json_out)
